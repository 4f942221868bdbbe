"""Which mesh models each category uses, and their train/val instance split.

Sources per category (``CategoryConfig.source``):
- ``procedural``: ``models`` instances, each with a seed derived from
  (data seed, category name, index) through ``np.random.SeedSequence``;
- ``shapenet``: ``<shapenet_root>/<synset>/<model>/models/model_normalized.obj``, sorted
  by model id, the first ``models`` of them;
- ``folder``: mesh files (.obj/.ply/.stl/.glb/.gltf/.off, searched recursively, hidden
  names skipped) sorted by relative path, the first ``models`` of them.

Split: per category a seeded permutation puts ``round(val_fraction * n)`` instances in
'val' (at least one in each split when n >= 2 and val_fraction > 0; a lone instance is
'train'). The 'test' split renders the 'val' instances: held-out shapes are what both
measure, and a third disjoint set would starve small categories.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np

from datagen.config import NOCS_SYNSETS, CategoryConfig, DataConfig

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
SHAPENET_MODEL_FILE = Path("models") / "model_normalized.obj"
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")
# Stream tags that keep the seed streams of different purposes apart.
_PROCEDURAL_STREAM = 1
_SPLIT_STREAM = 2


@dataclass(frozen=True)
class ModelSpec:
    """One mesh instance. ``key`` is unique, stable and safe as an HDF5 name ([A-Za-z0-9_.-])."""

    key: str
    category: str
    source: Literal["procedural", "shapenet", "folder"]
    path: Optional[Path]
    seed: Optional[int]
    split: Literal["train", "val"]


def _short_hash(text: str, n: int = 8) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:n]


def safe_name(text: str) -> str:
    """``text`` with characters outside [A-Za-z0-9_.-] replaced by '_'; a hash is appended
    when anything was replaced, so distinct inputs stay distinct."""
    clean = _UNSAFE.sub("_", text)
    return clean if clean == text and clean else f"{clean}-{_short_hash(text)}"


def _name_entropy(name: str) -> int:
    # Stable across processes and runs (Python's hash() is salted per process).
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "little")


def _seed_sequence(seed: int, name: str, *stream: int) -> np.random.SeedSequence:
    # SeedSequence needs non-negative entropy; fold a negative config seed into 64 bits.
    return np.random.SeedSequence([seed % 2**64, _name_entropy(name), *stream])


def procedural_seed(seed: int, category: str, index: int) -> int:
    """Seed (63-bit int) of the ``index``-th procedural instance of ``category``."""
    hi, lo = _seed_sequence(seed, category, _PROCEDURAL_STREAM, index).generate_state(2, np.uint32)
    return ((int(hi) << 32) | int(lo)) & (2**63 - 1)


def _procedural_entries(cat: CategoryConfig, seed: int) -> list[tuple[str, Optional[Path], Optional[int]]]:
    prefix = safe_name(cat.name)
    return [(f"{prefix}-proc-{i:04d}", None, procedural_seed(seed, cat.name, i)) for i in range(cat.models)]


def _shapenet_entries(cat: CategoryConfig, root: Optional[Path]) -> list[tuple[str, Optional[Path], Optional[int]]]:
    if root is None:
        raise ValueError(f"category '{cat.name}': source 'shapenet' needs data.meshes.shapenet_root")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"category '{cat.name}': ShapeNet root {root} is not a directory")
    synset = cat.synset or NOCS_SYNSETS.get(cat.name)
    if synset is None:
        raise ValueError(f"category '{cat.name}': no NOCS synset for this name; set 'synset'")
    synset_dir = root / synset
    if not synset_dir.is_dir():
        raise FileNotFoundError(f"category '{cat.name}': synset folder {synset_dir} not found")
    prefix = safe_name(cat.name)
    out = []
    for model_dir in sorted(p for p in synset_dir.iterdir() if p.is_dir()):
        obj = model_dir / SHAPENET_MODEL_FILE
        if obj.is_file():  # a few ShapeNet entries lack the normalised model
            out.append((f"{prefix}-sn-{safe_name(model_dir.name)}", obj, None))
        if len(out) == cat.models:
            break
    if not out:
        raise FileNotFoundError(f"category '{cat.name}': no */{SHAPENET_MODEL_FILE.as_posix()} under {synset_dir}")
    return out


def _folder_entries(cat: CategoryConfig) -> list[tuple[str, Optional[Path], Optional[int]]]:
    folder = Path(cat.folder) if cat.folder is not None else None
    if folder is None or not folder.is_dir():
        raise FileNotFoundError(f"category '{cat.name}': mesh folder {folder} not found")
    files = sorted(
        (p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES
         and not any(part.startswith(".") for part in p.relative_to(folder).parts)),
        key=lambda p: p.relative_to(folder).as_posix(),
    )
    if not files:
        raise FileNotFoundError(
            f"category '{cat.name}': no mesh files ({', '.join(MESH_SUFFIXES)}) in {folder}"
        )
    # Over the full listing (before the cap) so a key does not depend on ``models``.
    stems = [safe_name(p.stem) for p in files]
    prefix = safe_name(cat.name)
    out = []
    for p, stem in zip(files[: cat.models], stems):
        rel = p.relative_to(folder).as_posix()
        if stems.count(stem) > 1:  # same stem in two sub-folders or with two suffixes
            stem = f"{stem}-{_short_hash(rel)}"
        out.append((f"{prefix}-{stem}", p, None))
    return out


def split_assignment(n: int, val_fraction: float, seed: int, category: str) -> list[str]:
    """'train' / 'val' for each of ``n`` instances of ``category`` (seeded permutation)."""
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    elif n < 2:
        n_val = 0
    perm = np.random.default_rng(_seed_sequence(seed, category, _SPLIT_STREAM)).permutation(n)
    split = ["train"] * n
    for i in perm[:n_val]:
        split[int(i)] = "val"
    return split


def list_models(cfg: DataConfig) -> list[ModelSpec]:
    """All model instances of ``cfg.categories``, in category order then listing order.

    Raises FileNotFoundError naming a missing ShapeNet root / synset / mesh folder, and
    ValueError for a configuration that cannot be listed (or keys that collide).
    """
    models: list[ModelSpec] = []
    for cat in cfg.categories:
        if cat.source == "procedural":
            entries = _procedural_entries(cat, cfg.seed)
        elif cat.source == "shapenet":
            entries = _shapenet_entries(cat, cfg.meshes.shapenet_root)
        elif cat.source == "folder":
            entries = _folder_entries(cat)
        else:  # guarded by CategoryConfig; kept for a clear message if the Literal grows
            raise ValueError(f"category '{cat.name}': unknown source '{cat.source}'")
        splits = split_assignment(len(entries), cfg.meshes.val_fraction, cfg.seed, cat.name)
        for (key, path, seed), split in zip(entries, splits):
            models.append(ModelSpec(key, cat.name, cat.source, path, seed, split))
    keys = [m.key for m in models]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"model keys collide: {dup[:5]} (rename the categories or files)")
    return models


def split_models(models: list[ModelSpec], split: str) -> list[ModelSpec]:
    """Instances used by a frame split: 'train' -> train instances; 'val' and 'test' -> val instances."""
    if split not in ("train", "val", "test"):
        raise ValueError(f"split '{split}': splits are train, val, test")
    want = "train" if split == "train" else "val"
    return [m for m in models if m.split == want]
