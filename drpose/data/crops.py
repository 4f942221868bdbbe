"""Instance crops for the segmenter's per-instance classifier (docs/networks.md, Segmentation,
"Instance classifier").

:class:`InstanceCropDataset` reads ``drpose-shards`` directories (docs/shard-format.md) one
sample per visible instance of the run's categories: the S x S crop of
:func:`drpose.models.segmentation.classifier.instance_crops` around its ground-truth mask, cut
out of the frame at full resolution, and its 0-based category. Shards are opened lazily per
process as in :mod:`.shards`, so the dataset pickles into DataLoader workers. Sample ``i`` of
epoch ``e`` draws every random choice from ``np.random.default_rng([seed, e, i])``.

Only a window of the frame around the instance is read into a sample: its mask's bounding
box and every crop box the augmentation can draw (without augmentation, the one box). It is a
fixed function of the shard, so with ``cache_mb`` the decoded windows (stored colour, depth in
depth units and mask, about 0.2 MB for an object of 130 pixels) stay in memory: after the first
epoch a sample costs its augmentation and resampling (~2 ms) instead of decompressing a
640x480 frame (~10 ms). The height channel's table plane is fitted once per frame on every
4th pixel (:func:`frame_plane`) and kept (3 numbers a frame, whatever ``cache_mb``).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from drpose.models.segmentation.classifier import boxes_from_extents, instance_crops
from drpose.models.segmentation.plane import frame_plane, plane_height

from .noise import DepthNoise, add_depth_noise
from .segmentation import ColorJitter, checked_augmentation, jitter_color
from .shards import (ShardFormatError, ShardInfo, _LazyShards, _read, category_labels, check_run_categories,
                     checked_categories, read_dataset)

__all__ = ["InstanceCropDataset", "coarsen_mask"]


@dataclasses.dataclass(frozen=True)
class _Window:
    """The part of a frame a sample reads: rows/columns from ``origin`` (row, column) on."""

    origin: tuple[int, int]
    color: np.ndarray  # (h, w, 3) uint8
    depth: np.ndarray  # (h, w) as stored (depth units, 0 = none)
    mask: np.ndarray  # (h, w) bool, the instance
    extent: tuple[int, int, int, int]  # its first/last row, first/last column in the window
    depth_unit: float
    plane: tuple[Tensor, bool]  # frame_plane of the whole frame

    @property
    def nbytes(self) -> int:
        return self.color.nbytes + self.depth.nbytes + self.mask.nbytes


def coarsen_mask(mask: Tensor, radius: int, threshold: float) -> Tensor:
    """Mean of ``mask`` (S, S) 0/1 over a (2 radius + 1)^2 window, thresholded: a mask whose
    boundary moves by up to ``radius`` pixels and loses thin parts, like a mask upsampled from
    the segmenter's stride-4 output. Returns (S, S) float 0/1; radius 0 is the identity."""
    if radius <= 0:
        return mask.float()
    k = 2 * radius + 1
    mean = F.avg_pool2d(mask.float()[None, None], k, stride=1, padding=radius, count_include_pad=False)[0, 0]
    return (mean > threshold).float()


class InstanceCropDataset(Dataset):
    """One sample per instance of ``categories`` with at least ``min_pixels`` visible pixels.

    Args:
        roots: dataset directories (each with dataset.json); samples are concatenated in order.
        categories: the run's category names; name j is label j. Instances of other categories
            and distractors are left out.
        crop_size, margin: S and the box margin of :func:`instance_crops`.
        augment: per sample, in this order of draws: box jitter (centre shift uniform in
            +-``box_shift`` of the side, side x a log-uniform factor in ``box_scale``),
            horizontal flip (p 0.5), colour jitter (``color_jitter``), depth noise
            (``noise`` with probability ``noise_prob``; ``holes`` thinned to the window's share
            of the frame), mask coarsening (:func:`coarsen_mask`, probability ``mask_jitter``,
            radius 1..3, threshold uniform in [0.3, 0.7]).
        seed: base of the per-sample RNG ``default_rng([seed, epoch, index])``.
        min_pixels: instances with fewer mask pixels with depth (the shard's ``visible_pixels``)
            are skipped; :attr:`skipped` counts them per category.
        use_height, depth_scale, height_scale: the crop channels (as the classifier's config).
        cache_mb: memory for decoded windows (per process; samples beyond it are read each
            time). Caching changes no value; it pays with ``num_workers`` 0 (workers are
            restarted every epoch and lose theirs).

    Sample: crop (Cin, S, S) float32 (channels as :func:`instance_crops`), label () int64 0-based.
    """

    def __init__(
        self,
        roots: Sequence[str | Path] | str | Path,
        categories: Sequence[str],
        *,
        crop_size: int = 64,
        margin: float = 0.15,
        augment: bool = False,
        seed: int = 0,
        min_pixels: int = 32,
        use_height: bool = True,
        depth_scale: float = 0.1,
        height_scale: float = 0.05,
        box_shift: float = 0.1,
        box_scale: tuple[float, float] = (0.8, 1.25),
        color_jitter: ColorJitter | None = ColorJitter(),
        noise: DepthNoise | Mapping[str, Any] | None = None,
        noise_prob: float = 0.0,
        mask_jitter: float = 0.5,
        cache_mb: float = 0.0,
    ):
        if isinstance(roots, (str, Path)):
            roots = [roots]
        if not roots:
            raise ValueError("InstanceCropDataset needs at least one dataset directory")
        if isinstance(categories, str) or not categories:
            raise ValueError(f"categories must be a non-empty list of names, got {categories!r}")
        if int(crop_size) < 1:
            raise ValueError(f"crop_size must be >= 1, got {crop_size}")
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        if int(min_pixels) < 1:
            raise ValueError(f"min_pixels must be >= 1, got {min_pixels}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if not 0 <= box_shift < 0.5:
            raise ValueError(f"box_shift must be in [0, 0.5), got {box_shift}")
        if not 0 < box_scale[0] <= box_scale[1] < math.inf:
            raise ValueError(f"box_scale must be (lo, hi) with 0 < lo <= hi, got {box_scale!r}")
        if not cache_mb >= 0:
            raise ValueError(f"cache_mb must be >= 0, got {cache_mb}")
        for name, p in (("noise_prob", noise_prob), ("mask_jitter", mask_jitter)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")
        noise, color_jitter = checked_augmentation(noise, color_jitter)
        self.crop_size, self.margin = int(crop_size), float(margin)
        self.augment, self.seed, self.epoch = bool(augment), int(seed), 0
        self.min_pixels = int(min_pixels)
        self.use_height, self.depth_scale, self.height_scale = bool(use_height), float(depth_scale), float(height_scale)
        self.box_shift, self.box_scale = float(box_shift), (float(box_scale[0]), float(box_scale[1]))
        self.color_jitter, self.noise, self.noise_prob = color_jitter, noise, float(noise_prob)
        self.mask_jitter = float(mask_jitter)

        self.roots = [Path(r) for r in roots]
        indices = [read_dataset(r) for r in self.roots]
        self.categories: list[str] = check_run_categories(categories, indices, self.roots)
        self.shards: list[ShardInfo] = []
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("shard", "frame", "k", "label")}
        skipped = np.zeros(len(self.categories), np.int64)
        for idx, tables in indices:
            lut = category_labels(idx, self.categories)  # -1: not a run category
            for info, tab in zip(idx.shards, tables):
                si = len(self.shards)
                self.shards.append(info)
                label = lut[checked_categories(idx, info, tab)]
                ours = label >= 0
                keep = np.flatnonzero(ours & (tab["visible_pixels"] >= self.min_pixels))
                skipped += np.bincount(label[ours & (tab["visible_pixels"] < self.min_pixels)],
                                       minlength=len(self.categories))
                cols["shard"].append(np.full(keep.size, si, np.int32))
                cols["frame"].append(tab["frame"][keep].astype(np.int32))
                cols["k"].append(tab["index"][keep].astype(np.int32))
                cols["label"].append(label[keep].astype(np.int64))
        self._index = {k: np.concatenate(v) for k, v in cols.items()}
        self.skipped: dict[str, int] = {c: int(n) for c, n in zip(self.categories, skipped)}
        self._files = _LazyShards([s.path for s in self.shards])
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: dict[int, _Window] = {}
        self._cached_bytes = 0
        self._planes: dict[tuple[int, int], tuple[Tensor, bool]] = {}  # (shard, frame) -> frame_plane

    # -- bookkeeping
    def __len__(self) -> int:
        return int(self._index["shard"].shape[0])

    def set_epoch(self, epoch: int) -> None:
        """Select the random stream of ``epoch`` (augmentation)."""
        self.epoch = int(epoch)

    def close(self) -> None:
        self._files.close()

    @property
    def labels(self) -> np.ndarray:
        """(len,) int64 0-based category of every sample."""
        return self._index["label"].copy()

    def category_counts(self) -> dict[str, int]:
        """Samples per category."""
        counts = np.bincount(self._index["label"], minlength=len(self.categories))
        return {c: int(n) for c, n in zip(self.categories, counts)}

    def describe(self, i: int) -> dict[str, Any]:
        """Where sample ``i`` comes from: shard path, frame in shard, instance value k, category."""
        i = self._check_index(i)
        return {"shard": str(self.shards[self._index["shard"][i]].path), "frame": int(self._index["frame"][i]),
                "instance": int(self._index["k"][i]), "category": self.categories[int(self._index["label"][i])]}

    def _check_index(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for {n} samples")
        return int(i) % n

    def _window(self, i: int) -> _Window:
        """Sample ``i``'s window (from the cache, or read and, within ``cache_mb``, cached)."""
        hit = self._cache.get(i)
        if hit is not None:
            return hit
        si, fr, k = (int(self._index[c][i]) for c in ("shard", "frame", "k"))
        info, f = self.shards[si], self._files.get(si)
        inst = _read(f, info.path, "mask", fr, fr) == k  # (H, W)
        H, W = inst.shape
        rows, cols = np.flatnonzero(inst.any(1)), np.flatnonzero(inst.any(0))
        if rows.size == 0:
            raise ShardFormatError(f"{info.path}: frame {fr} instance {k}: no pixels in 'mask', but the "
                                   "instance table says it is visible")
        if self.augment:  # every box the jitter can draw: centre +- shift, side up to the largest scale
            long = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
            half = long * (1.0 + 2.0 * self.margin) * (self.box_shift + self.box_scale[1] / 2.0) + 2.0
            cy, cx = (rows[0] + rows[-1] + 1) / 2.0, (cols[0] + cols[-1] + 1) / 2.0
            y0, y1, x0, x1 = (int(math.floor(cy - half)), int(math.ceil(cy + half)),
                              int(math.floor(cx - half)), int(math.ceil(cx + half)))
        else:
            y0, x0, side = boxes_from_extents(torch.tensor([[rows[0], rows[-1], cols[0], cols[-1]]]),
                                              self.margin)[0].tolist()
            y1, x1 = y0 + side, x0 + side
        ya, yb = max(min(y0, int(rows[0])), 0), min(max(y1, int(rows[-1]) + 1), H)
        xa, xb = max(min(x0, int(cols[0])), 0), min(max(x1, int(cols[-1]) + 1), W)
        sel = (fr, slice(ya, yb), slice(xa, xb))
        plane = (torch.zeros(3, dtype=torch.float64), False)
        if self.use_height and (si, fr) not in self._planes:
            depth = _read(f, info.path, "depth", fr, fr)
            metres = depth.astype(np.float32) * np.float32(info.depth_unit)
            self._planes[(si, fr)] = frame_plane(torch.from_numpy(metres))
            depth = depth[ya:yb, xa:xb].copy()
        else:
            depth = _read(f, info.path, "depth", sel, fr)
        if self.use_height:
            plane = self._planes[(si, fr)]
        extent = (int(rows[0]) - ya, int(rows[-1]) - ya, int(cols[0]) - xa, int(cols[-1]) - xa)
        w = _Window((ya, xa), _read(f, info.path, "color", sel, fr), depth, inst[ya:yb, xa:xb].copy(), extent,
                    float(info.depth_unit), plane)
        if self._cached_bytes + w.nbytes <= self.cache_bytes:
            self._cache[i] = w
            self._cached_bytes += w.nbytes
        return w

    # -- loading
    def __getitem__(self, i: int) -> dict[str, Tensor]:
        i = self._check_index(i)
        w = self._window(i)
        rng = np.random.default_rng([self.seed, self.epoch, i])
        jitter, flip, coarse = None, False, None
        (ya, yb), (xa, xb) = (0, w.mask.shape[0]), (0, w.mask.shape[1])
        if self.augment:
            dy, dx = rng.uniform(-self.box_shift, self.box_shift, size=2)
            lo, hi = self.box_scale
            jitter = torch.tensor([[dy, dx, math.exp(rng.uniform(math.log(lo), math.log(hi)))]])
            flip = bool(rng.random() < 0.5)
            # only this box (and the mask's bounding box) of the window is needed from here on
            r0, r1, c0, c1 = w.extent
            y0, x0, side = boxes_from_extents(torch.tensor([w.extent]), self.margin, jitter)[0].tolist()
            ya, yb = max(min(y0, r0), 0), min(max(y0 + side, r1 + 1), yb)
            xa, xb = max(min(x0, c0), 0), min(max(x0 + side, c1 + 1), xb)
        color = torch.from_numpy(w.color[ya:yb, xa:xb]).permute(2, 0, 1).float().div_(255.0)
        depth = w.depth[ya:yb, xa:xb].astype(np.float32) * np.float32(w.depth_unit)
        mask = torch.from_numpy(w.mask[ya:yb, xa:xb])
        origin = (w.origin[0] + ya, w.origin[1] + xa)
        if self.augment:
            if self.color_jitter is not None:
                color = jitter_color(color, *self.color_jitter.draw(rng))
            if rng.random() < self.noise_prob:
                info = self.shards[int(self._index["shard"][i])]
                # holes per frame, so about the window's share of them falls in it
                holes = int(rng.binomial(self.noise.holes, min(depth.size / (info.height * info.width), 1.0)))
                depth = add_depth_noise(depth, dataclasses.replace(self.noise, holes=holes), rng)
            if rng.random() < self.mask_jitter:
                coarse = (int(rng.integers(1, 4)), float(rng.uniform(0.3, 0.7)))
        depth_t = torch.from_numpy(depth)
        height = plane_height(depth_t, *w.plane, origin=origin) if self.use_height else None
        crop = instance_crops(color, depth_t, mask[None], self.crop_size, margin=self.margin,
                              height=height, boxes_jitter=jitter, depth_scale=self.depth_scale,
                              height_scale=self.height_scale)[0]
        if coarse is not None:
            crop[4] = coarsen_mask(crop[4], *coarse)
        if flip:
            crop = crop.flip(-1)
        return {"crop": crop.contiguous(), "label": torch.tensor(int(self._index["label"][i]), dtype=torch.int64)}
