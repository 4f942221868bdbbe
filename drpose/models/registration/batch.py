"""Registration input: clouds of any sizes -> one stacked batch, normalised sources and the
neighbourhood pyramid (docs/networks.md, Registration).

Clouds enter as a list of (Ni, 3), as (B, N, 3) (all N points real, or padded with
``lengths`` as PyTorch3D takes them), or stacked (sum Ni, 3) with ``lengths``; inside the
package they are stacked + lengths, the layout of :class:`~drpose.models.neighborhood.Pyramid`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from ..neighborhood import Pyramid, build_pyramid, segment_ids
from .config import RegistrationConfig

__all__ = ["RegistrationBatch", "stack_clouds", "pad_stacked", "normalise_source", "prepare_registration_batch"]


@dataclass(frozen=True)
class RegistrationBatch:
    """Network input after neighbourhood preprocessing (can be built in a data worker).

    Clouds are stacked sources first, then targets: [src_0..src_{B-1}, tgt_0..tgt_{B-1}].

    Attributes:
        pyramid: multi-scale neighbourhoods of the (normalised) sources and the targets.
        source_raw: (sum Ns, 3) raw metric source points, stacked.
        source_lengths, target_lengths: (B,) long.
        source_center: (B, 3), source_scale: (B,): normalised = (raw - center) / scale.
        coarse_layer: pyramid layer of the coarse points.
        target_raw: (sum Mt, 3) the targets as given when they require grad (joint training),
            else None. The neighbourhoods never depend on it; the coarse targets in A @ P do.
    """

    pyramid: Pyramid
    source_raw: Tensor
    source_lengths: Tensor
    target_lengths: Tensor
    source_center: Tensor
    source_scale: Tensor
    coarse_layer: int
    target_raw: Tensor | None = None

    @property
    def num_instances(self) -> int:
        return int(self.source_lengths.numel())

    def to(self, device: torch.device | str) -> RegistrationBatch:
        return replace(
            self,
            pyramid=self.pyramid.to(device),
            source_raw=self.source_raw.to(device),
            source_lengths=self.source_lengths.to(device),
            target_lengths=self.target_lengths.to(device),
            source_center=self.source_center.to(device),
            source_scale=self.source_scale.to(device),
            target_raw=None if self.target_raw is None else self.target_raw.to(device),
        )


def stack_clouds(x: Tensor | Sequence[Tensor], lengths: Tensor | None, name: str) -> tuple[Tensor, Tensor]:
    """Any accepted cloud layout -> stacked points and lengths.

    Args:
        x: a list of (Ni, 3); (B, N, 3), all real with ``lengths`` None or padded with
            ``lengths``; (N, 3) one cloud; or stacked (sum Ni, 3) with ``lengths``.
        lengths: (B,) points per cloud, or None.
        name: argument name for the error messages.

    Returns:
        (sum Ni, 3) float points and (B,) long lengths. Padding rows are dropped unread.
    """
    if isinstance(x, Tensor):
        if x.dim() == 3:
            b, n, _ = x.shape
            if lengths is None:
                lengths = torch.full((b,), n, dtype=torch.long, device=x.device)
                x = x.reshape(b * n, x.shape[-1])
            else:
                lengths = torch.as_tensor(lengths, device=x.device).long()
                if lengths.shape != (b,) or bool((lengths < 0).any()) or bool((lengths > n).any()):
                    raise ValueError(f"{name}: lengths {lengths.tolist()} do not fit a padded {tuple(x.shape)} tensor")
                x = x[torch.arange(n, device=x.device) < lengths[:, None]]
        elif x.dim() == 2 and lengths is None:
            lengths = torch.tensor([x.shape[0]], device=x.device)
        elif x.dim() != 2:
            raise ValueError(f"{name} must be (N, 3), (B, N, 3) or a list of (Ni, 3), got {tuple(x.shape)}")
        pts = x
    else:
        clouds = list(x)
        if not clouds or not all(isinstance(c, Tensor) and c.dim() == 2 for c in clouds):
            raise ValueError(f"{name} must be a non-empty list of (Ni, 3) tensors")
        if lengths is not None:
            raise ValueError(f"{name}: lengths must be None for a list of clouds")
        pts = torch.cat(clouds, 0)
        lengths = torch.tensor([c.shape[0] for c in clouds], device=pts.device)
    if pts.shape[-1] != 3 or not pts.is_floating_point():
        raise ValueError(f"{name} must hold float xyz points (last dim 3), got {pts.dtype} {tuple(pts.shape)}")
    lengths = torch.as_tensor(lengths, device=pts.device).long()
    if lengths.dim() != 1 or int(lengths.sum()) != pts.shape[0]:
        raise ValueError(f"{name}: lengths {lengths.tolist()} do not sum to {pts.shape[0]} points")
    if not bool(torch.isfinite(pts).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return pts, lengths


def pad_stacked(flat: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """(sum Ni, C) stacked rows, (B,) lengths -> (B, max Ni, C) zero-padded and (B, max Ni) bool mask."""
    b = lengths.numel()
    n = int(lengths.max())
    seg = segment_ids(lengths)
    offsets = torch.cumsum(lengths, 0) - lengths
    pos = torch.arange(flat.shape[0], device=flat.device) - offsets[seg]
    out = flat.new_zeros(b, n, *flat.shape[1:])
    out[seg, pos] = flat
    mask = torch.zeros(b, n, dtype=torch.bool, device=flat.device)
    mask[seg, pos] = True
    return out, mask


def normalise_source(pts: Tensor, lengths: Tensor, mode: str) -> tuple[Tensor, Tensor]:
    """Per-cloud centre and scale of stacked source clouds (``RegistrationConfig.source_normalization``).

    Args:
        pts: (sum Ni, 3) stacked points; lengths: (B,) long.
        mode: "center_scale" (mean, bounding-box diagonal), "center" (mean, 1) or "none" (0, 1).

    Returns:
        center (B, 3) and scale (B,): normalised = (pts - center) / scale.
    """
    b = lengths.numel()
    seg = segment_ids(lengths)
    if mode == "none":
        return pts.new_zeros(b, 3), pts.new_ones(b)
    center = pts.new_zeros(b, 3).index_add_(0, seg, pts) / lengths[:, None].to(pts.dtype)
    if mode == "center":
        return center, pts.new_ones(b)
    idx = seg[:, None].expand(-1, 3)
    lo = pts.new_full((b, 3), math.inf).scatter_reduce(0, idx, pts, "amin")
    hi = pts.new_full((b, 3), -math.inf).scatter_reduce(0, idx, pts, "amax")
    scale = (hi - lo).norm(dim=1)  # bounding-box diagonal of the observed points
    bad = (scale <= 1e-9).nonzero().flatten().tolist()
    if bad:
        raise ValueError(f"source clouds {bad} are degenerate (all points coincide); cannot normalise")
    return center, scale


def prepare_registration_batch(
    source: Tensor | Sequence[Tensor],
    target: Tensor | Sequence[Tensor],
    config: RegistrationConfig,
    *,
    source_lengths: Tensor | None = None,
    target_lengths: Tensor | None = None,
) -> RegistrationBatch:
    """Stack, normalise and build the neighbourhood pyramid (runs on the points' device).

    Args:
        source: observed points per instance, metres: list of (Ni, 3), (B, N, 3) (padded if
            ``source_lengths`` is given), or stacked (sum Ni, 3) with ``source_lengths``.
            Each Ni >= config.min_source_points.
        target: deformed prior per instance, NOCS units, same forms (e.g. (B, 1024, 3)).
        config: network config (radii, grids, neighbours, normalisation).
        source_lengths, target_lengths: (B,) points per cloud, or None.

    Returns:
        :class:`RegistrationBatch`.
    """
    src, sl = stack_clouds(source, source_lengths, "source")
    tgt, tl = stack_clouds(target, target_lengths, "target")
    if sl.numel() != tl.numel():
        raise ValueError(f"{sl.numel()} source clouds but {tl.numel()} target clouds")
    if src.device != tgt.device:
        raise ValueError(f"source on {src.device} but target on {tgt.device}")
    small = (sl < config.min_source_points).nonzero().flatten().tolist()
    if small:
        raise ValueError(
            f"source clouds {small} have fewer than {config.min_source_points} points ({sl[small].tolist()})"
        )
    if int(tl.min()) < 1:
        raise ValueError(f"every target cloud needs points, got lengths {tl.tolist()}")
    src = src.detach()
    target_raw = tgt.to(src.dtype) if tgt.requires_grad else None  # a differentiable prior (joint training)
    tgt = tgt.detach().to(src.dtype)
    center, scale = normalise_source(src, sl, config.source_normalization)
    seg = segment_ids(sl)
    src_n = (src - center[seg]) / scale[seg, None]
    pyr = build_pyramid(
        torch.cat([src_n, tgt], 0),
        torch.cat([sl, tl]),
        radii=config.radii,
        grids=config.grids,
        max_neighbors=config.max_neighbors,
        upsample_from=config.coarse_layer,
    )
    return RegistrationBatch(pyr, src, sl, tl, center, scale, config.coarse_layer, target_raw)
