"""The ``drpose-shards`` format (docs/shard-format.md): the one place its facts are written down.

Name, versions, shard file naming, the schema of a shard (datasets with their dims and dtypes,
attributes) and of ``dataset.json``, the manifest reader and the SHA-256 digests. The writer
(``datagen.shards``), the validator (``datagen.validate``) and the reader
(:mod:`drpose.data.shards`) all take them from here, so they cannot drift apart.
Import-light on purpose (no h5py or torch at import): ``datagen`` imports it at start-up.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SUPPORTED_FORMAT_VERSIONS",
    "CHECKSUM_VERSION",
    "SHARD_GLOB",
    "SHARD_RE",
    "MANIFEST",
    "MANIFEST_KEYS",
    "DatasetSpec",
    "SHARD_SCHEMA",
    "SHARD_DATASETS",
    "SHARD_ATTRS",
    "MODEL_POINTS",
    "MODEL_ATTRS",
    "MIN_MODEL_POINTS",
    "DEPTH_UNIT",
    "ShardFormatError",
    "dataset_problems",
    "format_problems",
    "read_manifest",
    "shard_name",
    "sidecar_path",
    "read_sidecar",
    "sha256_file",
]

FORMAT_NAME = "drpose-shards"
# 2: every HDF5 dataset carries per-chunk Fletcher-32 checksums, and ``instances/model`` is a
# fixed-length UTF-8 string (variable-length strings live in the global heap, which HDF5 can
# neither filter nor checksum).
FORMAT_VERSION = 2
SUPPORTED_FORMAT_VERSIONS = (1, 2)
CHECKSUM_VERSION = 2  # first version whose datasets all carry fletcher32
SHARD_GLOB = "shard-*.h5"
SHARD_RE = re.compile(r"^shard-\d{5,}\.h5$")
HEX64 = re.compile(r"^[0-9a-f]{64}$")
MANIFEST = "dataset.json"
# dataset.json's keys and their JSON types, in the order the generator writes them.
MANIFEST_KEYS: dict[str, type] = {
    "format": str, "format_version": int, "generator": str, "split": str, "seed": int, "config": dict,
    "categories": list, "intrinsics": list, "image_size": list, "num_frames": int, "frames_per_shard": int,
    "shards": list, "complete": bool, "skipped_meshes": list, "models": dict,
}  # fmt: skip


class ShardFormatError(ValueError):
    """A dataset directory or shard does not follow the shard format; the message names the file."""


# ------------------------------------------------------------------------------ shard schema
# Symbolic sizes: frames in the shard, image rows and columns, instance rows, model points.
N, H, W, M, P = "N", "H", "W", "M", "P"
# What a reader accepts where the exact dtype does not matter.
INTEGER, FLOAT, BOOL, STRING = "integer", "float", "bool", "string"
UTF8_FIXED = "utf-8 fixed-length"  # HDF5 can checksum it (version 2)
UTF8_VLEN = "utf-8 variable-length"  # in the global heap: no checksum (version 1)


@dataclass(frozen=True)
class DatasetSpec:
    """One HDF5 dataset of a shard.

    dims: its shape, symbolic (N, H, W, M, P) or fixed. dtype: what the current version
    writes (a numpy dtype name, or UTF8_FIXED); ``older``: ``(version, dtype)`` where an older
    version wrote another. accept: what a reader takes, numpy dtype names or one kind
    (INTEGER, FLOAT, BOOL, STRING). per_frame: an image, stored one LZF chunk per frame so
    that reading a frame touches only its bytes; the others are one uncompressed chunk.
    """

    key: str
    dims: tuple[str | int, ...]
    dtype: str
    accept: tuple[str, ...]
    per_frame: bool = False
    older: tuple[tuple[int, str], ...] = ()

    def dtype_in(self, version: int) -> str:
        """The dtype format ``version`` writes."""
        return dict(self.older).get(version, self.dtype)

    def accepts(self, dtype) -> bool:
        """Whether a reader takes an HDF5 dataset of numpy ``dtype`` (h5py's, strings included)."""
        import h5py
        import numpy as np

        kind = {INTEGER: "iu", FLOAT: "f", BOOL: "b"}.get(self.accept[0])
        if kind is not None:
            return dtype.kind in kind
        if self.accept[0] == STRING:
            return h5py.check_string_dtype(dtype) is not None
        return any(dtype == np.dtype(a) for a in self.accept)


# In the order the writer creates them (the order is part of the bytes of a shard).
SHARD_SCHEMA: tuple[DatasetSpec, ...] = (
    DatasetSpec("color", (N, H, W, 3), "uint8", ("uint8",), per_frame=True),  # RGB
    DatasetSpec("depth", (N, H, W), "uint16", ("uint16",), per_frame=True),  # millimetres, 0 = none
    DatasetSpec("mask", (N, H, W), "uint8", ("uint8",), per_frame=True),  # 0 = background, k = instance k
    DatasetSpec("nocs", (N, H, W, 3), "float16", ("float16", "float32"), per_frame=True),
    DatasetSpec("frame_index", (N,), "int64", (INTEGER,)),  # global frame index in the split
    DatasetSpec("camera_pose", (N, 4, 4), "float64", (FLOAT,)),  # camera-to-world
    DatasetSpec("instances/frame", (M,), "int32", (INTEGER,)),  # frame in the shard
    DatasetSpec("instances/index", (M,), "uint8", (INTEGER,)),  # k in mask
    DatasetSpec("instances/category", (M,), "int32", (INTEGER,)),  # 1-based, 0 = distractor
    DatasetSpec("instances/model", (M,), UTF8_FIXED, (STRING,), older=((1, UTF8_VLEN),)),  # key into models/
    DatasetSpec("instances/R", (M, 3, 3), "float64", (FLOAT,)),
    DatasetSpec("instances/t", (M, 3), "float64", (FLOAT,)),  # metres
    DatasetSpec("instances/s", (M,), "float64", (FLOAT,)),  # metres
    DatasetSpec("instances/size", (M, 3), "float64", (FLOAT,)),  # NOCS box extents
    DatasetSpec("instances/handle_visible", (M,), "bool", (BOOL,)),
    DatasetSpec("instances/visible_pixels", (M,), "int32", (INTEGER,)),  # mask == k and depth > 0
)
SHARD_DATASETS = tuple(spec.key for spec in SHARD_SCHEMA)
# Complete surface points of each model the shard's instances use, in NOCS.
MODEL_POINTS = DatasetSpec("models/{key}/points", (P, 3), "float32", ("float32",))
MODEL_ATTRS = ("category", "source")
MIN_MODEL_POINTS = 2048
DEPTH_UNIT = 0.001  # metres per unit of ``depth``
# Shard attributes, each with the dataset.json fact it must agree with.
SHARD_ATTRS: dict[str, str] = {
    "format_version": "format_version",
    "split": "split",
    "first_frame": "the shard entry's first_frame",
    "num_frames": "the shard entry's frames (N)",
    "width": "image_size[0] (W)",
    "height": "image_size[1] (H)",
    "depth_unit": f"{DEPTH_UNIT} (depth is millimetres)",
    "K": "intrinsics, (3,3) float64",
}


def dataset_problems(f, sizes: dict[str, int]) -> Iterator[str]:
    """One line per dataset of :data:`SHARD_SCHEMA` that the open shard ``f`` lacks or has wrong.

    Args:
        f: an open ``h5py.File``.
        sizes: symbol -> size (N, H, W, M) known beforehand. A symbol not given is taken from
            the first dataset that has it, in schema order, and added to ``sizes``; the other
            datasets must agree with it.

    Yields:
        ``missing dataset 'depth'``, ``'mask' has shape (2, 120, 159), expected (N, H, W) =
        (2, 120, 160)``, ``'depth' has dtype float32, expected uint16``, ...
    """
    import h5py

    for spec in SHARD_SCHEMA:
        key = spec.key
        if key not in f:
            yield f"missing dataset '{key}'"
            continue
        ds = f[key]
        if not isinstance(ds, h5py.Dataset):
            yield f"'{key}' is not a dataset"
            continue
        shape = tuple(ds.shape)
        symbolic = "(" + ", ".join(str(d) for d in spec.dims) + ")"
        if len(shape) != len(spec.dims):
            yield f"'{key}' has shape {shape}, expected {symbolic}"
            continue
        for d, n in zip(spec.dims, shape):
            if isinstance(d, str):
                sizes.setdefault(d, n)
        want = tuple(sizes[d] if isinstance(d, str) else d for d in spec.dims)
        if shape != want:
            yield f"'{key}' has shape {shape}, expected {symbolic} = {want}"
        elif not spec.accepts(ds.dtype):
            yield f"'{key}' has dtype {ds.dtype}, expected {' or '.join(spec.accept)}"


# ------------------------------------------------------------------------------ dataset.json
def format_problems(meta: dict[str, Any]) -> list[str]:
    """Why a parsed dataset.json is not of a format and version this code reads (empty: it is)."""
    out = []
    if meta.get("format") != FORMAT_NAME:
        out.append(f"'format' is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("format_version") not in SUPPORTED_FORMAT_VERSIONS:
        out.append(f"format_version {meta.get('format_version')!r} is not supported "
                   f"(this reader knows {list(SUPPORTED_FORMAT_VERSIONS)})")
    return out


def read_manifest(root: str | Path, *, check_format: bool = True) -> dict[str, Any]:
    """The parsed ``root/dataset.json``.

    check_format: also refuse another format name or an unsupported version (the validator
    reports those itself, as lines).

    Raises:
        ShardFormatError: naming the file: missing, unreadable, not a JSON object, or (with
            ``check_format``) of another format or version.
    """
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        why = ("not a drpose-shards dataset directory, or rendering never finished a shard" if root.is_dir()
               else f"{root} is not a directory")
        raise ShardFormatError(f"{path}: no {MANIFEST} ({why})")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise ShardFormatError(f"{path}: cannot read: {e}") from None
    except json.JSONDecodeError as e:
        raise ShardFormatError(f"{path}: invalid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise ShardFormatError(f"{path}: top level must be a JSON object")
    if check_format and (problems := format_problems(meta)):
        raise ShardFormatError(f"{path}: {'; '.join(problems)}")
    return meta


# ------------------------------------------------------------------------------ files, digests
def shard_name(index: int) -> str:
    """File name of shard ``index`` (0-based): ``shard-00003.h5``."""
    return f"shard-{index:05d}.h5"


def sidecar_path(shard: Path) -> Path:
    """``<shard>.sha256``: the writer's record of the digest of the bytes it wrote."""
    shard = Path(shard)
    return shard.with_name(shard.name + ".sha256")


def read_sidecar(shard: Path) -> Optional[str]:
    """The 64-hex digest in ``<shard>.sha256``, or None when it is missing or garbled."""
    try:
        text = sidecar_path(shard).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None
    return text if HEX64.match(text) else None


def sha256_file(path: Path, chunk: int = 1 << 20, progress: Optional[Callable[[int], None]] = None) -> str:
    """Hex SHA-256 of a file, streamed in ``chunk``-byte reads; ``progress(n)`` gets each read's size."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            if progress is not None:
                progress(len(block))
    return h.hexdigest()
