"""Facts of the ``drpose-shards`` format (docs/shard-format.md) that writers and readers share.

One owner for the format name, its versions, shard file naming and the SHA-256 digests, so
the generator (``datagen``), the validator and the reader (:mod:`drpose.data.shards`) cannot
drift apart. Import-light on purpose (no h5py, no torch): ``datagen`` imports it at start-up.
"""
from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Callable, Optional

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SUPPORTED_FORMAT_VERSIONS",
    "CHECKSUM_VERSION",
    "SHARD_GLOB",
    "SHARD_RE",
    "SHARD_DATASETS",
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
# The datasets every shard holds besides ``models/<key>/points`` (shapes: docs/shard-format.md).
SHARD_DATASETS = (
    "color", "depth", "mask", "nocs", "frame_index", "camera_pose",
    "instances/frame", "instances/index", "instances/category", "instances/model", "instances/R",
    "instances/t", "instances/s", "instances/size", "instances/handle_visible", "instances/visible_pixels",
)
HEX64 = re.compile(r"^[0-9a-f]{64}$")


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
