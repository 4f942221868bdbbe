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

With ``background`` the dataset also yields samples of the classifier's background class
(label C, the last): crops of distractor instances (shard category 0, their shard masks,
augmented as the objects) and table blobs (:func:`ellipse_mask` around a random non-object
pixel of a random frame, object pixels cut out), the false proposals a bottom-up segmenter
makes on clutter and table.

With ``truncate`` a share of the training crops is cut by a made-up frame border
(:func:`border_cut`): a third of the val instances of ``small`` touch the frame's border, and
the classifier names them right far less often than the others (docs/status.md); the cut gives
it more of them, with the in-frame channel (``frame_channel``) marking where the frame ends.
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

from .frame_cache import FrameCache
from .noise import DepthNoise, add_depth_noise
from .segmentation import ColorJitter, checked_augmentation, jitter_color
from .shards import (ShardFormatError, ShardInfo, _LazyShards, category_labels, check_run_categories,
                     checked_categories, read_dataset)

__all__ = ["InstanceCropDataset", "coarsen_mask", "ellipse_mask", "background_count", "border_cut"]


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


def ellipse_mask(shape: tuple[int, int], center: tuple[float, float], axes: tuple[float, float],
                 angle: float) -> np.ndarray:
    """(H, W) bool: pixels (centres at integers) inside the ellipse of semi-axes ``axes`` (along,
    across; pixels) rotated by ``angle`` (radians) around ``center`` (row, column). The centre
    pixel is always inside for axes >= 0.5."""
    H, W = shape
    y = np.arange(H, dtype=np.float64)[:, None] - center[0]
    x = np.arange(W, dtype=np.float64)[None, :] - center[1]
    c, s = math.cos(angle), math.sin(angle)
    u, v = c * x + s * y, -s * x + c * y
    return (u / max(axes[0], 0.5)) ** 2 + (v / max(axes[1], 0.5)) ** 2 <= 1.0


def border_cut(mask: np.ndarray, side: int, keep: float) -> tuple[int, int, int, int]:
    """Where a frame border would cut ``mask`` so that ``keep`` of its bounding box stays.

    Args:
        mask: (h, w) bool, with at least one pixel.
        side: the border: 0 top, 1 bottom, 2 left, 3 right.
        keep: in (0, 1], the share of the mask's extent across that border that stays
            (at least one row or column).

    Returns:
        (ya, yb, xa, xb): the rows ya .. yb-1 and columns xa .. xb-1 of ``mask`` that stay in
        the frame (the whole of it but for the cut side). The mask's last row (column) on the
        far side stays, so some mask pixel always does.
    """
    h, w = mask.shape
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if rows.size == 0:
        raise ValueError("border_cut needs a mask with at least one pixel")
    if side not in (0, 1, 2, 3) or not 0.0 < keep <= 1.0:
        raise ValueError(f"side must be 0..3 and keep in (0, 1], got {side}, {keep}")
    lo, hi = (rows[0], rows[-1]) if side < 2 else (cols[0], cols[-1])
    n = max(int(math.floor(keep * (hi - lo + 1))), 1)
    ya, yb, xa, xb = 0, h, 0, w
    if side == 0:
        ya = int(hi) + 1 - n
    elif side == 1:
        yb = int(lo) + n
    elif side == 2:
        xa = int(hi) + 1 - n
    else:
        xb = int(lo) + n
    return ya, yb, xa, xb


def background_count(objects: int, fraction: float) -> int:
    """Background samples beside ``objects`` object samples so that they are ``fraction`` of all
    (0 <= fraction < 1): round(objects x fraction / (1 - fraction))."""
    return int(round(objects * fraction / (1.0 - fraction)))


class InstanceCropDataset(Dataset):
    """One sample per instance of ``categories`` with at least ``min_pixels`` visible pixels.

    Args:
        roots: dataset directories (each with dataset.json); samples are concatenated in order.
        categories: the run's category names; name j is label j. Instances of other categories
            are left out, and so are distractors unless ``background``.
        crop_size, margin: S and the box margin of :func:`instance_crops`.
        augment: per sample, in this order of draws: box jitter (centre shift uniform in
            +-``box_shift`` of the side, side x a log-uniform factor in ``box_scale``),
            horizontal flip (p 0.5), colour jitter (``color_jitter``), depth noise
            (``noise`` with probability ``noise_prob``; ``holes`` thinned to the window's share
            of the frame), mask coarsening (:func:`coarsen_mask`, probability ``mask_jitter``,
            radius 1..3, threshold uniform in [0.3, 0.7]). With ``truncate`` > 0, first: with
            that probability a border cut (:func:`border_cut`: a side uniform of the four,
            ``keep`` uniform in ``truncate_keep``), kept when at least ``min_pixels`` mask
            pixels stay; the crop box then fits the cut mask, as for an object the frame cuts.
        seed: base of the per-sample RNG ``default_rng([seed, epoch, index])``.
        min_pixels: instances with fewer mask pixels with depth (the shard's ``visible_pixels``)
            are skipped; :attr:`skipped` counts them per category.
        use_height, depth_scale, height_scale, frame_channel: the crop channels (as the
            classifier's config).
        cache_mb: memory for decoded windows (per process; samples beyond it are read each
            time). Caching changes no value; it pays with ``num_workers`` 0 (workers are
            restarted every epoch and lose theirs).
        background: add background samples (label C = len(categories)) after the object
            samples, ``background_fraction`` of all samples (:func:`background_count`).
            Background sample i draws, from its ``default_rng([seed, epoch, i])``: a table blob
            with probability ``blob_share`` (always, when the split has no distractor),
            otherwise a uniformly drawn distractor instance (with at least ``min_pixels``),
            cropped and augmented exactly as an object sample. A blob: a uniformly drawn frame,
            a uniformly drawn pixel of it that is no run-category object, an ellipse there
            (long semi-axis log-uniform in ``blob_size`` / 2 full-resolution pixels, the other
            0.3..1 of it, any angle) minus the object pixels, redrawn up to 3 times while under
            ``min_pixels``; augmented by the flip and colour jitter only.
        mask_targets: also yield ``mask``, the instance's exact mask in the crop (before the
            mask coarsening; all 0 for background samples), the target of the classifier's
            mask head.
        frame_cache: decoded whole frames kept in memory
            (:class:`~drpose.data.frame_cache.FrameCache`, may be shared with other datasets):
            the table blobs and the windows beyond ``cache_mb`` cut from them instead of
            decoding the shard again; None: none kept. The samples are the same either way.

    Sample: crop (Cin, S, S) float32 (channels as :func:`instance_crops`), label () int64 0-based
    (and mask (S, S) float32 0/1 with ``mask_targets``).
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
        background: bool = False,
        background_fraction: float = 0.2,
        blob_share: float = 0.5,
        blob_size: tuple[float, float] = (24.0, 160.0),
        mask_targets: bool = False,
        frame_cache: FrameCache | None = None,
        frame_channel: bool = False,
        truncate: float = 0.0,
        truncate_keep: tuple[float, float] = (0.3, 0.9),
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
        if not 0.0 <= background_fraction < 1.0:
            raise ValueError(f"background_fraction must be in [0, 1), got {background_fraction}")
        if not 1.0 <= blob_size[0] <= blob_size[1] < math.inf:
            raise ValueError(f"blob_size must be (lo, hi) pixels with 1 <= lo <= hi, got {blob_size!r}")
        if not 0.0 < truncate_keep[0] <= truncate_keep[1] <= 1.0:
            raise ValueError(f"truncate_keep must be (lo, hi) with 0 < lo <= hi <= 1, got {truncate_keep!r}")
        for name, p in (("noise_prob", noise_prob), ("mask_jitter", mask_jitter), ("blob_share", blob_share),
                        ("truncate", truncate)):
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
        self.background, self.background_fraction = bool(background), float(background_fraction)
        self.blob_share, self.blob_size = float(blob_share), (float(blob_size[0]), float(blob_size[1]))
        self.mask_targets, self.frame_channel = bool(mask_targets), bool(frame_channel)
        self.truncate, self.truncate_keep = float(truncate), (float(truncate_keep[0]), float(truncate_keep[1]))

        self.roots = [Path(r) for r in roots]
        indices = [read_dataset(r) for r in self.roots]
        self.categories: list[str] = check_run_categories(categories, indices, self.roots)
        self.shards: list[ShardInfo] = []
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("shard", "frame", "k", "label")}
        dist: dict[str, list[np.ndarray]] = {k: [] for k in ("shard", "frame", "k", "label")}
        # per frame with instances: (shard, frame, instance values of run-category objects)
        self._frames: list[tuple[int, int, np.ndarray]] = []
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
                if self.background:
                    cat = tab["category"].astype(np.int64)
                    dk = np.flatnonzero((cat == 0) & (tab["visible_pixels"] >= self.min_pixels))
                    dist["shard"].append(np.full(dk.size, si, np.int32))
                    dist["frame"].append(tab["frame"][dk].astype(np.int32))
                    dist["k"].append(tab["index"][dk].astype(np.int32))
                    dist["label"].append(np.full(dk.size, len(self.categories), np.int64))
                    for fr in np.unique(tab["frame"]):
                        at = tab["frame"] == fr
                        self._frames.append((si, int(fr), tab["index"][at & ours].astype(np.int64)))
        # rows: the object instances (the first samples), then the distractors (background only)
        self._index = {k: np.concatenate(v + dist[k]) for k, v in cols.items()}
        self.num_objects = sum(a.size for a in cols["label"])
        self.num_distractors = sum(a.size for a in dist["label"])
        self.num_background = (background_count(self.num_objects, self.background_fraction)
                               if self.background and self._frames else 0)
        self.skipped: dict[str, int] = {c: int(n) for c, n in zip(self.categories, skipped)}
        self._files = _LazyShards([s.path for s in self.shards])
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: dict[int, _Window] = {}
        self._cached_bytes = 0
        self._planes: dict[tuple[int, int], tuple[Tensor, bool]] = {}  # (shard, frame) -> frame_plane
        self.frame_cache = FrameCache() if frame_cache is None else frame_cache

    # -- bookkeeping
    def __len__(self) -> int:
        return self.num_objects + self.num_background

    def set_epoch(self, epoch: int) -> None:
        """Select the random stream of ``epoch`` (augmentation)."""
        self.epoch = int(epoch)

    def close(self) -> None:
        self._files.close()

    @property
    def labels(self) -> np.ndarray:
        """(len,) int64 0-based category of every sample (C = len(categories) for background)."""
        bg = np.full(self.num_background, len(self.categories), np.int64)
        return np.concatenate([self._index["label"][:self.num_objects], bg])

    def category_counts(self) -> dict[str, int]:
        """Samples per category (and ``background`` with ``background``)."""
        counts = np.bincount(self._index["label"][:self.num_objects], minlength=len(self.categories))
        out = {c: int(n) for c, n in zip(self.categories, counts)}
        return {**out, "background": self.num_background} if self.background else out

    def describe(self, i: int) -> dict[str, Any]:
        """Where sample ``i`` comes from (at the current epoch): shard path, frame in shard,
        instance value k (None for a table blob), category ('background' for label C)."""
        i = self._check_index(i)
        kind, row = self._source(i, self._rng(i))
        if kind == "blob":
            si, fr, _ = self._frames[row]
            return {"shard": str(self.shards[si].path), "frame": fr, "instance": None, "category": "background",
                    "kind": "blob"}
        label = int(self._index["label"][row])
        return {"shard": str(self.shards[self._index["shard"][row]].path), "frame": int(self._index["frame"][row]),
                "instance": int(self._index["k"][row]),
                "category": self.categories[label] if label < len(self.categories) else "background", "kind": kind}

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, i])

    def _source(self, i: int, rng: np.random.Generator) -> tuple[str, int]:
        """What sample ``i`` shows: ('object', row), ('distractor', row) or ('blob', frame number
        into ``_frames``); a background sample's first draws from ``rng`` decide it."""
        if i < self.num_objects:
            return "object", i
        if self.num_distractors == 0 or rng.random() < self.blob_share:
            return "blob", int(rng.integers(len(self._frames)))
        return "distractor", self.num_objects + int(rng.integers(self.num_distractors))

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
        inst = self.frame_cache.read(f, info.path, "mask", fr) == k  # (H, W)
        H, W = inst.shape
        rows, cols = np.flatnonzero(inst.any(1)), np.flatnonzero(inst.any(0))
        if rows.size == 0:
            raise ShardFormatError(f"{info.path}: frame {fr} instance {k}: no pixels in 'mask', but the "
                                   "instance table says it is visible")
        if self.augment:  # every box the jitter can draw: centre +- shift, side up to the largest scale
            long = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
            half = long * (1.0 + 2.0 * self.margin) * (self.box_shift + self.box_scale[1] / 2.0) + 2.0
            if self.truncate > 0:  # a cut mask's box is centred up to long / 2 away
                half += long / 2.0
            cy, cx = (rows[0] + rows[-1] + 1) / 2.0, (cols[0] + cols[-1] + 1) / 2.0
            y0, y1, x0, x1 = (int(math.floor(cy - half)), int(math.ceil(cy + half)),
                              int(math.floor(cx - half)), int(math.ceil(cx + half)))
        else:
            y0, x0, side = boxes_from_extents(torch.tensor([[rows[0], rows[-1], cols[0], cols[-1]]]),
                                              self.margin)[0].tolist()
            y1, x1 = y0 + side, x0 + side
        ya, yb = max(min(y0, int(rows[0])), 0), min(max(y1, int(rows[-1]) + 1), H)
        xa, xb = max(min(x0, int(cols[0])), 0), min(max(x1, int(cols[-1]) + 1), W)
        sel = (slice(ya, yb), slice(xa, xb))
        plane = (torch.zeros(3, dtype=torch.float64), False)
        if self.use_height and (si, fr) not in self._planes:
            depth = self.frame_cache.read(f, info.path, "depth", fr)
            metres = depth.astype(np.float32) * np.float32(info.depth_unit)
            self._planes[(si, fr)] = frame_plane(torch.from_numpy(metres))
            depth = depth[ya:yb, xa:xb].copy()
        else:
            depth = self.frame_cache.read(f, info.path, "depth", fr, sel)
        if self.use_height:
            plane = self._planes[(si, fr)]
        extent = (int(rows[0]) - ya, int(rows[-1]) - ya, int(cols[0]) - xa, int(cols[-1]) - xa)
        w = _Window((ya, xa), self.frame_cache.read(f, info.path, "color", fr, sel), depth, inst[ya:yb, xa:xb].copy(), extent,
                    float(info.depth_unit), plane)
        if self._cached_bytes + w.nbytes <= self.cache_bytes:
            self._cache[i] = w
            self._cached_bytes += w.nbytes
        return w

    # -- loading
    def __getitem__(self, i: int) -> dict[str, Tensor]:
        i = self._check_index(i)
        rng = self._rng(i)
        kind, row = self._source(i, rng)
        crop, exact = (self._blob(row, rng), None) if kind == "blob" else self._instance(row, rng)
        label = int(self._index["label"][row]) if kind == "object" else len(self.categories)
        out = {"crop": crop.contiguous(), "label": torch.tensor(label, dtype=torch.int64)}
        if self.mask_targets:
            out["mask"] = exact.contiguous() if kind == "object" else torch.zeros_like(crop[4])
        return out

    def _blob(self, f: int, rng: np.random.Generator) -> Tensor:
        """The (Cin, S, S) crop of a table blob in frame ``self._frames[f]`` (class docstring)."""
        si, fr, objects = self._frames[f]
        info, fh = self.shards[si], self._files.get(si)
        inst = self.frame_cache.read(fh, info.path, "mask", fr)
        free = ~np.isin(inst, objects)  # (H, W) no run-category object
        cand = np.flatnonzero(free)
        if cand.size == 0:
            raise ShardFormatError(f"{info.path}: frame {fr} has no pixel outside its objects for a background blob")
        H, W = inst.shape
        lo, hi = self.blob_size
        for _ in range(4):
            cy, cx = divmod(int(cand[rng.integers(cand.size)]), W)
            a = math.exp(rng.uniform(math.log(lo), math.log(hi))) / 2.0
            b, angle = a * rng.uniform(0.3, 1.0), rng.uniform(0.0, math.pi)
            r = int(math.ceil(max(a, 0.5))) + 1  # the ellipse lies in rows/columns centre +- r
            ya, yb, xa, xb = max(cy - r, 0), min(cy + r + 1, H), max(cx - r, 0), min(cx + r + 1, W)
            local = ellipse_mask((yb - ya, xb - xa), (cy - ya, cx - xa), (a, b), angle) & free[ya:yb, xa:xb]
            if local.sum() >= self.min_pixels:
                break
        mask = np.zeros((H, W), bool)
        mask[ya:yb, xa:xb] = local
        # read only the crop box's part of the frame (the rest of the box is outside it: padded alike)
        rows, cols = np.flatnonzero(local.any(1)) + ya, np.flatnonzero(local.any(0)) + xa
        ext = torch.tensor([[rows[0], rows[-1], cols[0], cols[-1]]])
        y0, x0, side = boxes_from_extents(ext, self.margin)[0].tolist()
        ya, yb, xa, xb = max(y0, 0), min(y0 + side, H), max(x0, 0), min(x0 + side, W)
        sel = (slice(ya, yb), slice(xa, xb))
        color = torch.from_numpy(self.frame_cache.read(fh, info.path, "color", fr, sel)).permute(2, 0, 1).float().div_(255.0)
        depth = self.frame_cache.read(fh, info.path, "depth", fr, sel).astype(np.float32) * np.float32(info.depth_unit)
        depth_t, mask = torch.from_numpy(depth), mask[ya:yb, xa:xb]
        flip = False
        if self.augment:
            flip = bool(rng.random() < 0.5)
            if self.color_jitter is not None:
                color = jitter_color(color, *self.color_jitter.draw(rng))
        height = None
        if self.use_height:
            if (si, fr) not in self._planes:
                full = self.frame_cache.read(fh, info.path, "depth", fr).astype(np.float32) * np.float32(info.depth_unit)
                self._planes[(si, fr)] = frame_plane(torch.from_numpy(full))
            height = plane_height(depth_t, *self._planes[(si, fr)], origin=(ya, xa))
        crop = instance_crops(color, depth_t, torch.from_numpy(mask)[None], self.crop_size, margin=self.margin,
                              height=height, depth_scale=self.depth_scale, height_scale=self.height_scale,
                              frame=self.frame_channel)[0]
        return crop.flip(-1) if flip else crop

    def _instance(self, i: int, rng: np.random.Generator) -> tuple[Tensor, Tensor]:
        """The (Cin, S, S) crop of instance row ``i`` (an object or a distractor), augmented, and
        its exact mask (S, S) before the coarsening."""
        w = self._window(i)
        jitter, flip, coarse = None, False, None
        (ya, yb), (xa, xb) = (0, w.mask.shape[0]), (0, w.mask.shape[1])
        extent = w.extent
        if self.augment and self.truncate > 0 and rng.random() < self.truncate:
            border, keep = int(rng.integers(4)), float(rng.uniform(*self.truncate_keep))
            cut = border_cut(w.mask, border, keep)
            if int(w.mask[cut[0]:cut[1], cut[2]:cut[3]].sum()) >= self.min_pixels:
                ya, yb, xa, xb = cut  # the frame ends there: the rest of the window is never read
                part = w.mask[ya:yb, xa:xb]
                rows, cols = np.flatnonzero(part.any(1)) + ya, np.flatnonzero(part.any(0)) + xa
                extent = (int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1]))
        if self.augment:
            dy, dx = rng.uniform(-self.box_shift, self.box_shift, size=2)
            lo, hi = self.box_scale
            jitter = torch.tensor([[dy, dx, math.exp(rng.uniform(math.log(lo), math.log(hi)))]])
            flip = bool(rng.random() < 0.5)
            # only this box (and the mask's bounding box) of the window is needed from here on
            r0, r1, c0, c1 = extent
            y0, x0, side = boxes_from_extents(torch.tensor([extent]), self.margin, jitter)[0].tolist()
            ya, yb = max(min(y0, r0), ya), min(max(y0 + side, r1 + 1), yb)
            xa, xb = max(min(x0, c0), xa), min(max(x0 + side, c1 + 1), xb)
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
                              height_scale=self.height_scale, frame=True)[0]
        crop, inside = (crop, crop[-1]) if self.frame_channel else (crop[:-1], crop[-1])
        exact = crop[4].clone()
        if coarse is not None:  # a segmenter's mask never reaches beyond the frame: nor does the coarsened one
            crop[4] = coarsen_mask(crop[4], *coarse) * (inside >= 0.5)
        if flip:
            crop, exact = crop.flip(-1), exact.flip(-1)
        return crop, exact
