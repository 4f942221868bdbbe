"""``drpose-data validate``: check a rendered dataset against docs/shard-format.md.

Three layers, each reported as plain failure lines that name shard, frame and instance:

1. Files (:mod:`.manifest`): ``dataset.json`` parses and has the documented keys; every
   listed shard exists and matches its sha256; no unlisted ``shard-*.h5`` lies beside them.
2. Structure (:mod:`.structure`, every shard): attributes, the format schema's datasets with
   their shapes and dtypes (from format version 2 each with fletcher32 chunk checksums), and
   the per-instance tables (ids in range, models present, rotations orthonormal, ...).
3. Content (:mod:`.content`, every frame, or those picked by ``frames``): pixel rules and the
   pose, surface and projection checks of every instance.

Nothing here raises on a bad dataset: every problem becomes a line in the
:class:`ValidationReport` (:mod:`.report`; the CLI turns a non-empty list into a non-zero
exit). Bad *arguments* (a malformed ``frames`` string) raise ValueError.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from drpose.data.format import SHARD_RE, sha256_file  # noqa: F401  (sha256_file: re-exported, as always)

from .content import (
    InstanceRecord, ModelRecord, Tolerances, check_frame, check_pixels, check_pose, check_projection, check_surface,
    fit_uncertainty, surface_threshold,
)
from .manifest import (
    DatasetError, check_digest, check_files, check_manifest, load_manifest, manifest_problems, parse_frames,
)
from .report import ValidationReport
from .structure import check_structure

__all__ = [
    "DatasetError",
    "InstanceRecord",
    "ModelRecord",
    "Tolerances",
    "ValidationReport",
    "check_frame",
    "check_manifest",
    "check_pixels",
    "check_pose",
    "check_projection",
    "check_structure",
    "check_surface",
    "fit_uncertainty",
    "load_manifest",
    "parse_frames",
    "sha256_file",
    "surface_threshold",
    "validate_dataset",
]


def validate_dataset(
    root: Path,
    *,
    frames: str | None = None,
    progress: bool = True,
    tolerances: Tolerances | None = None,
    max_failures: int = 1000,
) -> ValidationReport:
    """Validate a dataset directory; never raises for a bad dataset.

    Args:
        root: dataset directory (holds dataset.json).
        frames: which global frames get the content checks (see :func:`parse_frames`);
            files and structure of every shard are always checked.
        progress: show a tqdm bar on stderr.
        tolerances: thresholds; defaults are documented on :class:`Tolerances`.
        max_failures: failure lines kept (all are counted).

    Returns:
        ValidationReport (``ok`` iff no failures).

    Raises:
        ValueError: ``frames`` is malformed or out of range.
    """
    from tqdm import tqdm

    tol = tolerances or Tolerances()
    root = Path(root)
    rep = ValidationReport(root=root, max_failures=max_failures)
    try:
        meta = load_manifest(root)
    except DatasetError as e:
        rep.fail(str(e))
        return rep
    problems, fatal = manifest_problems(meta)
    for p in problems:
        rep.fail(p)
    if fatal:
        return rep
    shards = [
        s for s in meta["shards"] if isinstance(s, dict) and isinstance(s.get("file"), str) and SHARD_RE.match(s["file"])
    ]
    selected = parse_frames(frames, int(meta["num_frames"]))
    noise_cfg = meta["config"].get("noise") if isinstance(meta["config"], dict) else None
    depth_noise = bool(isinstance(noise_cfg, dict) and noise_cfg.get("enabled", False))
    if depth_noise:
        rep.warnings.append(
            "depth noise is enabled (config noise.enabled): mask pixels without depth are allowed and pose "
            "tolerances widen with the fit residual"
        )
    check_files(root, meta, shards, rep)

    def picks(entry: dict) -> np.ndarray:
        return selected[(selected >= entry["first_frame"]) & (selected < entry["first_frame"] + entry["frames"])]

    bar = tqdm(total=sum(len(picks(s)) for s in shards), desc="validate", unit="frame", disable=not progress,
               file=sys.stderr)
    try:
        for entry in shards:
            if check_digest(root, entry, rep):
                _validate_shard(root / entry["file"], entry, meta, picks(entry), rep, tol, bar, depth_noise)
            else:
                bar.update(len(picks(entry)))
    finally:
        bar.close()
    return rep


def _validate_shard(path: Path, entry: dict, meta: dict, picks: np.ndarray, rep: ValidationReport, tol: Tolerances,
                    bar, depth_noise: bool) -> None:
    """Structure of one shard whose digest matched, then the content of its ``picks`` (global frames)."""
    import h5py

    name = entry["file"]
    try:
        h = h5py.File(path, "r")
    except Exception as e:  # any h5py/HDF5 failure means the file is not a readable shard
        rep.fail(f"{name}: cannot be opened as HDF5 ({type(e).__name__}: {e})")
        bar.update(len(picks))
        return
    with h:
        try:
            res = check_structure(h, name, entry, meta, rep, tol)
        except Exception as e:  # corrupt metadata/chunks surface as assorted h5py errors
            rep.fail(f"{name}: unreadable structure ({type(e).__name__}: {e})")
            res = None
        if res is None:
            if len(picks):
                rep.fail(f"{name}: content checks skipped for {len(picks)} frame(s) because of the problems above")
            bar.update(len(picks))
            return
        by_frame, models, K, unit = res
        cats = [c["name"] for c in meta["categories"]]
        for g in picks:
            i = int(g - entry["first_frame"])
            where = f"{name} frame {i} (global {int(g)})"
            try:
                depth = h["depth"][i].astype(np.float64) * unit
                mask = h["mask"][i]
                nocs = h["nocs"][i].astype(np.float64)
                h["color"][i]  # read it once so a corrupt colour chunk is noticed
            except Exception as e:  # corrupt chunk: report, keep going with the next frame
                rep.fail(f"{where}: cannot read frame data ({type(e).__name__}: {e})")
                bar.update(1)
                continue
            rep.count("frames")
            try:
                msgs = check_frame(
                    depth, mask, nocs, by_frame.get(i, []), K, models, cats, tol, count=rep.count, depth_noise=depth_noise
                )
            except Exception as e:  # values so broken that a check itself failed: still one line
                msgs = [f"checks could not run ({type(e).__name__}: {e})"]
            for m in msgs:
                rep.fail(f"{where}: {m}")
            bar.update(1)
