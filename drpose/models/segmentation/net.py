"""Panoptic-DeepLab style network for RGB-D frames (Cheng et al., CVPR 2020, §3;
docs/networks.md, Segmentation).

Encoder (stride-2 stem + residual basic-block stages at strides 4, 8, 16, ...) -> ASPP on
the deepest stage -> decoder(s) that upsample to strides 8 and 4, each fused with a 1x1
projection of that encoder stage by a 5x5 depthwise-separable conv -> three heads at
stride 4: semantic logits (C + 1), centre heatmap (1, raw regression of a Gaussian) and
centre offsets (2, (dy, dx) in input pixels).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..common import NormKind, make_norm
from .config import OUTPUT_STRIDE, SegmentationConfig
from .plane import height_above_plane

__all__ = [
    "RGB_MEAN",
    "RGB_STD",
    "SegmentationNet",
    "SegmentationOutput",
    "check_frame_inputs",
    "normalize_inputs",
    "upsample_output",
]

# Fixed colour statistics (the ImageNet ones): the network owns its normalisation, so any
# caller that hands it RGB in [0, 1] gets the same encoding.
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


class SegmentationOutput(NamedTuple):
    """Raw head outputs at stride ``stride`` of the network input.

    semantic: (B, C+1, h, w) logits, class 0 = background (C+2 with ``other_class``: C+1 = other objects).
    center: (B, 1, h, w) centre heatmap, raw regression of a Gaussian peaking at 1 (no sigmoid).
    offset: (B, 2, h, w) (dy, dx) in input pixels from each pixel to its instance centre.
    stride: input pixels per output cell; cell (i, j) is centred on input pixel
        (i*stride + (stride-1)/2, j*stride + (stride-1)/2) (pixel centres at integers).
    input_size: (H, W) of the network input (h = ceil(H / stride)); None means (h*stride, w*stride).
    """

    semantic: Tensor
    center: Tensor
    offset: Tensor
    stride: int = OUTPUT_STRIDE
    input_size: tuple[int, int] | None = None


def _resample(x: Tensor, stride: int, input_size: tuple[int, int], size: tuple[int, int]) -> Tensor:
    """Bilinear resampling of a stride-``stride`` map of an ``input_size`` input to an image of
    ``size`` covering the same field of view. (B, C, h, w) -> (B, C, *size).

    Image pixel y sits at output cell (y + 0.5) / f - 0.5 with f = stride * H / hi: resizing by
    the factor f (align_corners=False) and cropping. One replicated cell on the bottom/right
    guarantees the resized grid covers the image despite rounding, and changes no value
    (bilinear resizing clamps at the border anyway).
    """
    (h, w), (hi, wi), (H, W) = x.shape[-2:], input_size, size
    if stride == 1 and (h, w) == (hi, wi) == (H, W):
        return x
    f = (stride * H / hi, stride * W / wi)
    x = F.pad(x, (0, 1, 0, 1), mode="replicate")
    up = F.interpolate(x, scale_factor=f, mode="bilinear", align_corners=False, recompute_scale_factor=False)
    return up[..., :H, :W]


def upsample_output(out: SegmentationOutput, size: tuple[int, int]) -> SegmentationOutput:
    """Resample ``out`` to an image of ``size`` (H, W) showing the same view as the network input
    (its ``input_size``): bilinear, offsets rescaled to pixels of ``size``. The result has
    stride 1 and input_size ``size``. Identity when ``out`` is already at that resolution."""
    size = (int(size[0]), int(size[1]))
    if min(size) < 1:
        raise ValueError(f"image size must be positive, got {size}")
    s = int(out.stride)
    h, w = out.semantic.shape[-2:]
    hi, wi = out.input_size if out.input_size is not None else (h * s, w * s)
    if (-(-hi // s), -(-wi // s)) != (h, w):
        raise ValueError(f"output grid {h}x{w} at stride {s} does not match input size {hi}x{wi}")
    offset = _resample(out.offset, s, (hi, wi), size)
    if (hi, wi) != size:
        offset = offset * offset.new_tensor([size[0] / hi, size[1] / wi]).view(1, 2, 1, 1)
    return SegmentationOutput(
        semantic=_resample(out.semantic, s, (hi, wi), size),
        center=_resample(out.center, s, (hi, wi), size),
        offset=offset,
        stride=1,
        input_size=size,
    )


def check_frame_inputs(color: Tensor | None, depth: Tensor | None, inputs: str) -> tuple[int, int, int]:
    """Validate a batch of frames for ``inputs`` ('rgbd' | 'rgb' | 'depth'); return (B, H, W).

    color: (B, 3, H, W) float in [0, 1] (may be None when inputs == 'depth').
    depth: (B, H, W) float metres, finite, >= 0, 0 = hole (may be None when inputs == 'rgb').
    """
    if inputs in ("rgbd", "rgb"):
        if not isinstance(color, Tensor):
            raise TypeError(
                f"color must be a (B, 3, H, W) float tensor for inputs={inputs!r}, got {type(color).__name__}"
            )
        if color.dim() != 4 or color.shape[1] != 3:
            raise ValueError(f"color must have shape (B, 3, H, W), got {tuple(color.shape)}")
        if not color.is_floating_point():
            raise ValueError(f"color must be a float tensor in [0, 1], got dtype {color.dtype}")
        if color.numel() and not (torch.isfinite(color).all() and color.min() >= 0 and color.max() <= 1):
            raise ValueError("color must be finite and in [0, 1] (divide uint8 images by 255)")
    if inputs in ("rgbd", "depth"):
        if not isinstance(depth, Tensor):
            raise TypeError(
                f"depth must be a (B, H, W) float tensor for inputs={inputs!r}, got {type(depth).__name__}"
            )
        if depth.dim() != 3:
            raise ValueError(f"depth must have shape (B, H, W), got {tuple(depth.shape)}")
        if not depth.is_floating_point():
            raise ValueError(f"depth must be a float tensor in metres, got dtype {depth.dtype}")
        if depth.numel() and not (torch.isfinite(depth).all() and depth.min() >= 0):
            raise ValueError("depth must be finite and >= 0 metres (0 marks a hole)")
    if inputs == "rgbd" and (color.shape[0], *color.shape[2:]) != tuple(depth.shape):
        raise ValueError(f"color {tuple(color.shape)} and depth {tuple(depth.shape)} disagree on (B, H, W)")
    b, h, w = (color.shape[0], *color.shape[2:]) if inputs != "depth" else depth.shape
    if b < 1 or h < 1 or w < 1:
        raise ValueError(f"empty input: batch {b}, size {h}x{w}")
    return b, h, w


def normalize_inputs(color: Tensor | None, depth: Tensor | None, inputs: str, depth_scale: float,
                     height_scale: float | None = None) -> Tensor:
    """The network's input encoding, (B, Cin, H, W) float.

    - RGB: (color - RGB_MEAN) / RGB_STD (3 channels);
    - depth: (depth - median valid depth of the frame) / depth_scale, 0 at holes (1 channel),
      then a hole channel, 1 where depth == 0 (1 channel). The median makes the encoding
      independent of the camera distance; holes stay distinguishable from the median depth.
    - with ``height_scale`` (metres per unit), the height above the frame's dominant plane
      (:func:`.plane.height_above_plane`; the table of a tabletop frame) / height_scale
      (1 channel after the hole channel).

    'rgbd' -> 5 channels [RGB, depth, hole] (+ height); 'rgb' -> 3 (depth unused); 'depth' -> 2
    (+ height; colour unused).
    """
    parts = []
    if inputs in ("rgbd", "rgb"):
        mean = color.new_tensor(RGB_MEAN).view(1, 3, 1, 1)
        std = color.new_tensor(RGB_STD).view(1, 3, 1, 1)
        parts.append((color - mean) / std)
    if inputs in ("rgbd", "depth"):
        valid = depth > 0
        flat = torch.where(valid, depth, torch.nan).flatten(1)
        median = torch.nan_to_num(flat.nanmedian(dim=1).values, nan=0.0).view(-1, 1, 1)  # all-hole frame -> 0
        rel = torch.where(valid, (depth - median) / depth_scale, torch.zeros_like(depth))
        parts += [rel.unsqueeze(1), (~valid).to(depth.dtype).unsqueeze(1)]
        if height_scale is not None:
            parts.append((height_above_plane(depth) / height_scale).unsqueeze(1))
    return torch.cat(parts, dim=1)


# ----------------------------------------------------------------------------- layers


def _conv_norm_act(cin: int, cout: int, k: int, norm: NormKind, stride: int = 1, dilation: int = 1,
                   act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(cin, cout, k, stride, padding=dilation * (k // 2), dilation=dilation, bias=False),
        make_norm(norm, cout, dims=2),
    ]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def separable_conv(cin: int, cout: int, norm: NormKind, k: int = 5) -> nn.Sequential:
    """Depthwise k x k + norm + ReLU, pointwise 1x1 + norm + ReLU (Panoptic-DeepLab's decoder/head conv)."""
    return nn.Sequential(
        nn.Conv2d(cin, cin, k, padding=k // 2, groups=cin, bias=False),
        make_norm(norm, cin, dims=2),
        nn.ReLU(inplace=True),
        _conv_norm_act(cin, cout, 1, norm),
    )


class BasicBlock(nn.Module):
    """ResNet basic block: 3x3 (stride) - norm - ReLU - 3x3 - norm, plus a (projected) shortcut, ReLU."""

    def __init__(self, cin: int, cout: int, stride: int, norm: NormKind) -> None:
        super().__init__()
        self.body = nn.Sequential(
            _conv_norm_act(cin, cout, 3, norm, stride=stride), _conv_norm_act(cout, cout, 3, norm, act=False)
        )
        same = stride == 1 and cin == cout
        self.shortcut = nn.Identity() if same else _conv_norm_act(cin, cout, 1, norm, stride=stride, act=False)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.body(x) + self.shortcut(x), inplace=True)


class Encoder(nn.Module):
    """(B, Cin, H, W) -> features of every stage, [(B, widths[i], H / 2^(i+2), W / 2^(i+2))]."""

    def __init__(self, cfg: SegmentationConfig) -> None:
        super().__init__()
        self.stem = _conv_norm_act(cfg.in_channels, cfg.stem_width, 3, cfg.norm, stride=2)
        stages, cin = [], cfg.stem_width
        for width, depth in zip(cfg.encoder_widths, cfg.encoder_depths):
            blocks = [BasicBlock(cin, width, 2, cfg.norm)]
            blocks += [BasicBlock(width, width, 1, cfg.norm) for _ in range(depth - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = width
        self.stages = nn.ModuleList(stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling (DeepLabv3): 1x1, one dilated 3x3 per rate, image pooling;
    concatenated and projected by 1x1. (B, cin, h, w) -> (B, width, h, w)."""

    def __init__(self, cin: int, width: int, rates: tuple[int, ...], norm: NormKind) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            [_conv_norm_act(cin, width, 1, norm)] + [_conv_norm_act(cin, width, 3, norm, dilation=r) for r in rates]
        )
        # GroupNorm works on the 1x1 pooled map at any batch size (BatchNorm needs B > 1 in training)
        self.pool = _conv_norm_act(cin, width, 1, norm)
        self.project = _conv_norm_act(width * (len(rates) + 2), width, 1, norm)

    def forward(self, x: Tensor) -> Tensor:
        pooled = self.pool(x.mean(dim=(2, 3), keepdim=True)).expand(-1, -1, *x.shape[2:])
        return self.project(torch.cat([b(x) for b in self.branches] + [pooled], dim=1))


class Decoder(nn.Module):
    """ASPP on the deepest features, then x2 upsampling to stride 8 and 4, each step concatenated
    with a 1x1 projection of that encoder stage and fused by a 5x5 separable conv.
    features (as :class:`Encoder`) -> (B, width, H/4, W/4)."""

    def __init__(self, cfg: SegmentationConfig, width: int, skip_widths: tuple[int, int]) -> None:
        super().__init__()
        self.aspp = ASPP(cfg.encoder_widths[-1], cfg.aspp_width, cfg.aspp_rates, cfg.norm)
        # encoder stage 1 is stride 8, stage 0 stride 4
        self.skips = nn.ModuleList([
            _conv_norm_act(cfg.encoder_widths[1], skip_widths[0], 1, cfg.norm),
            _conv_norm_act(cfg.encoder_widths[0], skip_widths[1], 1, cfg.norm),
        ])
        self.fuse = nn.ModuleList([
            separable_conv(cfg.aspp_width + skip_widths[0], width, cfg.norm),
            separable_conv(width + skip_widths[1], width, cfg.norm),
        ])

    def forward(self, feats: list[Tensor]) -> Tensor:
        x = self.aspp(feats[-1])
        for skip, fuse, f in zip(self.skips, self.fuse, (feats[1], feats[0])):
            x = F.interpolate(x, size=f.shape[2:], mode="bilinear", align_corners=False)
            x = fuse(torch.cat([x, skip(f)], dim=1))
        return x


def _head(cin: int, width: int, cout: int, norm: NormKind) -> nn.Sequential:
    return nn.Sequential(separable_conv(cin, width, norm), nn.Conv2d(width, cout, 1))


# ----------------------------------------------------------------------------- network


class SegmentationNet(nn.Module):
    """forward(color (B,3,H,W) float [0,1] RGB, depth (B,H,W) float metres, 0 = hole)
    -> SegmentationOutput(semantic (B,C+1,h,w), center (B,1,h,w), offset (B,2,h,w)),
    h = ceil(H/4), w = ceil(W/4).

    Any H, W >= 1: the encoded input is zero-padded on the bottom/right to a multiple of
    ``config.input_multiple`` (the deepest stride) and the outputs are cropped back to
    ceil(H/4) x ceil(W/4). With ``inputs='rgb'`` depth may be None, with ``'depth'`` colour.
    """

    config_class = SegmentationConfig

    def __init__(self, config: SegmentationConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = Encoder(c)
        self.decoder = Decoder(c, c.decoder_width, c.skip_widths)
        if c.dual_decoder:
            self.instance_decoder = Decoder(c, c.instance_decoder_width, c.instance_skip_widths)
            inst_in = c.instance_decoder_width
        else:
            self.instance_decoder = None
            inst_in = c.decoder_width
        self.semantic_head = _head(c.decoder_width, c.head_width, c.semantic_classes, c.norm)
        self.center_head = _head(inst_in, c.instance_head_width, 1, c.norm)
        self.offset_head = _head(inst_in, c.instance_head_width, 2, c.norm)

    @property
    def stride(self) -> int:
        return self.config.output_stride

    def forward(self, color: Tensor | None, depth: Tensor | None = None) -> SegmentationOutput:
        c = self.config
        _, h, w = check_frame_inputs(color, depth, c.inputs)
        x = normalize_inputs(color, depth, c.inputs, c.depth_scale, c.height_scale if c.height_channel else None)
        m = c.input_multiple
        x = F.pad(x, (0, -w % m, 0, -h % m))  # zeros = what the convs see past the border anyway
        feats = self.encoder(x)
        sem_feat = self.decoder(feats)
        inst_feat = self.instance_decoder(feats) if self.instance_decoder is not None else sem_feat
        s = c.output_stride
        ho, wo = -(-h // s), -(-w // s)
        return SegmentationOutput(
            semantic=self.semantic_head(sem_feat)[..., :ho, :wo],
            center=self.center_head(inst_feat)[..., :ho, :wo],
            offset=self.offset_head(inst_feat)[..., :ho, :wo],
            stride=s,
            input_size=(h, w),
        )
