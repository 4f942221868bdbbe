"""Per-instance category classifier on full-resolution crops (docs/networks.md, Segmentation,
"Instance classifier"; R-CNN, Girshick et al., "Rich feature hierarchies for accurate object
detection and semantic segmentation", CVPR 2014: region proposals + a per-region classifier).

The bottom-up segmenter proposes the instance masks; its stride-4 semantic head at 160x120
sees a mug as 3x3 cells, too few to tell the categories apart. Each mask is therefore cut out
of the ORIGINAL frame as a square crop around its bounding box, resampled to S x S, and a
small residual CNN classifies it.

With ``mask_head`` the same network also redraws each proposal's mask at crop resolution
(Mask R-CNN's per-region mask head, He et al., "Mask R-CNN", ICCV 2017, on the bottom-up
proposals instead of box proposals, the proposal's own mask being one of the crop's input
channels): the stride-4 masks are ragged at the edges and lose thin parts, and the crop sees
the object at up to 16x the network's resolution.

Pieces: :func:`crop_boxes` (integer square boxes), :func:`instance_crops` (the crops' input
encoding; its height channel from :func:`.plane.frame_height`), :class:`CropClassifierConfig`,
:class:`CropClassifier` and :func:`paste_masks` (crop-resolution mask logits back into the frame).
"""
from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import Tensor, nn

from ..common import NormKind, PresetConfig
from .net import RGB_MEAN, RGB_STD, BasicBlock, _conv_norm_act

__all__ = [
    "CLASSIFIER_PRESETS",
    "CropClassifierConfig",
    "CropClassifier",
    "crop_boxes",
    "boxes_from_extents",
    "instance_crops",
    "paste_masks",
]

CLASSIFIER_PRESETS: dict[str, dict[str, Any]] = {
    # GPU: 96x96 crops, a ResNet-18-like layout (2 blocks per stage) to stride 16.
    "paper": {},
    # 2 CPU cores: a stride-2 stem (a stride-1 stem at 64x64 costs 2.5x) and one block per
    # stage; a training step of 64 crops of 64x64 in 0.13 s on one thread (docs/networks.md).
    "small": dict(stem_width=24, stem_stride=2, widths=(32, 64, 128, 192), depths=(1, 1, 1, 1), dropout=0.1),
}


class CropClassifierConfig(PresetConfig):
    """Instance classifier; the field defaults are the ``paper`` preset, ``preset('small')``
    trains on a 2-core CPU. The pipeline's ``segment.classifier`` section sets ``crop_size``
    and ``margin`` (they travel in the checkpoint, so inference crops as training did)."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = CLASSIFIER_PRESETS

    num_categories: int = Field(6, ge=1, description="C categories; logits (B, C), class k = category k+1")
    background: bool = Field(False, description="one more logit (the last, index C) for 'no object of the run': "
                                                "a distractor or a false proposal; logits (B, C+1)")
    crop_size: int = Field(64, ge=8, description="S: crops are S x S")
    margin: float = Field(0.15, ge=0.0, le=2.0, description="box side = longer bbox side x (1 + 2 margin)")
    use_height: bool = Field(True, description="add the height above the frame's dominant plane")
    frame_channel: bool = Field(False, description="add a channel that is 1 where the crop box lies in the frame "
                                                   "and 0 where it leaves it, so that an object cut by the "
                                                   "frame's border is told from one that ends there")
    depth_scale: float = Field(0.1, gt=0.0, description="metres per unit of (depth - median depth in the mask)")
    height_scale: float = Field(0.05, gt=0.0, description="metres per unit of the height channel")
    norm: NormKind = "group"
    # a 3x3 stem (stride 1 or 2), then one residual stage per entry, each halving the resolution
    stem_width: int = Field(32, ge=1)
    stem_stride: int = Field(1, ge=1, le=2)
    widths: tuple[int, ...] = (32, 64, 128, 256)
    depths: tuple[int, ...] = (2, 2, 2, 2)
    dropout: float = Field(0.2, ge=0.0, lt=1.0, description="before the final linear layer (training only)")
    mask_head: bool = Field(False, description="also predict the instance's mask at crop resolution "
                                               "(forward(crops, with_masks=True))")
    mask_width: int = Field(32, ge=1, description="channels of the mask head's top-down path")

    @model_validator(mode="after")
    def _check(self) -> CropClassifierConfig:
        if not self.widths or len(self.depths) != len(self.widths):
            raise ValueError(f"widths ({len(self.widths)}) and depths ({len(self.depths)}) need the same, "
                             "non-zero number of entries")
        if min(self.widths) < 1 or min(self.depths) < 1:
            raise ValueError(f"widths and depths must all be >= 1, got {self.widths} / {self.depths}")
        return self

    @property
    def num_outputs(self) -> int:
        """Logits per crop: C, + 1 (background, the last) with ``background``."""
        return self.num_categories + int(self.background)

    @property
    def in_channels(self) -> int:
        """RGB, relative depth, mask (5), + height with ``use_height``, + in-frame with ``frame_channel``."""
        return 5 + int(self.use_height) + int(self.frame_channel)


class CropClassifier(nn.Module):
    """forward(crops (B, Cin, S, S) from :func:`instance_crops`) -> logits (B, C), or (B, C+1)
    with ``config.background`` (the last logit = background).

    Stem 3x3 conv (stride 1) -> residual basic-block stages (the first block of each strides 2)
    -> global average pooling -> dropout -> linear. Any S >= 1 works (the pooling is global);
    the config's ``crop_size`` is what the pipeline trains and infers with.

    With ``config.mask_head``, ``forward(crops, with_masks=True)`` also returns mask logits (B, S, S):
    a top-down path (FPN-like: 1x1 laterals on the stem and on every stage but the last two,
    nearest 2x upsampling and a 3x3 conv per level) ends at the stem's resolution, a 1x1 conv
    gives the logits, upsampled bilinearly to S x S, plus a learnt multiple of the input mask
    channel (2 m - 1), so the head starts from the proposal and learns its corrections.
    """

    config_class = CropClassifierConfig

    def __init__(self, config: CropClassifierConfig) -> None:
        super().__init__()
        self.config = c = config
        self.stem = _conv_norm_act(c.in_channels, c.stem_width, 3, c.norm, stride=c.stem_stride)
        stages, cin = [], c.stem_width
        for width, depth in zip(c.widths, c.depths):
            stages.append(BasicBlock(cin, width, 2, c.norm))
            stages += [BasicBlock(width, width, 1, c.norm) for _ in range(depth - 1)]
            cin = width
        self.stages = nn.Sequential(*stages)
        self.dropout = nn.Dropout(c.dropout)
        self.fc = nn.Linear(cin, c.num_outputs)
        self._mask_taps: frozenset[int] = frozenset()  # blocks of ``stages`` whose outputs the mask head reads
        if c.mask_head:
            # levels: the stem (stride s), then stages 0 .. n-3 (strides 2s, 4s, ...); the last two
            # stages are left out (for `small` at 64x64 they are 4x4 and 2x2: too coarse for a mask)
            levels = [c.stem_width, *c.widths[:max(len(c.widths) - 2, 1)]]
            w = c.mask_width
            self.mask_laterals = nn.ModuleList(nn.Conv2d(ch, w, 1) for ch in levels)
            self.mask_smooth = nn.ModuleList(_conv_norm_act(w, w, 3, c.norm) for _ in levels)
            self.mask_logits = nn.Conv2d(w, 1, 1)
            self.mask_prior = nn.Parameter(torch.tensor(2.0))  # logit per unit of (2 m - 1), learnt
            # the last block of each tapped stage in the flat ``stages`` (its output is that stage's feature)
            self._mask_taps = frozenset(sum(c.depths[:i + 1]) - 1 for i in range(len(levels) - 1))

    def _check(self, crops: Tensor) -> None:
        c = self.config
        if not isinstance(crops, Tensor) or crops.dim() != 4 or crops.shape[1] != c.in_channels:
            shape = tuple(crops.shape) if isinstance(crops, Tensor) else type(crops).__name__
            raise ValueError(f"crops must have shape (B, {c.in_channels}, S, S), got {shape}")

    def forward(self, crops: Tensor, with_masks: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """crops (B, Cin, S, S) -> class logits (B, C[+1]); with ``with_masks`` (a mask head
        only) also mask logits (B, S, S). A flag rather than a second method, so that a
        DistributedDataParallel wrapper syncs the mask head's gradients too."""
        c = self.config
        self._check(crops)
        if with_masks and not c.mask_head:
            raise ValueError("this classifier has no mask head (config.mask_head is false)")
        x = self.stem(crops)
        feats = [x]
        for i, block in enumerate(self.stages):
            x = block(x)
            if with_masks and i in self._mask_taps:
                feats.append(x)
        logits = self.fc(self.dropout(x.mean(dim=(2, 3))))
        if not with_masks:
            return logits
        top = None
        for level in reversed(range(len(self.mask_laterals))):
            lat = self.mask_laterals[level](feats[level])
            top = lat if top is None else lat + F.interpolate(top, size=lat.shape[2:], mode="nearest")
            top = self.mask_smooth[level](top)
        mask = F.interpolate(self.mask_logits(top), size=crops.shape[2:], mode="bilinear", align_corners=False)[:, 0]
        return logits, mask + self.mask_prior * (2.0 * crops[:, 4] - 1.0)


# ----------------------------------------------------------------------------- crops
def crop_boxes(masks: Tensor, margin: float = 0.15, boxes_jitter: Tensor | None = None) -> Tensor:
    """Integer square crop boxes around the masks' bounding boxes.

    Args:
        masks: (K, H, W) bool, each with at least one pixel (``ValueError`` naming the first
            empty one otherwise).
        margin: the box side is L (1 + 2 margin), L the longer bbox side in pixels.
        boxes_jitter: (K, 3) float [dy, dx, scale] or None: the centre moves by (dy, dx) x the
            nominal side and the side is multiplied by ``scale`` (training augmentation).

    Returns:
        (K, 3) int64 [y0, x0, side]: rows y0 .. y0+side-1 and columns x0 .. x0+side-1 of the
        frame (may reach outside it). Without jitter the side has the parity of L, so a mask
        is centred exactly along its longer axis (to half a pixel along the other).
    """
    if masks.dim() != 3:
        raise ValueError(f"masks must have shape (K, H, W), got {tuple(masks.shape)}")
    k = masks.shape[0]
    rows, cols = masks.any(dim=2), masks.any(dim=1)  # (K, H), (K, W)
    empty = ~rows.any(dim=1)
    if bool(empty.any()):
        raise ValueError(f"mask {int(empty.nonzero()[0])} of {k} is empty: an instance crop needs at least one pixel")
    if boxes_jitter is not None and tuple(boxes_jitter.shape) != (k, 3):
        raise ValueError(f"boxes_jitter must have shape ({k}, 3) [dy, dx, scale], got {tuple(boxes_jitter.shape)}")
    if not margin >= 0:
        raise ValueError(f"margin must be >= 0, got {margin}")

    def extent(any_: Tensor) -> tuple[Tensor, Tensor]:  # first and last index with a pixel
        idx = torch.arange(any_.shape[1], device=any_.device).expand_as(any_)
        lo = torch.where(any_, idx, any_.shape[1]).min(dim=1).values
        hi = torch.where(any_, idx, -1).max(dim=1).values
        return lo, hi

    (r0, r1), (c0, c1) = extent(rows), extent(cols)
    return boxes_from_extents(torch.stack([r0, r1, c0, c1], dim=1), margin, boxes_jitter)


def boxes_from_extents(extents: Tensor, margin: float = 0.15, boxes_jitter: Tensor | None = None) -> Tensor:
    """:func:`crop_boxes` from the masks' extents (K, 4) int64 [first row, last row, first
    column, last column] (inclusive). Returns (K, 3) int64 [y0, x0, side]."""
    r0, r1, c0, c1 = extents.long().unbind(dim=1)
    long = torch.maximum(r1 - r0 + 1, c1 - c0 + 1).double()
    nominal = long * (1.0 + 2.0 * margin)
    scale = torch.ones_like(nominal) if boxes_jitter is None else boxes_jitter[:, 2].double().to(long.device)
    if not bool((scale > 0).all()):
        raise ValueError("boxes_jitter scale must be > 0")
    # side = L + 2 p keeps the parity of L (exact centring along the longer axis)
    pad = torch.floor((nominal * scale - long) / 2.0 + 0.5)
    side = (long + 2.0 * pad).clamp_min(1.0).long()
    y0 = torch.div(r0 + r1 + 1 - side, 2, rounding_mode="floor")
    x0 = torch.div(c0 + c1 + 1 - side, 2, rounding_mode="floor")
    if boxes_jitter is not None:
        shift = torch.floor(boxes_jitter[:, :2].double().to(long.device) * nominal[:, None] + 0.5).long()
        y0, x0 = y0 + shift[:, 0], x0 + shift[:, 1]
    return torch.stack([y0, x0, side], dim=1)


def _masked_median(x: Tensor, keep: Tensor) -> Tensor | None:
    """Median (lower middle for an even count) of ``x[keep]``; None when nothing is kept."""
    vals = x[keep]
    return vals.median() if vals.numel() else None


def instance_crops(color: Tensor, depth: Tensor, masks: Tensor, size: int, *, margin: float = 0.15,
                   height: Tensor | None = None, boxes_jitter: Tensor | None = None,
                   depth_scale: float = 0.1, height_scale: float = 0.05, frame: bool = False) -> Tensor:
    """The classifier's input: one S x S crop per mask, from the frame at its own resolution.

    Args:
        color: (3, H, W) float RGB in [0, 1] (uint8 0..255 is accepted too and divided by 255).
        depth: (H, W) float metres, 0 = hole.
        masks: (K, H, W) bool, one instance each; an empty mask is a ``ValueError``.
        size: S.
        margin, boxes_jitter: the square box (:func:`crop_boxes`); parts outside the frame are
            padded (colour 0 after normalisation = the mean colour, depth a hole, mask 0).
        height: (H, W) float metres above the table plane (:func:`.plane.frame_height`) or None (no
            height channel).
        depth_scale, height_scale: metres per unit of the depth and height channels.
        frame: add the in-frame channel, the share of each crop pixel that lies in the frame
            (1 inside, 0 beyond the border, between on the resampled edge).

    Returns:
        (K, Cin, S, S) float32, channels [R, G, B, depth, mask] (+ height) (+ in-frame): RGB normalised with
        the segmentation net's RGB_MEAN / RGB_STD; depth = (d - median valid depth under the
        crop's mask) / depth_scale, 0 at holes (no valid depth under the mask: the median of
        the crop's valid depths; none at all: 0); mask 0/1; height / height_scale, 0 at holes.

    Resampling: the box is cut out of the frame at integer pixels and resized to S x S,
    bilinear for colour, depth and height (antialiased when shrinking; depth and height are
    averaged over valid pixels only, a crop pixel with under half its weight on valid depth is
    a hole), nearest (centre-aligned) for the mask.
    """
    if color.dim() != 3 or color.shape[0] != 3:
        raise ValueError(f"color must have shape (3, H, W), got {tuple(color.shape)}")
    H, W = color.shape[1:]
    if tuple(depth.shape) != (H, W):
        raise ValueError(f"depth {tuple(depth.shape)} and color {tuple(color.shape)} disagree on (H, W)")
    if masks.dim() != 3 or tuple(masks.shape[1:]) != (H, W):
        raise ValueError(f"masks must have shape (K, {H}, {W}), got {tuple(masks.shape)}")
    if height is not None and tuple(height.shape) != (H, W):
        raise ValueError(f"height must have shape ({H}, {W}), got {tuple(height.shape)}")
    if int(size) < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    S = int(size)
    masks = masks.bool()
    boxes = crop_boxes(masks, margin, boxes_jitter)
    scale_rgb = 255.0 if color.dtype == torch.uint8 else 1.0
    mean = torch.tensor(RGB_MEAN, dtype=torch.float32, device=depth.device).view(3, 1, 1)
    std = torch.tensor(RGB_STD, dtype=torch.float32, device=depth.device).view(3, 1, 1)
    out = []
    for i, (y0, x0, side) in enumerate(boxes.tolist()):
        ya, yb, xa, xb = max(y0, 0), min(y0 + side, H), max(x0, 0), min(x0 + side, W)
        # channels: R, G, B, inside the frame, depth, depth valid, height, mask
        canvas = torch.zeros((8, side, side), dtype=torch.float32, device=depth.device)
        if yb > ya and xb > xa:
            win = (slice(ya, yb), slice(xa, xb))
            dst = (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))
            d = depth[win].float()
            valid = (d > 0).float()
            canvas[(slice(0, 3), *dst)] = color[(slice(None), *win)].float() / scale_rgb
            canvas[(3, *dst)] = 1.0
            canvas[(4, *dst)] = d * valid
            canvas[(5, *dst)] = valid
            if height is not None:
                canvas[(6, *dst)] = height[win].float() * valid
            canvas[(7, *dst)] = masks[(i, *win)].float()
        smooth = F.interpolate(canvas[None, :7], size=(S, S), mode="bilinear", align_corners=False,
                               antialias=side > S)[0]
        m = F.interpolate(canvas[None, 7:], size=(S, S), mode="nearest-exact")[0, 0]
        inside, valid_w = smooth[3], smooth[5]
        rgb = torch.where(inside >= 0.5, (smooth[:3] / inside.clamp_min(1e-6) - mean) / std, 0.0)
        hole = valid_w < 0.5
        d = torch.where(hole, 0.0, smooth[4] / valid_w.clamp_min(1e-6))
        med = _masked_median(d, (m > 0) & ~hole)
        med = _masked_median(d, ~hole) if med is None else med
        rel = torch.zeros_like(d) if med is None else torch.where(hole, 0.0, (d - med) / depth_scale)
        parts = [rgb, rel[None], m[None]]
        if height is not None:
            parts.append(torch.where(hole, 0.0, smooth[6] / valid_w.clamp_min(1e-6) / height_scale)[None])
        if frame:
            parts.append(inside[None])
        out.append(torch.cat(parts, dim=0))
    if not out:
        return torch.zeros((0, 5 + int(height is not None) + int(frame), S, S), dtype=torch.float32,
                           device=depth.device)
    return torch.stack(out)


def paste_masks(mask_logits: Tensor, boxes: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Crop-resolution mask logits back into the frame.

    Args:
        mask_logits: (K, S, S) from ``CropClassifier.forward(crops, with_masks=True)``.
        boxes: (K, 3) int64 [y0, x0, side], the crops' boxes (:func:`crop_boxes` with the
            classifier's margin), possibly reaching outside the frame.
        image_size: (H, W).

    Returns:
        (K, H, W) float32 probabilities (sigmoid of the logits resized bilinearly to side x
        side, half-pixel centres as :func:`instance_crops` resamples), 0 outside each box.
    """
    if mask_logits.dim() != 3 or boxes.shape != (mask_logits.shape[0], 3):
        raise ValueError(f"mask_logits (K, S, S) and boxes (K, 3) disagree: {tuple(mask_logits.shape)}, "
                         f"{tuple(boxes.shape)}")
    H, W = image_size
    out = torch.zeros((mask_logits.shape[0], H, W), dtype=torch.float32, device=mask_logits.device)
    for k, (y0, x0, side) in enumerate(boxes.tolist()):
        ya, yb, xa, xb = max(y0, 0), min(y0 + side, H), max(x0, 0), min(x0 + side, W)
        if yb <= ya or xb <= xa:
            continue
        up = F.interpolate(mask_logits[k][None, None].float(), size=(side, side), mode="bilinear",
                           align_corners=False)[0, 0]
        out[k, ya:yb, xa:xb] = up[ya - y0:yb - y0, xa - x0:xb - x0].sigmoid()
    return out
