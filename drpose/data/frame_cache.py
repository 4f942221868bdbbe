"""Decoded shard frames kept in memory, so that a training epoch after the first one reads
no HDF5 chunk again (docs/pipeline.md, "Frame cache").

A shard stores each frame's colour, depth and mask as compressed, checksummed chunks; a
640x480 frame takes a few milliseconds to decode per key, which a segmentation training step
of 8 frames pays on every step. :class:`FrameCache` keeps whole decoded frames up to a memory
budget (the first ones read, never evicted: a training loop visits every frame once an epoch,
so which ones stay makes no difference) and hands out copies of them or of windows into them.
A window read through the cache equals the same window read from the shard, so a dataset's
samples do not depend on the budget.

One cache may serve several datasets of the same process (the segment stage's net and
classifier read the same frames). It lives per process: a DataLoader worker starts with a
copy of what its parent had cached, and what it adds is gone with it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .shards import _read

__all__ = ["FrameCache"]


class FrameCache:
    """Whole decoded frames ``f[key][frame]`` of shards, up to ``mb`` MiB (0: none are kept).

    :meth:`read` returns ``f[key][frame][window]`` as a new array, whether it came from
    memory or the file.
    """

    def __init__(self, mb: float = 0.0):
        if not mb >= 0:
            raise ValueError(f"frame cache size must be >= 0 MiB, got {mb}")
        self.budget = int(mb * 2**20)
        self.bytes = 0
        self._frames: dict[tuple[str, str, int], np.ndarray] = {}
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._frames)

    def read(self, f: h5py.File, path: Path, key: str, frame: int, window: Any = ()) -> np.ndarray:
        """``f[key][frame][window]`` (``window`` a tuple of slices over the frame's axes, () =
        the whole frame) as a new writable array. ``path`` names the shard in errors and keys
        the cache. The first read of a frame within the budget decodes the whole frame and keeps
        it; beyond the budget only the window is read."""
        frame = int(frame)
        k = (str(path), key, frame)
        hit = self._frames.get(k)
        if hit is not None:
            self.hits += 1
            return hit[window].copy()
        self.misses += 1
        if self.budget > 0 and key in f:  # a missing key: _read's error below
            ds = f[key]
            need = int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize
            if self.bytes + need <= self.budget:
                full = _read(f, path, key, frame, frame)
                full.setflags(write=False)  # handed out only as copies
                self._frames[k] = full
                self.bytes += full.nbytes
                return full[window].copy()
        return _read(f, path, key, (frame, *window) if window else frame, frame)
