"""Stage ``data``: render every split of ``data.frames`` into ``run_dir/data/<split>/``.

Rendering resumes by itself (a shard that matches its sidecar digest is kept; a truncated or
changed one is set aside and rendered again, docs/datagen.md), so a killed data stage
continues where it stopped. ``val`` and ``test`` frames show only the held-out mesh
instances (:func:`datagen.sources.split_models`). Under torch.distributed every rank renders
its partition of each split (shard j on rank j mod world size, with ``workers`` processes
each, on the EGL devices of its local rank's slots); after they all finish, rank 0 checks
every shard and writes ``dataset.json``. The shards are those of a single-process render.
"""
from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np

from datagen.generate import render_split, write_split_index
from drpose.data import read_dataset
from pipelines.runner import StageContext
from pipelines.stages import StageError, write_stage_json

__all__ = ["run", "split_counts"]


def split_counts(root) -> dict[str, Any]:
    """Frames, shards and visible instances per category of a rendered split (from its tables)."""
    index, tables = read_dataset(root)
    names = {int(c["id"]): str(c["name"]) for c in index.categories}
    counts = {n: 0 for n in names.values()}
    models: dict[str, set] = {n: set() for n in names.values()}
    for t in tables:
        for cid, key in zip(t["category"].tolist(), t["model"].tolist()):
            if cid > 0:
                counts[names[cid]] += 1
                models[names[cid]].add(key)
    return {"frames": int(sum(s.num_frames for s in index.shards)), "shards": len(index.shards),
            "instances": counts, "models": {k: len(v) for k, v in models.items()},
            "distractors": int(sum(int(np.sum(t["category"] == 0)) for t in tables))}


def _world() -> tuple[int, int, Any]:
    """(rank, world size, torch.distributed; None when not initialised or a world of one)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return dist.get_rank(), dist.get_world_size(), dist
    return 0, 1, None


def _sum_over_ranks(values: list[int], dist, device) -> list[int]:
    """Element-wise sum of ``values`` over all ranks; also the point where every rank has finished."""
    import torch

    # NCCL reduces CUDA tensors only; gloo CPU ones
    where = device if dist.get_backend() == "nccl" else "cpu"
    t = torch.tensor(values, dtype=torch.int64, device=where)
    dist.all_reduce(t)
    return [int(v) for v in t.tolist()]


def _logger(ctx: StageContext, rank: int, split: str):
    """Rendering messages: into the stage log on rank 0; other ranks (which write no log) on stderr."""
    if ctx.is_main:
        return lambda msg: ctx.log("render", split=split, message=str(msg))
    return lambda msg: print(f"[data] rank {rank} {split}: {msg}", file=sys.stderr)


def _check_complete(complete: bool, out, shards_total: int) -> None:
    if not complete:
        raise StageError(f"{out}: rendering finished but the split is incomplete ({shards_total} shards expected)")


def run(ctx: StageContext, *, workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Render (or resume) each split with frames > 0; returns per-split counts and seconds (rank 0)."""
    cfg = ctx.cfg.data
    rank, world, dist = _world()
    local_rank = int(os.environ.get("LOCAL_RANK", "0")) if world > 1 else 0
    summary: dict[str, Any] = {}
    for split, n in cfg.frames.items():
        if n <= 0:
            continue
        out = ctx.stage_dir / split
        log = _logger(ctx, rank, split)
        t0 = time.perf_counter()
        res, error = None, None
        try:
            res = render_split(cfg, out, split, shard_index=rank, num_shards=world, workers=workers,
                               progress=progress and ctx.is_main, log=log,
                               device_slot=local_rank * max(1, workers), write_index=dist is None)
        except Exception as e:  # every rank must reach the sum below, or the others wait forever
            if dist is None:
                raise
            error = e
        written, resumed = (res.shards_written, res.shards_skipped) if res is not None else (0, 0)
        if dist is not None:
            written, resumed, failed = _sum_over_ranks([written, resumed, int(error is not None)], dist, ctx.device)
            if error is not None:
                raise error
            if failed:
                raise StageError(f"{out}: rendering failed on {failed} other rank(s), which print their own error")
            complete, error = False, None
            if ctx.is_main:  # the merge: check every shard, write dataset.json
                try:
                    complete = write_split_index(cfg, out, split, models=res.models, skipped=res.skipped_meshes,
                                                 log=log)["complete"]
                    _check_complete(complete, out, res.shards_total)
                except Exception as e:  # the other ranks wait below, not in the next split's sum
                    error = e
            (failed,) = _sum_over_ranks([int(error is not None)], dist, ctx.device)
            if error is not None:
                raise error
            if failed:
                raise StageError(f"{out}: rank 0 could not write dataset.json (it prints the error)")
            if not ctx.is_main:
                continue
        else:
            complete = res.complete
        seconds = time.perf_counter() - t0
        _check_complete(complete, out, res.shards_total)
        counts = split_counts(out)
        counts.update(seconds=round(seconds, 3), shards_written=written,
                      shards_resumed=resumed, skipped_meshes=len(res.skipped_meshes))
        ctx.log("split", split=split, ranks=world, **{k: v for k, v in counts.items() if not isinstance(v, dict)})
        summary[split] = counts
    write_stage_json(ctx, "metrics.json", summary)
    return summary
