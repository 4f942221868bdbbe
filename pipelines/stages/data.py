"""Stage ``data``: render every split of ``data.frames`` into ``run_dir/data/<split>/``.

Rendering resumes by itself (a shard that matches its sidecar digest is kept; a truncated or
changed one is set aside and rendered again, docs/datagen.md), so a killed data stage
continues where it stopped. ``val`` and ``test`` frames show only the held-out mesh
instances (:func:`datagen.sources.split_models`). Under torch.distributed rank 0 renders
(with ``workers`` processes) and the other ranks wait at the runner's barrier.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from datagen.generate import render_split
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


def run(ctx: StageContext, *, workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Render (or resume) each split with frames > 0; returns per-split counts and seconds."""
    if not ctx.is_main:
        return {}
    cfg = ctx.cfg.data
    summary: dict[str, Any] = {}
    for split, n in cfg.frames.items():
        if n <= 0:
            continue
        out = ctx.stage_dir / split
        res = render_split(cfg, out, split, workers=workers, progress=progress,
                           log=lambda msg, split=split: ctx.log("render", split=split, message=str(msg)))
        if not res.complete:
            raise StageError(f"{out}: rendering finished but the split is incomplete "
                             f"({res.shards_total} shards expected)")
        counts = split_counts(out)
        counts.update(seconds=round(res.seconds, 3), shards_written=res.shards_written,
                      shards_resumed=res.shards_skipped, skipped_meshes=len(res.skipped_meshes))
        ctx.log("split", split=split, **{k: v for k, v in counts.items() if not isinstance(v, dict)})
        summary[split] = counts
    write_stage_json(ctx, "metrics.json", summary)
    return summary
