"""Registration input: clouds of any sizes -> one stacked batch, normalised sources and the
neighbourhood pyramid (docs/networks.md, Registration).

One convention at the boundary, PyTorch3D's: clouds (B, N, 3) padded, with ``lengths`` (B,)
int64 (None: every cloud has all N points, a dense batch). :func:`pad_clouds` builds it from a
list of (Ni, 3). Inside the package clouds are stacked (sum Ni, 3) + lengths, the layout of
:class:`~drpose.models.neighborhood.Pyramid`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from ..neighborhood import Pyramid, build_pyramid, concat_pyramids, segment_ids
from .config import RegistrationConfig

__all__ = ["RegistrationBatch", "pad_clouds", "check_lengths", "unpad_clouds", "pad_stacked", "normalise_source",
           "prepare_registration_batch", "target_pyramid"]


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


_CONVENTION = (
    "clouds of different sizes are passed padded, (B, N, 3) with lengths (B,) int64 as PyTorch3D takes "
    "them (lengths None: all N points real); pad_clouds(list of (Ni, 3)) -> (padded, lengths) builds that form"
)


def pad_clouds(clouds: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    """Clouds of different sizes -> the padded + lengths batch the registration API takes.

    Args:
        clouds: B >= 1 tensors (Ni, C), one dtype and device (C = 3 for points and NOCS).

    Returns:
        (B, max Ni, C) zero-padded (differentiable in the clouds) and (B,) int64 lengths,
        on the clouds' device.
    """
    if isinstance(clouds, Tensor) or not isinstance(clouds, Sequence) or not clouds:
        raise TypeError(f"pad_clouds takes a non-empty list of (Ni, C) tensors, got {type(clouds).__name__}")
    if not all(isinstance(c, Tensor) and c.dim() == 2 for c in clouds):
        raise ValueError("pad_clouds: every cloud must be an (Ni, C) tensor, got "
                         f"{[tuple(c.shape) if isinstance(c, Tensor) else type(c).__name__ for c in clouds]}")
    first = clouds[0]
    odd = [i for i, c in enumerate(clouds)
           if c.shape[1] != first.shape[1] or c.dtype != first.dtype or c.device != first.device]
    if odd:
        raise ValueError(f"pad_clouds: clouds {odd} differ from cloud 0 ({first.shape[1]} channels, {first.dtype}, "
                         f"{first.device}) in channels, dtype or device")
    lengths = torch.tensor([c.shape[0] for c in clouds], dtype=torch.long, device=first.device)
    return torch.nn.utils.rnn.pad_sequence(list(clouds), batch_first=True), lengths


def check_lengths(lengths: Tensor | None, b: int, n: int, device: torch.device, name: str) -> Tensor:
    """(B,) points per padded cloud, checked: integer, on ``device``, 1 <= lengths <= N.

    ``lengths`` None means every cloud has all N points. Returns (B,) int64.
    """
    if lengths is None:
        return torch.full((b,), n, dtype=torch.long, device=device)
    if not isinstance(lengths, Tensor):
        raise TypeError(f"{name} must be a (B,) integer tensor or None, got {type(lengths).__name__}")
    if lengths.dtype.is_floating_point or lengths.dtype.is_complex or lengths.dtype == torch.bool:
        raise TypeError(f"{name} must be an integer tensor (int64), got {lengths.dtype}")
    if lengths.device != device:
        raise ValueError(f"{name} is on {lengths.device} but its clouds on {device}")
    if lengths.shape != (b,):
        raise ValueError(f"{name} must be ({b},), one length per cloud, got {tuple(lengths.shape)}")
    lengths = lengths.long()
    if bool((lengths < 1).any()) or bool((lengths > n).any()):
        raise ValueError(f"{name} {lengths.tolist()} must lie in 1..{n} for a padded (B={b}, N={n}) batch")
    return lengths


def unpad_clouds(x: Tensor, lengths: Tensor | None, name: str, lengths_name: str = "lengths") -> tuple[Tensor, Tensor]:
    """Padded clouds -> the package's stacked layout (the :class:`~drpose.models.neighborhood.Pyramid`'s).

    Args:
        x: (B, N, 3) float clouds; rows past each cloud's length are padding, never read.
        lengths: (B,) integer points per cloud, or None (every cloud has N points).
        name, lengths_name: argument names for the error messages.

    Returns:
        (sum Ni, 3) stacked real rows in cloud order, and (B,) int64 lengths.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a tensor, got a {type(x).__name__}: {_CONVENTION}")
    if x.dim() != 3:
        raise ValueError(f"{name} must be (B, N, 3), got {tuple(x.shape)} (stacked or single clouds are not "
                         f"accepted): {_CONVENTION}")
    b, n, c = x.shape
    if c != 3 or not x.is_floating_point():
        raise ValueError(f"{name} must hold float xyz points (last dim 3), got {x.dtype} {tuple(x.shape)}")
    lengths = check_lengths(lengths, b, n, x.device, lengths_name)
    if int(lengths.sum()) == b * n:
        pts = x.reshape(b * n, c)
    else:  # index_select: its backward sums in a fixed order (a differentiable target)
        keep = (torch.arange(n, device=x.device) < lengths[:, None]).flatten().nonzero().flatten()
        pts = x.reshape(b * n, c).index_select(0, keep)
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
    source: Tensor,
    target: Tensor,
    config: RegistrationConfig,
    *,
    source_lengths: Tensor | None = None,
    target_lengths: Tensor | None = None,
    target_pyramid: Pyramid | None = None,
) -> RegistrationBatch:
    """Stack, normalise and build the neighbourhood pyramid (runs on the points' device).

    Args:
        source: (B, N, 3) observed points per instance, metres, camera frame; padded past
            ``source_lengths`` (the rows there are never read). Each Ni >= config.min_source_points.
        target: (B, M, 3) deformed prior per instance, NOCS units, padded past ``target_lengths``
            (e.g. a dense (B, 1024, 3)).
        config: network config (radii, grids, neighbours, normalisation).
        source_lengths, target_lengths: (B,) int64 points per cloud, on the clouds' device;
            None: all N (M) points are real. Lists of (Ni, 3): :func:`pad_clouds`.
        target_pyramid: the targets' own pyramid (:func:`target_pyramid` of these very
            targets, e.g. built once per cached training target): only the sources' is built,
            and the two are stacked (:func:`~drpose.models.neighborhood.concat_pyramids`,
            the same pyramid bit for bit). Its points must equal the target rows.

    Returns:
        :class:`RegistrationBatch`.
    """
    src, sl = unpad_clouds(source, source_lengths, "source", "source_lengths")
    tgt, tl = unpad_clouds(target, target_lengths, "target", "target_lengths")
    if sl.numel() != tl.numel():
        raise ValueError(f"{sl.numel()} source clouds but {tl.numel()} target clouds")
    if src.device != tgt.device:
        raise ValueError(f"source on {src.device} but target on {tgt.device}")
    small = (sl < config.min_source_points).nonzero().flatten().tolist()
    if small:
        raise ValueError(
            f"source clouds {small} have fewer than {config.min_source_points} points ({sl[small].tolist()})"
        )
    src = src.detach()
    target_raw = tgt.to(src.dtype) if tgt.requires_grad else None  # a differentiable prior (joint training)
    tgt = tgt.detach().to(src.dtype)
    center, scale = normalise_source(src, sl, config.source_normalization)
    seg = segment_ids(sl)
    src_n = (src - center[seg]) / scale[seg, None]
    opts = dict(radii=config.radii, grids=config.grids, max_neighbors=config.max_neighbors,
                upsample_from=config.coarse_layer)
    if target_pyramid is None:
        pyr = build_pyramid(torch.cat([src_n, tgt], 0), torch.cat([sl, tl]), **opts)
    else:
        _check_target_pyramid(target_pyramid, tgt, tl, config)
        pyr = concat_pyramids([build_pyramid(src_n, sl, **opts), target_pyramid])
    return RegistrationBatch(pyr, src, sl, tl, center, scale, config.coarse_layer, target_raw)


def target_pyramid(target: Tensor, config: RegistrationConfig, *, target_lengths: Tensor | None = None) -> Pyramid:
    """The neighbourhood pyramid of target clouds alone, as :func:`prepare_registration_batch`
    builds it for them: (B, M, 3) deformed priors (NOCS, padded past ``target_lengths``) ->
    a :class:`~drpose.models.neighborhood.Pyramid` of B clouds, to pass as its ``target_pyramid``."""
    tgt, tl = unpad_clouds(target, target_lengths, "target", "target_lengths")
    return build_pyramid(tgt.detach(), tl, radii=config.radii, grids=config.grids,
                         max_neighbors=config.max_neighbors, upsample_from=config.coarse_layer)


def _check_target_pyramid(pyr: Pyramid, tgt: Tensor, tl: Tensor, config: RegistrationConfig) -> None:
    """A given target pyramid must be of these targets (a stale cache is an error, not wrong neighbours)."""
    if not isinstance(pyr, Pyramid):
        raise TypeError(f"target_pyramid must be a Pyramid (target_pyramid()), got {type(pyr).__name__}")
    if (pyr.num_layers, pyr.radii, pyr.grids) != (len(config.radii), list(config.radii), list(config.grids)) or \
            [u is not None for u in pyr.upsamples] != [L >= config.coarse_layer for L in range(len(config.grids))]:
        raise ValueError(f"target_pyramid was built with radii {pyr.radii} and grids {pyr.grids}, the network's are "
                         f"{list(config.radii)} and {list(config.grids)} (coarse layer {config.coarse_layer})")
    if pyr.points[0].device != tgt.device or not torch.equal(pyr.lengths[0], tl) or \
            not torch.equal(pyr.points[0], tgt):
        raise ValueError(f"target_pyramid is not of these targets (clouds {pyr.lengths[0].tolist()} against "
                         f"{tl.tolist()}, or other points, dtype or device: {pyr.points[0].dtype} "
                         f"{pyr.points[0].device} against {tgt.dtype} {tgt.device})")
