"""PyTorch datasets over ``drpose-shards`` directories (schema: docs/shard-format.md).

A dataset directory holds ``dataset.json`` and ``shard-NNNNN.h5`` files. Two views:

* :class:`InstanceDataset` — one training sample per annotated (non-distractor) instance:
  observed points extracted as DR-Pose/SPD do (docs/networks.md, Observed points), their GT NOCS, the complete model
  points, the pose, and the completion target in the observed points' normalisation.
* :class:`FrameDataset` — whole frames (depth, mask, intrinsics, instance table) for
  evaluation and prediction.

Only small index arrays are built at construction. HDF5 handles are opened lazily in the
process that reads (keyed by pid), because an HDF5 handle carried over ``fork`` into a
DataLoader worker is not safe to use.

Randomness is explicit: sample ``i`` of epoch ``e`` draws from
``np.random.default_rng([seed, e, i])``, so results do not depend on worker count or order.
"""
from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from .format import (
    CHECKSUM_VERSION, MANIFEST, SHARD_ATTRS, SUPPORTED_FORMAT_VERSIONS, ShardFormatError, dataset_problems,
    read_manifest, sha256_file,
)
from .observed import observed_points, resample_indices
from .symmetry import canonical_yaw_map

__all__ = [
    "ShardFormatError",
    "DatasetIndex",
    "ShardInfo",
    "read_dataset",
    "InstanceDataset",
    "FrameDataset",
    "collate_instances",
    "normalize_observed",
    "verify_shards",
]

# HDF5 handles kept open per process; beyond this the oldest is closed.
MAX_OPEN_SHARDS = 64


# ------------------------------------------------------------------------------- index
@dataclass(frozen=True)
class ShardInfo:
    """Metadata of one shard, read once at construction."""

    path: Path
    num_frames: int
    height: int
    width: int
    K: np.ndarray  # (3,3) float64
    depth_unit: float
    first_frame: int


@dataclass(frozen=True)
class DatasetIndex:
    """``dataset.json`` of one dataset directory plus its validated shards."""

    root: Path
    meta: dict
    categories: list[dict]  # [{"id", "name", "symmetry"}], ids 1-based
    shards: list[ShardInfo]

    def category_name(self, cat_id: int) -> str | None:
        for c in self.categories:
            if int(c["id"]) == int(cat_id):
                return str(c["name"])
        return None


def _shard_error(path: Path, why: str) -> ShardFormatError:
    return ShardFormatError(f"{path}: not a valid shard: {why}")


_AS_STR = object()  # _read's selector for a whole string column, decoded to str


def checked_categories(idx: DatasetIndex, info: ShardInfo, table: dict[str, np.ndarray]) -> np.ndarray:
    """A shard's ``instances/category`` (M,) int64, each 0 (distractor) or an id of dataset.json."""
    cat = table["category"].astype(np.int64)
    ids = [0] + [int(c["id"]) for c in idx.categories]
    bad = np.setdiff1d(cat, ids)
    if bad.size:
        raise _shard_error(info.path, f"'instances/category' has ids {bad.tolist()} that are neither 0 "
                                      f"(distractor) nor in dataset.json's categories {ids[1:]}")
    return cat


def check_run_categories(categories: Sequence[str], indices: Sequence[tuple[DatasetIndex, Any]],
                         roots: Sequence[str | Path]) -> list[str]:
    """``categories`` as a list of names, each distinct and in some dataset of ``indices`` (from
    :func:`read_dataset` of ``roots``); ValueError naming the roots otherwise."""
    names = [str(c) for c in categories]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate names in categories: {names}")
    known = {str(c["name"]) for idx, _ in indices for c in idx.categories}
    missing = [c for c in names if c not in known]
    if missing:
        raise ValueError(f"categories {missing} are in none of the datasets {[str(r) for r in roots]} "
                         f"(they have {sorted(known)})")
    return names


def category_labels(idx: DatasetIndex, categories: Sequence[str]) -> np.ndarray:
    """Dataset category id -> 0-based index into ``categories``, -1 for ids of other categories and
    for 0 (distractors): (max id + 1,) int64, indexed by a shard's ``instances/category``."""
    max_id = max([int(c["id"]) for c in idx.categories] + [0])
    lut = np.full(max_id + 1, -1, np.int64)
    for c in idx.categories:
        if c["name"] in categories and int(c["id"]) > 0:
            lut[int(c["id"])] = list(categories).index(c["name"])
    return lut


def _read(f: h5py.File, path: Path, key: str, sel: Any = Ellipsis, frame: int | None = None) -> np.ndarray:
    """``f[key][sel]``; a damaged chunk becomes a ShardFormatError naming shard, key and frame.

    In format version 2 every chunk carries a Fletcher-32 checksum, so HDF5 raises OSError on a
    changed chunk instead of returning wrong numbers (version 1 shards cannot tell).
    """
    try:
        return f[key].asstr()[...] if sel is _AS_STR else f[key][sel]
    except KeyError:
        raise _shard_error(path, f"missing dataset '{key}'") from None
    except (OSError, RuntimeError, ValueError) as e:
        where = f"'{key}'" + ("" if frame is None else f" of frame {frame}")
        raise _shard_error(path, f"cannot read {where} ({type(e).__name__}: {e}): the file is damaged; "
                                 f"run drpose-data validate on {path.parent} and re-render it") from None


def _open_shard(path: Path) -> h5py.File:
    if not path.exists():
        raise ShardFormatError(f"{path}: shard listed in dataset.json is missing")
    if path.stat().st_size == 0:
        raise _shard_error(path, "empty file")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise _shard_error(path, f"cannot open as HDF5 ({e})") from None


def _check_shard(path: Path, f: h5py.File, listed_frames: int | None) -> ShardInfo:
    """Check the schema's datasets (presence, shapes, dtypes) and attributes; metadata only, no pixel reads."""
    sizes: dict[str, int] = {}
    why = next(dataset_problems(f, sizes), None)
    if why is not None:
        raise _shard_error(path, why)
    if "models" not in f:
        raise _shard_error(path, "missing group 'models'")
    for key in SHARD_ATTRS:
        if key not in f.attrs:
            raise _shard_error(path, f"missing attribute '{key}'")
    n, h, w = sizes["N"], sizes["H"], sizes["W"]
    if n == 0:
        raise _shard_error(path, "no frames")
    if listed_frames is not None and int(listed_frames) != n:
        raise _shard_error(path, f"dataset.json lists {listed_frames} frames, the shard has {n}")
    K = np.asarray(f.attrs["K"], np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise _shard_error(path, f"attribute 'K' must be a finite (3,3) intrinsics matrix, got {K.tolist()}")
    unit = float(f.attrs["depth_unit"])
    if not unit > 0:
        raise _shard_error(path, f"attribute 'depth_unit' must be > 0, got {unit}")
    return ShardInfo(path, n, h, w, K, unit, int(f.attrs["first_frame"]))


def read_dataset(root: str | Path) -> tuple[DatasetIndex, list[dict[str, np.ndarray]]]:
    """Read ``root/dataset.json`` and every listed shard's instance table.

    Returns the index and, per shard, the instance columns ``frame, index, category,
    visible_pixels, handle_visible`` (M,) and ``model`` (M,) str. Raises
    :class:`ShardFormatError` naming the file for anything missing or inconsistent.
    """
    root = Path(root)
    meta_path = root / MANIFEST
    meta = read_manifest(root)
    for key in ("categories", "shards"):
        if key not in meta:
            raise ShardFormatError(f"{meta_path}: missing key '{key}'")
    categories = list(meta["categories"])
    for c in categories:
        if not isinstance(c, dict) or "id" not in c or "name" not in c:
            raise ShardFormatError(f"{meta_path}: every category needs 'id' and 'name', got {c!r}")
    if not meta["shards"]:
        raise ShardFormatError(f"{meta_path}: lists no shards")
    shards, tables, versions = [], [], set()
    for entry in meta["shards"]:
        if "file" not in entry:
            raise ShardFormatError(f"{meta_path}: shard entry without 'file': {entry!r}")
        path = root / entry["file"]
        with _open_shard(path) as f:
            try:
                info = _check_shard(path, f, entry.get("frames"))
                version = f.attrs["format_version"]
                if version not in SUPPORTED_FORMAT_VERSIONS:
                    raise _shard_error(path, f"format_version {version!r} is not supported "
                                             f"(this reader knows {list(SUPPORTED_FORMAT_VERSIONS)})")
                versions.add(int(version))
                table = {k: _read(f, path, f"instances/{k}")
                         for k in ("frame", "index", "category", "visible_pixels", "handle_visible")}
                table["model"] = np.asarray(_read(f, path, "instances/model", _AS_STR), dtype=object)
                models = f["models"]
                for key in set(table["model"][table["category"] > 0].tolist()):
                    if f"{key}/points" not in models:
                        raise _shard_error(path, f"instance model '{key}' has no 'models/{key}/points'")
            except (KeyError, OSError, RuntimeError, TypeError) as e:  # h5py raises these on damaged files
                raise _shard_error(path, f"unreadable ({type(e).__name__}: {e})") from None
        if np.any(table["frame"] < 0) or np.any(table["frame"] >= info.num_frames):
            raise _shard_error(path, f"'instances/frame' outside [0, {info.num_frames})")
        shards.append(info)
        tables.append(table)
    if min(versions) < CHECKSUM_VERSION:
        _warn_unchecksummed(root)
    return DatasetIndex(root, meta, categories, shards), tables


_WARNED_UNCHECKSUMMED: set[Path] = set()


def _warn_unchecksummed(root: Path) -> None:
    """One warning per dataset directory and process (datasets are opened once per stage)."""
    key = root.resolve()
    if key not in _WARNED_UNCHECKSUMMED:
        _WARNED_UNCHECKSUMMED.add(key)
        warnings.warn(f"{root}: format_version 1 shards carry no per-chunk checksums; re-render to get them",
                      UserWarning, stacklevel=3)


# ---------------------------------------------------------------------- digests
# (resolved path, size, mtime_ns, inode) -> sha256 of the shards hashed in this process: one
# ``drpose-pipeline all`` hashes each shard once although several stages open its split.
_DIGESTS: dict[tuple[str, int, int, int], str] = {}


def verify_shards(root: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """Check every shard listed in ``root/dataset.json`` against its recorded SHA-256.

    Each file is hashed at most once per process while its size, mtime and inode stay the same
    (a later stage of the same run pays nothing). Cost: about 1 GB/s on an AMD EPYC (2 cores),
    0.5 s for configs/small.yaml's two splits (docs/shard-format.md).

    Returns:
        ``{"shards": listed, "hashed": files hashed now, "bytes": bytes hashed now, "seconds": float}``.

    Raises:
        ShardFormatError: dataset.json unreadable, of another format or version or without
            digests, a shard missing, or a shard whose digest differs (the message names the file).
    """
    root = Path(root)
    meta = read_manifest(root)
    try:
        entries = [(root / e["file"], str(e["sha256"])) for e in meta["shards"]]
    except (KeyError, TypeError) as e:
        raise ShardFormatError(f"{root / MANIFEST}: 'shards' must list file and sha256 of every shard "
                               f"({e!r})") from None
    todo = []
    for path, want in entries:
        try:
            st = path.stat()
        except FileNotFoundError:
            raise ShardFormatError(f"{path}: shard listed in dataset.json is missing") from None
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
        todo.append((path, want, key, st.st_size))
    size = sum(n for _, _, key, n in todo if key not in _DIGESTS)
    t0 = time.perf_counter()
    bar = None
    if progress and size:
        from tqdm import tqdm

        # Shown only when hashing lasts (delay): ~1 GB/s, so from about 2 GB on (docs/shard-format.md).
        bar = tqdm(total=size, unit="B", unit_scale=True, desc=f"sha256 {root.name}", dynamic_ncols=True,
                   delay=2.0, mininterval=0.5)
    hashed = 0
    try:
        for path, want, key, _ in todo:
            digest = _DIGESTS.get(key)
            if digest is None:
                try:
                    digest = sha256_file(path, progress=bar.update if bar else None)
                except OSError as e:
                    raise _shard_error(path, f"cannot read ({e.strerror or e})") from None
                _DIGESTS[key] = digest
                hashed += 1
            if digest != want:
                raise _shard_error(path, "sha256 does not match dataset.json: the file changed after it was "
                                         f"written; run drpose-data validate on {root} and re-render it")
    finally:
        if bar is not None:
            bar.close()
    return {"shards": len(todo), "hashed": hashed, "bytes": size, "seconds": time.perf_counter() - t0}


class _LazyShards:
    """Per-process HDF5 handles: opened on first use in each process, never reused across fork."""

    def __init__(self, paths: Sequence[Path]):
        self.paths = [Path(p) for p in paths]
        self._pid: int | None = None
        self._handles: dict[int, h5py.File] = {}

    def get(self, i: int) -> h5py.File:
        pid = os.getpid()
        if self._pid != pid:
            # Handles inherited over fork belong to the parent's HDF5 state: forget, don't close.
            self._handles = {}
            self._pid = pid
        h = self._handles.get(i)
        if h is None:
            if len(self._handles) >= MAX_OPEN_SHARDS:
                self._handles.pop(next(iter(self._handles))).close()
            h = self._handles[i] = _open_shard(self.paths[i])
        return h

    @property
    def open_count(self) -> int:
        """Handles open in the current process (0 right after construction or fork)."""
        return len(self._handles) if self._pid == os.getpid() else 0

    def close(self) -> None:
        if self._pid == os.getpid():
            for h in self._handles.values():
                try:
                    h.close()
                except Exception:  # closing at interpreter exit may find h5py half torn down
                    pass
        self._handles = {}

    def __getstate__(self) -> dict:  # pickling (spawn workers) carries paths only
        return {"paths": self.paths, "_pid": None, "_handles": {}}


# ------------------------------------------------------------------- pure helpers
def normalize_observed(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre c (3,) = mean of points (P,3) and scale D = 2 max ||p - c|| (docs/pipeline.md, "Datasets").

    p_hat = (p - c) / D lies in a ball of radius 0.5.
    """
    c = points.mean(axis=0)
    D = 2.0 * float(np.sqrt(((points - c) ** 2).sum(axis=1).max()))
    if not D > 0:
        raise ValueError("observed points are all identical: cannot normalise (D = 0)")
    return c, D


def _as_tensor(x: np.ndarray, dtype=torch.float32) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).to(dtype)


# --------------------------------------------------------------------- instances
class InstanceDataset(Dataset):
    """One sample per instance of the selected categories with >= ``min_points`` valid pixels.

    Args:
        roots: dataset directories (each with dataset.json); samples are concatenated in order.
        categories: category names defining the 0-based ``category`` label; instances of other
            categories are left out. ``None``: every category of the roots, in order of first
            appearance (first root's order first).
        n_points: observed points per sample (``points``/``nocs``).
        max_source_points: cap on the registration point set (``full_points``/``full_nocs``), the
            registration net's ``max_source_points``.
        n_model_points: size of the ``model_points``/``complete_points`` subsample.
        min_points: instances with fewer valid pixels (mask and depth > 0) are left out
            (the reference's 32-pixel validity rule).
        augment: SGPA-style augmentation (a global shift U(-0.01, 0.01) m per axis added to the
            observations and the translation; per-point jitter N(0, 0.001) clipped to ±0.005 m).
        seed: base of the per-sample RNG ``default_rng([seed, epoch, index])``.
        canonical_symmetry: for instances of a category with symmetry ``y`` replace the pose by
            its equivalent with the canonical yaw and rotate the NOCS with it (:mod:`.symmetry`;
            SGPA's training-time rule), so their NOCS targets are a function of the observation.
            Mugs keep their true NOCS whether the handle is visible or not (SGPA), and
            ``model_points`` are never rotated.

    Sample (torch tensors, float32 unless stated; the points by
    :func:`drpose.data.observed.observed_points`, as the estimator extracts them):
        points (n_points,3) metric camera frame; nocs (n_points,3) their GT NOCS;
        full_points, full_nocs (L,3) with L = min(valid pixels, max_source_points) (variable: batch
        with :func:`collate_instances`); category () int64 0-based; symmetric () bool (its
        category has symmetry ``y``); model_points (n_model_points,3) complete surface points in NOCS;
        complete_points (n_model_points,3) = ((s R0 model_points + t) - c) / D with R0 the shard's
        rotation, the complete shape in the normalisation of ``points`` (c = norm_center (3,),
        D = norm_scale ());
        sRT (4,4); R (3,3); t (3,); s (); size (3,) NOCS extents; handle_visible () bool;
        sample, root, shard (global shard number), frame (in shard), instance (k in mask): () int64.
    """

    def __init__(
        self,
        roots: Sequence[str | Path],
        *,
        categories: Sequence[str] | None = None,
        n_points: int = 1024,
        max_source_points: int = 6000,
        n_model_points: int = 1024,
        min_points: int = 32,
        augment: bool = False,
        seed: int = 0,
        canonical_symmetry: bool = True,
    ):
        if isinstance(roots, (str, Path)):
            roots = [roots]
        if not roots:
            raise ValueError("InstanceDataset needs at least one dataset directory")
        for name, v in (("n_points", n_points), ("max_source_points", max_source_points),
                        ("n_model_points", n_model_points), ("min_points", min_points)):
            if int(v) < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.n_points, self.max_source_points, self.n_model_points = int(n_points), int(max_source_points), int(n_model_points)
        self.min_points, self.augment, self.seed = int(min_points), bool(augment), int(seed)
        self.canonical_symmetry = bool(canonical_symmetry)
        self.epoch = 0

        indices = [read_dataset(r) for r in roots]
        if categories is None:
            categories = []
            for idx, _ in indices:
                for c in idx.categories:
                    if c["name"] not in categories:
                        categories.append(str(c["name"]))
        self.categories: list[str] = check_run_categories(categories, indices, roots)
        self.symmetry: dict[str, str] = {}
        for idx, _ in indices:
            for c in idx.categories:
                self.symmetry.setdefault(str(c["name"]), str(c.get("symmetry", "none")))

        self.shards: list[ShardInfo] = []
        self.roots = [Path(r) for r in roots]
        self._model_keys: list[str] = []
        key_ids: dict[str, int] = {}
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("root", "shard", "row", "frame", "k", "cat", "model")}
        for ri, (idx, tables) in enumerate(indices):
            lut = category_labels(idx, self.categories)  # -1 = not selected, distractors included
            for info, tab in zip(idx.shards, tables):
                si = len(self.shards)
                self.shards.append(info)
                label = lut[checked_categories(idx, info, tab)]
                keep = np.flatnonzero((label >= 0) & (tab["visible_pixels"] >= self.min_points))
                mids = np.array([key_ids.setdefault(m, len(key_ids)) for m in tab["model"][keep]], np.int64)
                cols["root"].append(np.full(len(keep), ri, np.int32))
                cols["shard"].append(np.full(len(keep), si, np.int32))
                cols["row"].append(keep.astype(np.int32))
                cols["frame"].append(tab["frame"][keep].astype(np.int32))
                cols["k"].append(tab["index"][keep].astype(np.int32))
                cols["cat"].append(label[keep].astype(np.int32))
                cols["model"].append(mids.astype(np.int32))
        self._model_keys = list(key_ids)
        self._index = {k: (np.concatenate(v) if v else np.zeros(0, np.int32)) for k, v in cols.items()}
        self._files = _LazyShards([s.path for s in self.shards])

    # -- bookkeeping
    def __len__(self) -> int:
        return int(self._index["shard"].shape[0])

    def set_epoch(self, epoch: int) -> None:
        """Select the random stream of ``epoch`` (resampling and augmentation)."""
        self.epoch = int(epoch)

    def describe(self, i: int) -> dict[str, Any]:
        """Where sample ``i`` comes from: shard path, frame in shard, instance value k."""
        i = self._check_index(i)
        return {"shard": str(self.shards[self._index["shard"][i]].path), "frame": int(self._index["frame"][i]),
                "instance": int(self._index["k"][i]), "category": self.categories[self._index["cat"][i]]}

    def category_counts(self) -> dict[str, int]:
        counts = np.bincount(self._index["cat"], minlength=len(self.categories))
        return {c: int(n) for c, n in zip(self.categories, counts)}

    @property
    def labels(self) -> np.ndarray:
        """(len,) int 0-based category of every sample (for balanced samplers)."""
        return self._index["cat"].copy()

    def close(self) -> None:
        self._files.close()

    def _check_index(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for {n} samples")
        return int(i) % n

    # -- loading
    def __getitem__(self, i: int) -> dict[str, Tensor]:
        i = self._check_index(i)
        si = int(self._index["shard"][i])
        info = self.shards[si]
        f = self._files.get(si)
        fr, k, row = int(self._index["frame"][i]), int(self._index["k"][i]), int(self._index["row"][i])
        key = self._model_keys[int(self._index["model"][i])]
        depth = _read(f, info.path, "depth", fr, fr)
        mask = _read(f, info.path, "mask", fr, fr)
        nocs_img = _read(f, info.path, "nocs", fr, fr)
        R = _read(f, info.path, "instances/R", row, fr).astype(np.float64)
        t = _read(f, info.path, "instances/t", row, fr).astype(np.float64)
        s = float(_read(f, info.path, "instances/s", row, fr))
        size = _read(f, info.path, "instances/size", row, fr).astype(np.float64)
        handle = bool(_read(f, info.path, "instances/handle_visible", row, fr))
        model = _read(f, info.path, f"models/{key}/points").astype(np.float64)

        rng = np.random.default_rng([self.seed, self.epoch, i])
        obs = observed_points(torch.from_numpy(depth.astype(np.float64) * info.depth_unit),
                              torch.from_numpy(mask == k), torch.from_numpy(info.K), rng,
                              cap=self.max_source_points, n_points=self.n_points)
        if obs.num_valid == 0:
            raise _shard_error(info.path, f"frame {fr} instance {k}: no pixels with depth, "
                                          "but the instance table says it is visible")
        full, pick = obs.full.numpy(), obs.pick.numpy()
        rows, cols = obs.pixels.numpy().T
        full_nocs = nocs_img[rows, cols].astype(np.float64)
        if len(model) == 0:
            raise _shard_error(info.path, f"'models/{key}/points' is empty")

        name = self.categories[int(self._index["cat"][i])]
        # Only the category's symmetry canonicalises (SGPA): a mug whose handle is hidden keeps its
        # true NOCS, so near-identical views on either side of the visibility threshold get one
        # target. The shape target is never turned: it stays in the frame of the category prior.
        symmetric = self.symmetry.get(name, "none") == "y"
        R_shape = R
        if symmetric and self.canonical_symmetry:
            M = canonical_yaw_map(R)
            R, full_nocs = R @ M, full_nocs @ M
        model_pts = model[resample_indices(len(model), self.n_model_points, rng)]

        if self.augment:
            shift = rng.uniform(-0.01, 0.01, size=3)
            jitter = np.clip(rng.normal(0.0, 0.001, size=full.shape), -0.005, 0.005)
            full = full + shift + jitter
            t = t + shift
        points = full[pick]  # the resampled set shares the full set's coordinates (and jitter)
        nocs = full_nocs[pick]

        c, D = normalize_observed(points)
        complete = ((s * model_pts @ R_shape.T + t) - c) / D
        sRT = np.eye(4)
        sRT[:3, :3], sRT[:3, 3] = s * R, t
        return {
            "points": _as_tensor(points),
            "nocs": _as_tensor(nocs),
            "full_points": _as_tensor(full),
            "full_nocs": _as_tensor(full_nocs),
            "category": torch.tensor(int(self._index["cat"][i]), dtype=torch.int64),
            "symmetric": torch.tensor(symmetric),
            "model_points": _as_tensor(model_pts),
            "complete_points": _as_tensor(complete),
            "norm_center": _as_tensor(c),
            "norm_scale": torch.tensor(D, dtype=torch.float32),
            "sRT": _as_tensor(sRT),
            "R": _as_tensor(R),
            "t": _as_tensor(t),
            "s": torch.tensor(s, dtype=torch.float32),
            "size": _as_tensor(size),
            "handle_visible": torch.tensor(handle),
            "sample": torch.tensor(i, dtype=torch.int64),
            "root": torch.tensor(int(self._index["root"][i]), dtype=torch.int64),
            "shard": torch.tensor(si, dtype=torch.int64),
            "frame": torch.tensor(fr, dtype=torch.int64),
            "instance": torch.tensor(k, dtype=torch.int64),
        }


VARIABLE_KEYS = ("full_points", "full_nocs")


def collate_instances(batch: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Batch :class:`InstanceDataset` samples.

    Fixed-size entries are stacked (B, ...). ``full_points``/``full_nocs`` (L_b,3) are zero-padded
    to (B, L_max, 3), with ``full_lengths`` (B,) int64 and ``full_mask`` (B, L_max) bool.
    """
    if not batch:
        raise ValueError("cannot collate an empty batch")
    out: dict[str, Tensor] = {}
    for key in batch[0]:
        if key in VARIABLE_KEYS:
            continue
        out[key] = torch.stack([b[key] for b in batch])
    lengths = torch.tensor([b["full_points"].shape[0] for b in batch], dtype=torch.int64)
    L = int(lengths.max())
    for key in VARIABLE_KEYS:
        if key not in batch[0]:
            continue
        x = batch[0][key]
        padded = x.new_zeros((len(batch), L, x.shape[-1]))
        for j, b in enumerate(batch):
            padded[j, : b[key].shape[0]] = b[key]
        out[key] = padded
    out["full_lengths"] = lengths
    out["full_mask"] = torch.arange(L)[None, :] < lengths[:, None]
    return out


# ------------------------------------------------------------------------- frames
class FrameDataset(Dataset):
    """Whole frames of one dataset directory, for evaluation and prediction.

    Item ``i`` (frames in shard order):
        depth (H,W) float32 metres (0 = no depth); mask (H,W) uint8 (k = k-th instance);
        K (3,3) float64; color (H,W,3) uint8 and nocs (H,W,3) float32 when requested;
        instances: dict of index (M,) int64 (k in mask), category (M,) int64 1-based into
        :attr:`categories` (distractors, category 0, only with ``include_distractors``),
        model list[str], R (M,3,3), t (M,3), s (M,), size (M,3), sRT (M,4,4) float64,
        handle_visible (M,) bool, visible_pixels (M,) int64;
        shard (str file name), shard_frame (int, frame in shard), frame_index (int, frame id in
        the split).
    Use ``batch_size=None`` or ``collate_fn=FrameDataset.collate`` (a list) in a DataLoader.
    """

    def __init__(self, root: str | Path, *, include_distractors: bool = False, load_color: bool = False,
                 load_nocs: bool = False):
        self.index, tables = read_dataset(root)
        self.root = Path(root)
        self.categories: list[dict] = self.index.categories
        self.include_distractors, self.load_color, self.load_nocs = include_distractors, load_color, load_nocs
        self._frames = np.array([(si, fr) for si, sh in enumerate(self.index.shards) for fr in range(sh.num_frames)],
                                np.int64).reshape(-1, 2)
        self._files = _LazyShards([s.path for s in self.index.shards])

    def __len__(self) -> int:
        return int(self._frames.shape[0])

    @staticmethod
    def collate(batch: list[dict]) -> list[dict]:
        return list(batch)

    def close(self) -> None:
        self._files.close()

    def __getitem__(self, i: int) -> dict[str, Any]:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        si, fr = (int(v) for v in self._frames[int(i) % n])
        info = self.index.shards[si]
        f = self._files.get(si)
        path = info.path
        rows = np.flatnonzero(_read(f, path, "instances/frame", Ellipsis, fr) == fr)
        if not self.include_distractors:
            rows = rows[_read(f, path, "instances/category", Ellipsis, fr)[rows] > 0]
        table = {k: _read(f, path, f"instances/{k}", Ellipsis, fr)[rows]
                 for k in ("index", "category", "R", "t", "s", "size", "handle_visible", "visible_pixels")}
        models = _read(f, path, "instances/model", _AS_STR, fr)
        item: dict[str, Any] = {
            "depth": torch.from_numpy(_read(f, path, "depth", fr, fr).astype(np.float32) * np.float32(info.depth_unit)),
            "mask": torch.from_numpy(_read(f, path, "mask", fr, fr)),
            "K": torch.from_numpy(info.K.copy()),
        }
        if self.load_color:
            item["color"] = torch.from_numpy(_read(f, path, "color", fr, fr))
        if self.load_nocs:
            item["nocs"] = torch.from_numpy(_read(f, path, "nocs", fr, fr).astype(np.float32))
        frame_index = int(_read(f, path, "frame_index", fr, fr)) if "frame_index" in f else info.first_frame + fr
        m = len(rows)
        sRT = np.tile(np.eye(4), (m, 1, 1))
        sRT[:, :3, :3] = table["s"].astype(np.float64)[:, None, None] * table["R"]
        sRT[:, :3, 3] = table["t"]
        item["instances"] = {
            "index": torch.from_numpy(table["index"].astype(np.int64)),
            "category": torch.from_numpy(table["category"].astype(np.int64)),
            "model": [str(models[r]) for r in rows],
            "R": torch.from_numpy(table["R"].astype(np.float64)),
            "t": torch.from_numpy(table["t"].astype(np.float64)),
            "s": torch.from_numpy(table["s"].astype(np.float64)),
            "size": torch.from_numpy(table["size"].astype(np.float64)),
            "sRT": torch.from_numpy(sRT),
            "handle_visible": torch.from_numpy(table["handle_visible"].astype(bool)),
            "visible_pixels": torch.from_numpy(table["visible_pixels"].astype(np.int64)),
        }
        item.update(shard=info.path.name, shard_frame=fr, frame_index=frame_index)
        return item
