"""HDF5 shard writing and the dataset index (``dataset.json``). Schema: docs/shard-format.md.

A shard is written under a temporary name and renamed when complete, so a shard file
that exists is whole; its SHA-256 sits beside it in ``<shard>.sha256``.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from datagen import FORMAT_VERSION, __version__
from drpose.utils.io import atomic_path, write_json_atomic, write_text_atomic

SHARD_GLOB = "shard-*.h5"


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.h5"


@dataclass
class FrameRecord:
    """One rendered frame and its instance table rows."""

    frame_index: int
    color: np.ndarray  # (H,W,3) uint8
    depth_mm: np.ndarray  # (H,W) uint16
    mask: np.ndarray  # (H,W) uint8
    nocs: np.ndarray  # (H,W,3) float32
    camera_pose: np.ndarray  # (4,4)
    instances: list[dict] = field(default_factory=list)  # keys: index category model R t s size handle_visible visible_pixels


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def _chunks(shape: tuple[int, ...]) -> tuple[int, ...]:
    return (1,) + tuple(shape[1:])  # one frame per chunk: random access per frame


def write_shard(path: Path, frames: list[FrameRecord], models: dict[str, dict], attrs: dict) -> str:
    """Write a shard atomically; returns its SHA-256 (also stored in ``<path>.sha256``).

    models: key -> {"points": (P,3) float32, "category": str, "source": str}.
    attrs: shard attributes (K, width, height, split, first_frame ...).
    """
    n = len(frames)
    with atomic_path(path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w", track_order=True) as f:
            for k, v in attrs.items():
                f.attrs[k] = v
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["num_frames"] = n
            f.attrs["depth_unit"] = 0.001

            def stack(name, arrs, dtype):
                a = np.stack(arrs).astype(dtype, copy=False)
                f.create_dataset(name, data=a, chunks=_chunks(a.shape), compression="lzf", shuffle=a.itemsize > 1)

            stack("color", [fr.color for fr in frames], np.uint8)
            stack("depth", [fr.depth_mm for fr in frames], np.uint16)
            stack("mask", [fr.mask for fr in frames], np.uint8)
            stack("nocs", [fr.nocs for fr in frames], np.float16)
            f.create_dataset("frame_index", data=np.array([fr.frame_index for fr in frames], np.int64))
            f.create_dataset("camera_pose", data=np.stack([fr.camera_pose for fr in frames]).astype(np.float64))

            rows = [(i, inst) for i, fr in enumerate(frames) for inst in fr.instances]
            g = f.create_group("instances")
            col = lambda key, dtype, shape=(): np.array(  # noqa: E731
                [r[1][key] for r in rows], dtype=dtype).reshape((len(rows),) + shape)
            g.create_dataset("frame", data=np.array([r[0] for r in rows], np.int32))
            g.create_dataset("index", data=col("index", np.uint8))
            g.create_dataset("category", data=col("category", np.int32))
            g.create_dataset("model", data=np.array([r[1]["model"] for r in rows], dtype=object),
                             dtype=h5py.string_dtype("utf-8"))
            g.create_dataset("R", data=col("R", np.float64, (3, 3)))
            g.create_dataset("t", data=col("t", np.float64, (3,)))
            g.create_dataset("s", data=col("s", np.float64))
            g.create_dataset("size", data=col("size", np.float64, (3,)))
            g.create_dataset("handle_visible", data=col("handle_visible", bool))
            g.create_dataset("visible_pixels", data=col("visible_pixels", np.int32))

            mg = f.create_group("models")
            for key in sorted(models):
                m = models[key]
                d = mg.create_group(key)
                d.create_dataset("points", data=np.asarray(m["points"], np.float32))
                d.attrs["category"] = m["category"]
                d.attrs["source"] = m["source"]
        digest = sha256_file(tmp)
    write_text_atomic(Path(str(path) + ".sha256"), digest + "\n")
    return digest


def shard_checksum(path: Path) -> str:
    """The shard's SHA-256, from its sidecar when present (else computed and cached)."""
    side = Path(str(path) + ".sha256")
    if side.exists():
        text = side.read_text().strip()
        if len(text) == 64:
            return text
    digest = sha256_file(path)
    write_text_atomic(side, digest + "\n")
    return digest


def remove_leftovers(root: Path) -> list[Path]:
    """Delete temporary files of an interrupted run (``.tmp-*``); returns what was removed."""
    removed = []
    for p in root.glob(".tmp-*"):
        p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def write_dataset_index(root: Path, *, split: str, seed: int, config: dict, categories: list[dict],
                        K: np.ndarray, image_size: tuple[int, int], num_frames: int, frames_per_shard: int,
                        expected_shards: int, skipped: list[dict], models: dict[str, dict]) -> dict:
    """(Re)write dataset.json from the shards present in ``root``. Returns the index."""
    shards = []
    for i in range(expected_shards):
        p = root / shard_name(i)
        if p.exists():
            first = i * frames_per_shard
            shards.append({"file": p.name, "first_frame": first,
                           "frames": min(frames_per_shard, num_frames - first), "sha256": shard_checksum(p)})
    index = {
        "format": "drpose-shards",
        "format_version": FORMAT_VERSION,
        "generator": f"drpose-data {__version__}",
        "split": split,
        "seed": seed,
        "config": config,
        "categories": categories,
        "intrinsics": np.asarray(K, float).tolist(),
        "image_size": list(image_size),
        "num_frames": num_frames,
        "frames_per_shard": frames_per_shard,
        "shards": shards,
        "complete": len(shards) == expected_shards,
        "skipped_meshes": skipped,
        "models": models,
    }
    write_json_atomic(root / "dataset.json", index)
    return index


def read_dataset_index(root: Path) -> dict:
    """Read ``root/dataset.json`` with errors that name the file."""
    p = Path(root) / "dataset.json"
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: no dataset.json (not a rendered dataset, or rendering never finished a shard)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: corrupt JSON: {e}") from None
