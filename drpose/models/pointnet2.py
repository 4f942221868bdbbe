"""PointNet++ multi-scale-grouping (MSG) building blocks, pure PyTorch.

Set abstraction: farthest point sampling picks centres, a ball query per radius gathers
neighbours, a shared 1x1-conv MLP runs on [xyz - centre, features] and a max over the
neighbourhood pools them. Feature propagation interpolates coarse features back to the
finer level (3-NN inverse distance) and mixes them with the skip features.
The grouped relative xyz is not divided by the radius (SGPA's layout).
"""
from __future__ import annotations

from typing import Literal, Sequence

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn

from drpose.geometry import ball_query, farthest_point_sample, gather_points, three_nn_interpolate

from .common import NormKind, PresetConfig, check_points, make_norm

__all__ = [
    "FpsStart",
    "sample_farthest",
    "SetAbstractionMSG",
    "FeaturePropagation",
    "PointNet2Config",
    "PointNet2MSG",
]

# "first": index 0, as both reference FPS kernels. "farthest": the point farthest from the
# centroid -- independent of the point order, so the sampled centres are too.
FpsStart = Literal["first", "farthest"]


def sample_farthest(
    points: Tensor, n: int, *, start: FpsStart = "farthest", skip_small_norm: bool = False
) -> Tensor:
    """Farthest point sampling of min(n, N) points with a per-cloud start rule.

    Args:
        points: (B, N, 3).
        n: wanted number of samples (clamped to N so small clouds still work).
        start: ``"first"`` (index 0) or ``"farthest"`` (farthest from the centroid).
        skip_small_norm: PoinTr's magnitude-skip quirk, see ``drpose.geometry``.

    Returns:
        (B, min(n, N)) long indices.
    """
    b, num, _ = points.shape
    n = min(n, num)
    if start == "first":
        return farthest_point_sample(points, n, skip_small_norm=skip_small_norm, start=0)
    if start != "farthest":
        raise ValueError(f"unknown FPS start {start!r} (expected 'first' or 'farthest')")
    with torch.no_grad():
        pts = points.detach()
        first = (pts - pts.mean(1, keepdim=True)).square().sum(-1).argmax(1)  # (B,)
        # Swap the start point to index 0 (the geometry kernel starts there), then map back.
        perm = torch.arange(num, device=points.device).repeat(b, 1)
        rows = torch.arange(b, device=points.device)
        perm[rows, first] = 0
        perm[:, 0] = first
        swapped = gather_points(pts, perm, validate=False)
        idx = farthest_point_sample(swapped, n, skip_small_norm=skip_small_norm, start=0)
        return perm.gather(1, idx)


def _conv_stack(
    channels: Sequence[int], dims: int, norm: NormKind, groups: int
) -> nn.Sequential:
    """1x1 conv -> norm -> ReLU for each consecutive pair of ``channels`` (last layer included)."""
    conv = nn.Conv1d if dims == 1 else nn.Conv2d
    layers: list[nn.Module] = []
    for cin, cout in zip(channels[:-1], channels[1:]):
        layers += [conv(cin, cout, 1, bias=False), make_norm(norm, cout, dims, groups), nn.ReLU()]
    return nn.Sequential(*layers)


class SetAbstractionMSG(nn.Module):
    """One MSG set-abstraction level.

    Args:
        npoint: number of centres (clamped to the input size at run time).
        radii, nsamples: one ball (radius, samples) per scale.
        mlps: per scale, the output widths of the shared MLP.
        in_channels: feature channels of the input (0 = coordinates only).
    """

    def __init__(
        self,
        npoint: int,
        radii: Sequence[float],
        nsamples: Sequence[int],
        mlps: Sequence[Sequence[int]],
        in_channels: int,
        *,
        norm: NormKind = "group",
        norm_groups: int = 8,
        fps_start: FpsStart = "farthest",
    ) -> None:
        super().__init__()
        if not (len(radii) == len(nsamples) == len(mlps)):
            raise ValueError("radii, nsamples and mlps need one entry per scale")
        self.npoint = npoint
        self.radii = tuple(float(r) for r in radii)
        self.nsamples = tuple(int(s) for s in nsamples)
        self.fps_start = fps_start
        self.mlps = nn.ModuleList(
            _conv_stack([in_channels + 3, *widths], 2, norm, norm_groups) for widths in mlps
        )
        self.out_channels = sum(widths[-1] for widths in mlps)

    def forward(self, xyz: Tensor, feats: Tensor | None) -> tuple[Tensor, Tensor]:
        """xyz (B, N, 3), feats (B, C, N) or None -> centres (B, n, 3), features (B, C_out, n)."""
        idx = sample_farthest(xyz, self.npoint, start=self.fps_start)
        centres = gather_points(xyz, idx, validate=False)
        point_feats = None if feats is None else feats.transpose(1, 2)  # (B, N, C)
        pooled = []
        for radius, nsample, mlp in zip(self.radii, self.nsamples, self.mlps):
            group = ball_query(centres, xyz, radius, nsample)  # (B, n, s)
            rel = gather_points(xyz, group, validate=False) - centres[:, :, None, :]
            if point_feats is not None:
                rel = torch.cat([rel, gather_points(point_feats, group, validate=False)], dim=-1)
            h = mlp(rel.permute(0, 3, 1, 2))  # (B, C', n, s)
            pooled.append(h.amax(dim=-1))
        return centres, torch.cat(pooled, dim=1)


class FeaturePropagation(nn.Module):
    """Interpolate features from ``known`` to ``unknown`` points and mix with skip features."""

    def __init__(
        self, channels: Sequence[int], *, norm: NormKind = "group", norm_groups: int = 8
    ) -> None:
        super().__init__()
        self.mlp = _conv_stack(channels, 1, norm, norm_groups)

    def forward(
        self, unknown: Tensor, known: Tensor, skip: Tensor | None, known_feats: Tensor
    ) -> Tensor:
        """unknown (B, n, 3), known (B, m, 3), skip (B, C1, n) | None, known_feats (B, C2, m)
        -> (B, C_out, n). Concatenation order: [interpolated, skip]."""
        h = three_nn_interpolate(unknown, known, known_feats)
        if skip is not None:
            h = torch.cat([h, skip], dim=1)
        return self.mlp(h)


class PointNet2Config(PresetConfig):
    """PointNet++ MSG encoder/decoder (SGPA's ``Pointnet2MSG(input_channels=0)``)."""

    sa_npoints: tuple[int, ...] = (512, 256, 128, 64)
    sa_radii: tuple[tuple[float, ...], ...] = (
        (0.01, 0.02),
        (0.02, 0.04),
        (0.04, 0.08),
        (0.08, 0.16),
    )
    sa_nsamples: tuple[tuple[int, ...], ...] = ((16, 32), (16, 32), (16, 32), (16, 32))
    sa_mlps: tuple[tuple[tuple[int, ...], ...], ...] = (
        ((16, 16, 32), (32, 32, 64)),
        ((64, 64, 128), (64, 96, 128)),
        ((128, 196, 256), (128, 196, 256)),
        ((256, 256, 512), (256, 384, 512)),
    )
    # FP widths, shallow -> deep (FP for level k feeds level k-1); fp_mlps[0][-1] is the output.
    fp_mlps: tuple[tuple[int, ...], ...] = ((64, 64), (128, 128), (256, 256), (512, 512))
    norm: NormKind = "group"
    norm_groups: int = Field(8, ge=1)
    fps_start: FpsStart = "farthest"

    PRESETS = {
        "paper": {},
        "small": {
            # 4x fewer centres than SGPA, so radii x2 (= sqrt 4) keep the balls' union covering
            # the same share of the surface; with SGPA's radii 77-89 % of the first level's
            # 0.01 balls held only their centre on 1024-point priors (docs/status.md)
            "sa_npoints": (128, 64, 32, 16),
            "sa_radii": ((0.02, 0.04), (0.04, 0.08), (0.08, 0.16), (0.16, 0.32)),
            "sa_nsamples": ((8, 16), (8, 16), (8, 16), (8, 16)),
            "sa_mlps": (
                ((8, 16), (16, 32)),
                ((32, 64), (32, 64)),
                ((64, 96), (64, 96)),
                ((96, 128), (96, 128)),
            ),
            "fp_mlps": ((32, 32), (64, 64), (96, 96), (128, 128)),
        },
    }

    @model_validator(mode="after")
    def _check_levels(self) -> "PointNet2Config":
        levels = len(self.sa_npoints)
        if levels < 1:
            raise ValueError("at least one set-abstraction level is needed")
        for name in ("sa_radii", "sa_nsamples", "sa_mlps", "fp_mlps"):
            if len(getattr(self, name)) != levels:
                raise ValueError(f"{name} needs {levels} entries (one per SA level)")
        for k in range(levels):
            scales = len(self.sa_radii[k])
            if scales < 1 or len(self.sa_nsamples[k]) != scales or len(self.sa_mlps[k]) != scales:
                raise ValueError(f"SA level {k}: radii, nsamples and mlps need the same number of scales")
            if any(r <= 0 for r in self.sa_radii[k]) or any(s < 1 for s in self.sa_nsamples[k]):
                raise ValueError(f"SA level {k}: radii must be > 0 and nsamples >= 1")
            if any(len(m) < 1 or min(m) < 1 for m in self.sa_mlps[k]) or len(self.fp_mlps[k]) < 1:
                raise ValueError(f"level {k}: MLP widths must be non-empty and positive")
        if any(n < 3 for n in self.sa_npoints):
            raise ValueError("sa_npoints must be >= 3 (feature propagation interpolates from 3 points)")
        return self

    @property
    def out_channels(self) -> int:
        return self.fp_mlps[0][-1]


class PointNet2MSG(nn.Module):
    """Per-point features from a point cloud: (B, N, 3) -> (B, C_out, N).

    Translation invariant (only relative coordinates enter); N may be anything >= 3 (the
    number of centres of a level is clamped to the size of the level below).
    """

    def __init__(self, config: PointNet2Config) -> None:
        super().__init__()
        self.config = config
        kw = dict(norm=config.norm, norm_groups=config.norm_groups)
        self.sa = nn.ModuleList()
        skip_channels = [0]
        cin = 0
        for k in range(len(config.sa_npoints)):
            level = SetAbstractionMSG(
                config.sa_npoints[k],
                config.sa_radii[k],
                config.sa_nsamples[k],
                config.sa_mlps[k],
                cin,
                fps_start=config.fps_start,
                **kw,
            )
            self.sa.append(level)
            cin = level.out_channels
            skip_channels.append(cin)
        self.fp = nn.ModuleList()
        levels = len(config.sa_npoints)
        for k in range(levels):
            deeper = config.fp_mlps[k + 1][-1] if k + 1 < levels else skip_channels[-1]
            self.fp.append(
                FeaturePropagation([deeper + skip_channels[k], *config.fp_mlps[k]], **kw)
            )
        self.out_channels = config.out_channels

    def forward(self, xyz: Tensor) -> Tensor:
        check_points("xyz", xyz, min_points=3)
        xyzs, feats = [xyz], [None]
        for level in self.sa:
            new_xyz, new_feats = level(xyzs[-1], feats[-1])
            xyzs.append(new_xyz)
            feats.append(new_feats)
        h = feats[-1]
        for k in reversed(range(len(self.fp))):
            h = self.fp[k](xyzs[k], xyzs[k + 1], feats[k], h)
        return h
