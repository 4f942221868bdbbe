"""Whole-frame samples for instance segmentation: colour, depth, semantic and instance maps.

:class:`SegmentationDataset` reads ``drpose-shards`` directories (docs/shard-format.md) one frame
per sample, resizes and crops them to a fixed size and, when training, augments them (scale
jitter, random crop, horizontal flip, colour jitter, sensor depth noise of
:mod:`drpose.data.noise`). Shards are opened lazily per process as in :mod:`.shards`, so the
dataset pickles into DataLoader workers. Sample ``i`` of epoch ``e`` draws every random choice
from ``np.random.default_rng([seed, e, i])``: no global RNG, independent of worker count.

Geometry of a sample (one resampling, pixel centres aligned): the (H,W) frame is resized by a
factor f = ``scale`` (times a log-uniform jitter from ``scale_jitter`` when augmenting) to
(round(f H), round(f W)) and placed on the (h,w) = ``size`` canvas at an offset that crops or
pads it (random when augmenting, centred otherwise). Colour is resampled bilinearly
(antialiased when shrinking); depth and labels take the nearest source pixel, so no depth is
blended across an object's edge and a pixel without depth stays 0.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from .frame_cache import FrameCache
from .noise import DepthNoise, add_depth_noise
from .shards import (ShardInfo, _LazyShards, category_labels, check_run_categories, checked_categories,
                     read_dataset)

__all__ = [
    "ColorJitter",
    "checked_augmentation",
    "SegmentationDataset",
    "source_indices",
    "paste_window",
    "hue_rotation",
    "jitter_color",
]

IGNORE = -1  # semantic label of canvas pixels outside the source frame
_LUMA = (0.299, 0.587, 0.114)  # ITU-R BT.601 weights of R, G, B in grey


# ------------------------------------------------------------------- pure helpers
def source_indices(n_canvas: int, n_resized: int, n_source: int, offset: int) -> np.ndarray:
    """Nearest source pixel of every canvas pixel along one axis, -1 outside the source.

    The source (n_source pixels) is resized to n_resized pixels and placed with its pixel 0 at
    canvas pixel ``offset`` (negative: cropped). Canvas pixel x lies at resized pixel
    x - offset, whose centre maps to source coordinate (x - offset + 0.5) n_source / n_resized
    - 0.5 (torch's ``align_corners=False``); the nearest source pixel is its floor + 0.5.

    Returns:
        (n_canvas,) int64 in [-1, n_source).
    """
    j = np.arange(n_canvas, dtype=np.int64) - offset
    src = np.floor((j + 0.5) * (n_source / n_resized)).astype(np.int64)
    return np.where((j >= 0) & (j < n_resized), np.minimum(src, n_source - 1), -1)


def paste_window(n_canvas: int, n_resized: int, offset: int) -> tuple[slice, slice]:
    """(canvas slice, resized slice) of the part of a resized axis that lands on the canvas."""
    lo, hi = max(offset, 0), min(offset + n_resized, n_canvas)
    if hi <= lo:
        return slice(0, 0), slice(0, 0)
    return slice(lo, hi), slice(lo - offset, hi - offset)


def hue_rotation(angle: float) -> Tensor:
    """(3,3) rotation of RGB space by ``angle`` radians about the grey axis (1,1,1)/sqrt(3).

    Rodrigues' formula; it keeps grey grey and the mean of the channels unchanged, and turns
    the hue of every colour by about ``angle``.
    """
    n = torch.full((3,), 1.0 / math.sqrt(3.0), dtype=torch.float64)
    cross = torch.tensor([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]], dtype=torch.float64)
    c, s = math.cos(angle), math.sin(angle)
    return (c * torch.eye(3, dtype=torch.float64) + s * cross + (1.0 - c) * torch.outer(n, n)).float()


def jitter_color(color: Tensor, brightness: float, contrast: float, saturation: float, hue: float) -> Tensor:
    """Colour jitter of ``color`` (3,h,w) in [0,1]; the identity for factors 1, 1, 1 and hue 0.

    In this order: brightness scales; contrast blends with the image's mean grey; saturation
    blends with each pixel's grey (BT.601 luma); hue rotates about the grey axis by ``hue``
    radians (:func:`hue_rotation`). Every step is affine in the colour, so they are applied as
    one 3x3 matrix and offset (one pass over the pixels). Returns (3,h,w) clamped to [0,1].
    """
    if color.ndim != 3 or color.shape[0] != 3:
        raise ValueError(f"color must be (3,h,w), got shape {tuple(color.shape)}")
    luma = torch.tensor(_LUMA, dtype=torch.float64)
    x = color.reshape(3, -1)
    mean = float(luma.to(color.dtype) @ x.mean(1)) * brightness if x.shape[1] else 0.0
    sat = saturation * torch.eye(3, dtype=torch.float64) + (1.0 - saturation) * luma[None, :].expand(3, 3)
    A = brightness * contrast * (hue_rotation(hue).double() @ sat if hue != 0.0 else sat)
    # grey (1,1,1) is fixed by the saturation and hue steps (the luma weights sum to 1)
    offset = (1.0 - contrast) * mean
    y = torch.addmm(torch.full((3, 1), offset, dtype=color.dtype), A.to(color.dtype), x)
    return y.reshape(color.shape).clamp_(0.0, 1.0)


@dataclass(frozen=True)
class ColorJitter:
    """Ranges of :func:`jitter_color`'s factors: brightness, contrast and saturation uniform in
    [1 - v, 1 + v]; hue uniform in [-hue, hue] turns (0.03 = +-10.8 degrees)."""

    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    hue: float = 0.03

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"ColorJitter.{name} must be in [0, 1), got {v}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"ColorJitter.hue must be in [0, 0.5] turns, got {self.hue}")

    def draw(self, rng: np.random.Generator) -> tuple[float, float, float, float]:
        """(brightness, contrast, saturation, hue radians) for one sample (four draws)."""
        b, c, s = (float(rng.uniform(1.0 - v, 1.0 + v)) for v in (self.brightness, self.contrast, self.saturation))
        return b, c, s, float(rng.uniform(-self.hue, self.hue)) * 2.0 * math.pi


def _resize_color(color: np.ndarray, out_hw: tuple[int, int]) -> Tensor:
    """(H,W,3) uint8 -> (3,h,w) uint8, bilinear with antialiasing when shrinking.

    torch resizes channels-last uint8 directly (about 1 ms for 480x640 on one core, five
    times faster than in float).
    """
    x = torch.from_numpy(color).permute(2, 0, 1)[None]  # a channels-last view
    if tuple(out_hw) == tuple(x.shape[-2:]):
        return x[0]
    shrink = out_hw[0] < x.shape[-2] or out_hw[1] < x.shape[-1]
    return F.interpolate(x, size=out_hw, mode="bilinear", align_corners=False, antialias=shrink)[0]


def _pair(v: Any, name: str, kind=float) -> tuple:
    try:
        a, b = v
        return kind(a), kind(b)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair, got {v!r}") from None


def checked_augmentation(noise: Any, color_jitter: Any) -> tuple[DepthNoise, ColorJitter | None]:
    """The depth-noise model (a :class:`DepthNoise`, a mapping of its fields, or None for the
    defaults) and the colour jitter (a :class:`ColorJitter` or None) of a frame dataset;
    ValueError naming the argument otherwise."""
    if noise is None:
        noise = DepthNoise()
    elif isinstance(noise, Mapping):
        noise = DepthNoise(**noise)
    elif not isinstance(noise, DepthNoise):
        raise ValueError(f"noise must be a DepthNoise, a mapping of its fields or None, got {noise!r}")
    if color_jitter is not None and not isinstance(color_jitter, ColorJitter):
        raise ValueError(f"color_jitter must be a ColorJitter or None, got {color_jitter!r}")
    return noise, color_jitter


# ------------------------------------------------------------------------ dataset
class SegmentationDataset(Dataset):
    """One sample per frame of the dataset directories, for instance segmentation.

    Args:
        roots: dataset directories (each with dataset.json); frames are concatenated in order.
        categories: the run's category names; name j gets semantic label j + 1 (0 = background).
            Instances of other categories and distractors (category 0) are background, or with
            ``other_objects`` label C + 1 ("an object of no run category"), things with their
            own instance ids like the categories' instances.
        size: (h, w) of every sample.
        scale: resize factor of the frames (0.5: 480x640 -> 240x320, the whole frame).
        augment: scale jitter, random crop/pad position, horizontal flip (p 0.5), colour jitter,
            and depth noise with probability ``noise_prob``.
        seed: base of the per-sample RNG ``default_rng([seed, epoch, index])``.
        noise: :class:`~drpose.data.noise.DepthNoise` (or its fields as a mapping) of the
            augmentation; None: its defaults. It is applied at the sample's resolution, with
            ``hole_radius`` (sensor pixels) multiplied by the resize factor, to the part of the
            canvas covered by the frame. Clean shards are the intended input; on noisy shards
            (``noise.enabled``) it adds to the noise already there.
        noise_prob: probability of depth noise per augmented sample.
        min_pixels: instances of the categories with fewer visible pixels (mask and depth, the
            shard's ``visible_pixels``) are ``ignore`` (-1) in ``semantic`` and 0 in ``instance``:
            too small to learn from, but not background either.
        scale_jitter: (lo, hi) range of the log-uniform factor on ``scale`` when augmenting.
        color_jitter: :class:`ColorJitter` ranges; None: no colour jitter.
        other_objects: see ``categories`` (the segment stage's ``segment.distractors: other``).
        frame_cache: decoded frames kept in memory (:class:`~drpose.data.frame_cache.FrameCache`,
            may be shared with other datasets); None: every sample decodes its frame. The
            samples are the same either way.

    Sample (torch tensors; (h,w) = ``size``):
        color (3,h,w) float32 in [0,1] (0 outside the frame); depth (h,w) float32 metres, 0 = no
        depth; semantic (h,w) int64: 0 background, c in 1..C, -1 ignore (outside the frame, or
        an instance under ``min_pixels``); instance (h,w) int64: 0 none, 1..n dense ids of the
        kept instances that have pixels in the sample, in the order of their mask value k;
        frame () int64 = the sample index. An instance cropped away entirely simply disappears
        (it gets no id). int64 masks let ``default_collate`` batch samples.
    """

    def __init__(
        self,
        roots: Sequence[str | Path] | str | Path,
        *,
        categories: Sequence[str],
        size: tuple[int, int] = (240, 320),
        scale: float = 0.5,
        augment: bool = False,
        seed: int = 0,
        noise: DepthNoise | Mapping[str, Any] | None = None,
        noise_prob: float = 0.5,
        min_pixels: int = 1,
        scale_jitter: tuple[float, float] = (0.8, 1.25),
        color_jitter: ColorJitter | None = ColorJitter(),
        other_objects: bool = False,
        frame_cache: FrameCache | None = None,
    ):
        if isinstance(roots, (str, Path)):
            roots = [roots]
        if not roots:
            raise ValueError("SegmentationDataset needs at least one dataset directory")
        if isinstance(categories, str) or not categories:
            raise ValueError(f"categories must be a non-empty list of names, got {categories!r}")
        h, w = _pair(size, "size", int)
        if h < 1 or w < 1:
            raise ValueError(f"size must be two positive integers (h, w), got {size!r}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be > 0, got {scale}")
        j0, j1 = _pair(scale_jitter, "scale_jitter")
        if not 0 < j0 <= j1 < math.inf:
            raise ValueError(f"scale_jitter must be (lo, hi) with 0 < lo <= hi, got {scale_jitter!r}")
        if not 0.0 <= noise_prob <= 1.0:
            raise ValueError(f"noise_prob must be in [0, 1], got {noise_prob}")
        if int(min_pixels) < 1:
            raise ValueError(f"min_pixels must be >= 1, got {min_pixels}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        noise, color_jitter = checked_augmentation(noise, color_jitter)
        self.size = (h, w)
        self.scale, self.scale_jitter = float(scale), (j0, j1)
        self.augment, self.seed, self.epoch = bool(augment), int(seed), 0
        self.noise, self.noise_prob = noise, float(noise_prob)
        self.min_pixels, self.color_jitter = int(min_pixels), color_jitter
        self.other_objects = bool(other_objects)

        self.roots = [Path(r) for r in roots]
        indices = [read_dataset(r) for r in self.roots]
        self.categories: list[str] = check_run_categories(categories, indices, self.roots)

        self.shards: list[ShardInfo] = []
        self._shard_root: list[int] = []
        first = None  # (root, H, W) of the first shard
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("shard", "frame", "count", "k", "label")}
        for ri, (idx, tables) in enumerate(indices):
            lut = category_labels(idx, self.categories) + 1  # semantic label: 0 = background, distractors
            if other_objects:
                lut[lut == 0] = len(self.categories) + 1
            for info, tab in zip(idx.shards, tables):
                if first is None:
                    first = (idx.root, info.height, info.width)
                elif (info.height, info.width) != first[1:]:
                    raise ValueError(f"frames differ in size: {info.path} has {info.height}x{info.width} (HxW), "
                                     f"{first[0]} has {first[1]}x{first[2]}")
                si = len(self.shards)
                self.shards.append(info)
                self._shard_root.append(ri)
                label = lut[checked_categories(idx, info, tab)]
                label[(label > 0) & (tab["visible_pixels"] < self.min_pixels)] = IGNORE
                fr = tab["frame"].astype(np.int64)
                order = np.lexsort((tab["index"], fr))  # rows by frame, then by mask value k
                cols["shard"].append(np.full(info.num_frames, si, np.int32))
                cols["frame"].append(np.arange(info.num_frames, dtype=np.int32))
                cols["count"].append(np.bincount(fr, minlength=info.num_frames).astype(np.int64))
                cols["k"].append(tab["index"][order].astype(np.uint8))
                cols["label"].append(label[order].astype(np.int16))
        cat_ = {k: np.concatenate(v) for k, v in cols.items()}
        self._frames = np.stack([cat_["shard"], cat_["frame"]], 1)  # (F,2) shard, frame in shard
        self._offsets = np.concatenate([[0], np.cumsum(cat_["count"])])  # (F+1,) rows of frame i
        self._k, self._label = cat_["k"], cat_["label"]  # (R,) per instance row
        self.image_size: tuple[int, int] = (int(first[1]), int(first[2]))
        self._files = _LazyShards([s.path for s in self.shards])
        self.frame_cache = FrameCache() if frame_cache is None else frame_cache

    # -- bookkeeping
    def __len__(self) -> int:
        return int(self._frames.shape[0])

    def set_epoch(self, epoch: int) -> None:
        """Select the random stream of ``epoch`` (augmentation)."""
        self.epoch = int(epoch)

    def close(self) -> None:
        self._files.close()

    def category_counts(self) -> dict[str, int]:
        """Instances per category with at least ``min_pixels`` (>= 1) visible pixels, from the shard tables."""
        counts = np.bincount(self._label[self._label > 0].astype(np.int64), minlength=len(self.categories) + 1)
        return {c: int(n) for c, n in zip(self.categories, counts[1:])}

    def describe(self, i: int) -> dict[str, Any]:
        """Where sample ``i`` comes from: root, shard path, frame in shard, and its instances
        (k in the mask, semantic label; -1 = under ``min_pixels``, 0 = background)."""
        i = self._check_index(i)
        si, fr = (int(v) for v in self._frames[i])
        rows = slice(self._offsets[i], self._offsets[i + 1])
        return {"root": str(self.roots[self._shard_root[si]]), "shard": str(self.shards[si].path), "frame": fr,
                "instances": [(int(k), int(c)) for k, c in zip(self._k[rows], self._label[rows])]}

    def _check_index(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for {n} samples")
        return int(i) % n

    def _luts(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(256,) int64 semantic label and dense instance id of every mask value of frame ``i``."""
        rows = slice(self._offsets[i], self._offsets[i + 1])
        k, label = self._k[rows].astype(np.int64), self._label[rows].astype(np.int64)
        sem, inst = np.zeros(256, np.int64), np.zeros(256, np.int64)
        sem[k] = label
        kept = k[label > 0]
        inst[kept] = np.arange(1, kept.size + 1)
        return sem, inst

    def _geometry(self, rng: np.random.Generator) -> tuple[float, tuple[int, int], tuple[int, int], bool]:
        """Resize factor, resized (H', W'), canvas offsets (oy, ox) and flip of one sample."""
        (H, W), (h, w) = self.image_size, self.size
        f = self.scale
        if self.augment:
            j0, j1 = self.scale_jitter
            f *= math.exp(rng.uniform(math.log(j0), math.log(j1)))
        Hr, Wr = max(1, int(math.floor(H * f + 0.5))), max(1, int(math.floor(W * f + 0.5)))
        if self.augment:
            # crop (resized larger) or pad (smaller) at a uniform offset
            oy = int(rng.integers(min(0, h - Hr), max(0, h - Hr) + 1))
            ox = int(rng.integers(min(0, w - Wr), max(0, w - Wr) + 1))
            flip = bool(rng.random() < 0.5)
        else:
            oy, ox, flip = (h - Hr) // 2, (w - Wr) // 2, False
        return f, (Hr, Wr), (oy, ox), flip

    # -- loading
    def __getitem__(self, i: int) -> dict[str, Tensor]:
        i = self._check_index(i)
        si, fr = (int(v) for v in self._frames[i])
        info = self.shards[si]
        f, path = self._files.get(si), info.path
        color = self.frame_cache.read(f, path, "color", fr)  # (H,W,3) uint8
        depth = self.frame_cache.read(f, path, "depth", fr)  # (H,W) uint16 mm
        mask = self.frame_cache.read(f, path, "mask", fr)  # (H,W) uint8
        sem_lut, inst_lut = self._luts(i)

        rng = np.random.default_rng([self.seed, self.epoch, i])
        (H, W), (h, w) = self.image_size, self.size
        factor, (Hr, Wr), (oy, ox), flip = self._geometry(rng)

        # nearest: one gather per axis on the source arrays
        rows = source_indices(h, Hr, H, oy)
        cols = source_indices(w, Wr, W, ox)
        if flip:
            cols = cols[::-1]
        r, c = np.maximum(rows, 0), np.maximum(cols, 0)
        m = mask[r][:, c]
        semantic = sem_lut[m]
        instance = inst_lut[m]
        depth_m = depth[r][:, c].astype(np.float32) * np.float32(info.depth_unit)
        # the frame covers a rectangle of the canvas; outside it: ignore / no instance / no depth
        ry, rx = np.flatnonzero(rows >= 0), np.flatnonzero(cols >= 0)
        win = (slice(ry[0], ry[-1] + 1), slice(rx[0], rx[-1] + 1)) if ry.size and rx.size else (slice(0, 0),) * 2
        if ry.size < h or rx.size < w:
            outside = np.ones((h, w), bool)
            outside[win] = False
            semantic[outside] = IGNORE
            instance[outside] = 0
            depth_m[outside] = 0.0

        canvas = torch.zeros((3, h, w), dtype=torch.uint8)
        (cy, sy), (cx, sx) = paste_window(h, Hr, oy), paste_window(w, Wr, ox)
        if cy.stop > cy.start and cx.stop > cx.start:
            canvas[:, cy, cx] = _resize_color(color, (Hr, Wr))[:, sy, sx]
        if flip:
            canvas = canvas.flip(-1)
        color_t = canvas.float().div_(255.0)

        if self.augment:
            if self.color_jitter is not None:
                color_t[:, win[0], win[1]] = jitter_color(color_t[:, win[0], win[1]], *self.color_jitter.draw(rng))
            if rng.random() < self.noise_prob and depth_m[win].size:
                lo, hi = self.noise.hole_radius
                noise = dataclasses.replace(self.noise, hole_radius=(lo * factor, hi * factor))
                depth_m[win] = add_depth_noise(depth_m[win], noise, rng)

        present = np.bincount(instance.ravel(), minlength=1) > 0
        present[0] = False
        if not present[1:].all():  # instances cropped away: renumber the rest 1..n
            remap = np.zeros(present.size, np.int64)
            remap[present] = np.arange(1, int(present.sum()) + 1)
            instance = remap[instance]
        return {
            "color": color_t,
            "depth": torch.from_numpy(depth_m),
            "semantic": torch.from_numpy(semantic),
            "instance": torch.from_numpy(instance),
            "frame": torch.tensor(i, dtype=torch.int64),
        }
