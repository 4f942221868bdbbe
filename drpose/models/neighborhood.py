"""Multi-scale neighbourhoods for KPConv over a stacked batch of point clouds.

A :class:`Pyramid` holds, per layer, the points of every cloud stacked along dim 0 (with
per-cloud lengths), the radius neighbours used by the convolutions of that layer, and
the indices that move features between layers (docs/networks.md, Registration):

============  ======================================  =================================
index          queries -> supports                     radius
============  ======================================  =================================
neighbors[L]   layer L -> layer L                      r_L
pools[L]       layer L+1 -> layer L                    r_L   (strided blocks, max-pool)
upsamples[L]   layer L -> layer L+1 (nearest only)     2 r_L (decoder, L >= upsample_from)
============  ======================================  =================================

Layer 0 is the raw input (no initial subsampling); layer L+1 holds the voxel barycentres
of layer L with voxel ``grids[L]``. Neighbour searches never cross clouds; every index
is into the stacked points of its support layer, and the shadow index (= that layer's
point count) marks an empty slot. Everything runs on the input points' device.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from drpose.geometry import grid_subsample, radius_neighbors

__all__ = [
    "Pyramid",
    "build_pyramid",
    "concat_pyramids",
    "compact_pyramid",
    "layer_radii",
    "layer_grids",
    "carry_to_layer",
    "nearest_raw_index",
    "segment_ids",
]

# Barycentre of a voxel of edge g is within g*sqrt(3)/2 of its nearest member (the mean
# squared distance to the barycentre is at most 3 (g/2)^2); radii above this bound make
# pooling and nearest-upsampling neighbourhoods never empty.
MIN_RADIUS_TO_GRID = math.sqrt(3.0) / 2.0


def layer_radii(base_radius: float, num_layers: int) -> list[float]:
    """Convolution radius of each layer: ``base_radius * 2**L``."""
    return [base_radius * 2.0**L for L in range(num_layers)]


def layer_grids(base_grid: float, num_layers: int) -> list[float]:
    """Voxel edge subsampling layer L into L+1: ``base_grid * 2**L`` (num_layers-1 values)."""
    return [base_grid * 2.0**L for L in range(num_layers - 1)]


def segment_ids(lengths: Tensor) -> Tensor:
    """(B,) lengths -> (sum,) long id of the segment each stacked row belongs to."""
    return torch.repeat_interleave(torch.arange(lengths.numel(), device=lengths.device), lengths)


@dataclass(frozen=True)
class Pyramid:
    """Stacked multi-scale point sets and their neighbour indices (see module docstring).

    Attributes:
        points: per layer (N_L, 3).
        lengths: per layer (C,) long points per cloud (C clouds, the same at every layer).
        clouds: per layer (N_L,) long cloud id of each point.
        neighbors: per layer (N_L, H) long into ``points[L]``, shadow ``N_L``.
        pools: per layer but the last, (N_{L+1}, H) long into ``points[L]``, shadow ``N_L``.
        upsamples: per layer but the last, (N_L, 1) long into ``points[L+1]`` (nearest
            point), or None for layers below ``upsample_from``.
        radii: convolution radius per layer; grids: voxel per layer transition.
    """

    points: list[Tensor]
    lengths: list[Tensor]
    clouds: list[Tensor]
    neighbors: list[Tensor]
    pools: list[Tensor]
    upsamples: list[Tensor | None]
    radii: list[float] = field(default_factory=list)
    grids: list[float] = field(default_factory=list)

    @property
    def num_layers(self) -> int:
        return len(self.points)

    @property
    def num_clouds(self) -> int:
        return int(self.lengths[0].numel())

    def to(self, device: torch.device | str) -> Pyramid:
        """Copy of the pyramid with every tensor on ``device``."""

        def mv(xs):
            return [None if x is None else x.to(device) for x in xs]

        return replace(
            self,
            points=mv(self.points),
            lengths=mv(self.lengths),
            clouds=mv(self.clouds),
            neighbors=mv(self.neighbors),
            pools=mv(self.pools),
            upsamples=mv(self.upsamples),
        )


def build_pyramid(
    points: Tensor,
    lengths: Tensor,
    *,
    radii: Sequence[float],
    grids: Sequence[float],
    max_neighbors: int,
    upsample_from: int = 0,
) -> Pyramid:
    """Grid-subsample a stacked batch layer by layer and collect the neighbour indices.

    Args:
        points: (N, 3) clouds stacked along dim 0 (no gradient is kept).
        lengths: (C,) long points per cloud, all > 0, summing to N.
        radii: convolution radius of each layer (its length sets the number of layers).
        grids: voxel edge for each layer transition, ``len(radii) - 1`` values.
        max_neighbors: neighbours kept per query for convolutions and pooling.
        upsample_from: build nearest-upsampling indices only for layers >= this one
            (the decoder of a coarse-level KPFCN needs none below its output layer).

    Returns:
        The :class:`Pyramid`.
    """
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if len(radii) < 1 or len(grids) != len(radii) - 1:
        raise ValueError(f"need len(grids) == len(radii) - 1, got {len(grids)} grids, {len(radii)} radii")
    for L, g in enumerate(grids):
        if not radii[L] > MIN_RADIUS_TO_GRID * g:
            raise ValueError(
                f"radius {radii[L]} of layer {L} must exceed sqrt(3)/2 * grid {g} so pooling "
                "and upsampling neighbourhoods are never empty"
            )
    lengths = torch.as_tensor(lengths, device=points.device).long()
    if lengths.dim() != 1 or int(lengths.sum()) != points.shape[0]:
        raise ValueError(f"lengths must be (C,) summing to {points.shape[0]}, got {lengths.tolist()}")
    if lengths.numel() == 0 or int(lengths.min()) < 1:
        raise ValueError(f"every cloud needs at least one point, got lengths {lengths.tolist()}")

    pts = [points.detach()]
    lens = [lengths]
    for g in grids:
        p, n = grid_subsample(pts[-1], lens[-1], g)
        pts.append(p)
        lens.append(n)

    neighbors, pools, upsamples = [], [], []
    for L, (p, n) in enumerate(zip(pts, lens)):
        neighbors.append(radius_neighbors(p, p, n, n, radii[L], max_neighbors))
        if L + 1 < len(pts):
            pools.append(radius_neighbors(pts[L + 1], p, lens[L + 1], n, radii[L], max_neighbors))
            up = None
            if L >= upsample_from:
                up = radius_neighbors(p, pts[L + 1], n, lens[L + 1], 2.0 * radii[L], 1)
            upsamples.append(up)
    return Pyramid(
        points=pts,
        lengths=lens,
        clouds=[segment_ids(n) for n in lens],
        neighbors=neighbors,
        pools=pools,
        upsamples=upsamples,
        radii=list(radii),
        grids=list(grids),
    )


def concat_pyramids(parts: Sequence[Pyramid]) -> Pyramid:
    """The pyramid of the clouds of ``parts`` stacked in that order (within a part, in its order).

    Per layer the rows are concatenated, every index moves by the rows of its support layer
    in the parts before its own, and each part's shadow index becomes the stacked layer's.
    Grid subsampling has a per-cloud origin and no search crosses clouds, so this equals
    :func:`build_pyramid` of the stacked clouds, bit for bit: a cloud's pyramid can be built
    once and reused in any batch (the registration's cached targets, docs/networks.md).

    Args:
        parts: pyramids with the same radii, grids and layers with upsampling indices; their
            indices may have any integer dtype (:func:`compact_pyramid`).

    Returns:
        The stacked :class:`Pyramid`, indices int64.
    """
    if not parts:
        raise ValueError("concat_pyramids needs at least one pyramid")
    first = parts[0]
    layout = [u is None for u in first.upsamples]
    for i, p in enumerate(parts[1:], 1):
        if (p.num_layers, p.radii, p.grids, [u is None for u in p.upsamples]) != \
                (first.num_layers, first.radii, first.grids, layout):
            raise ValueError(f"pyramid {i} has other layers, radii, grids or upsampling than pyramid 0 "
                             f"({p.num_layers} layers, radii {p.radii}, grids {p.grids} against "
                             f"{first.num_layers}, {first.radii}, {first.grids})")
    sizes = [[p.points[L].shape[0] for p in parts] for L in range(first.num_layers)]
    totals = [sum(s) for s in sizes]
    starts = [[sum(s[:i]) for i in range(len(s))] for s in sizes]

    def shifted(indices: list[Tensor], layer: int) -> Tensor:
        """Indices of each part into its support layer ``layer`` -> into the stacked layer."""
        return torch.cat([torch.where(idx >= sizes[layer][i], totals[layer], idx.long() + starts[layer][i])
                          for i, idx in enumerate(indices)])

    lengths = [torch.cat([p.lengths[L] for p in parts]) for L in range(first.num_layers)]
    return replace(
        first,
        points=[torch.cat([p.points[L] for p in parts]) for L in range(first.num_layers)],
        lengths=lengths,
        clouds=[segment_ids(n) for n in lengths],
        neighbors=[shifted([p.neighbors[L] for p in parts], L) for L in range(first.num_layers)],
        pools=[shifted([p.pools[L] for p in parts], L) for L in range(first.num_layers - 1)],
        upsamples=[None if none else shifted([p.upsamples[L] for p in parts], L + 1)
                   for L, none in enumerate(layout)],
    )


def compact_pyramid(pyramid: Pyramid) -> Pyramid:
    """The pyramid with each index tensor in the smallest of int16 / int32 / int64 that holds
    its layer's shadow index, for keeping many small pyramids (a cloud of 1024 points: about a
    quarter of the bytes). Only :func:`concat_pyramids` takes it back (it returns int64)."""

    def small(idx: Tensor | None, support: int) -> Tensor | None:
        if idx is None:
            return None
        dtype = torch.int16 if support <= 2**15 - 1 else torch.int32 if support <= 2**31 - 1 else torch.int64
        return idx.to(dtype)

    n = [p.shape[0] for p in pyramid.points]
    return replace(
        pyramid,
        clouds=[small(c, pyramid.num_clouds) for c in pyramid.clouds],
        neighbors=[small(x, n[L]) for L, x in enumerate(pyramid.neighbors)],
        pools=[small(x, n[L]) for L, x in enumerate(pyramid.pools)],
        upsamples=[small(x, n[L + 1]) for L, x in enumerate(pyramid.upsamples)],
    )


def carry_to_layer(pyramid: Pyramid, values: Tensor, layer: int, *, keep_grad: bool = False) -> Tensor:
    """Average per-point values of layer 0 through the same voxels as the points.

    Layer L+1 points are barycentres of the layer-L points in each voxel; this returns,
    for every layer-``layer`` point, the same nested average of ``values`` (e.g. the GT
    NOCS of the raw points becomes the GT NOCS of the coarse points). The voxel partition
    comes from :func:`drpose.geometry.grid_subsample` itself (``return_index``).

    Args:
        pyramid: the pyramid the points went through.
        values: (N_0, C) float, one row per layer-0 point.
        layer: target layer, 0 <= layer < pyramid.num_layers.
        keep_grad: let gradients flow back to ``values`` (the averages are linear in them).

    Returns:
        (N_layer, C) values at the layer's points (no gradient unless ``keep_grad``).
    """
    if not 0 <= layer < pyramid.num_layers:
        raise ValueError(f"layer must be in [0, {pyramid.num_layers}), got {layer}")
    n0 = pyramid.points[0].shape[0]
    if values.dim() != 2 or values.shape[0] != n0 or not values.is_floating_point():
        raise ValueError(f"values must be a float (N_0={n0}, C) tensor, got {tuple(values.shape)}")
    out_dtype = values.dtype
    vals = values if keep_grad else values.detach()
    for L in range(layer):
        vals = _voxel_mean(pyramid.points[L], pyramid.lengths[L], pyramid.grids[L], vals.to(pyramid.points[L].dtype))
        if vals.shape[0] != pyramid.points[L + 1].shape[0]:
            raise RuntimeError("grid_subsample output differs from the pyramid's layer")
    return vals.to(out_dtype)


def _voxel_mean(points: Tensor, lengths: Tensor, voxel: float, values: Tensor) -> Tensor:
    """(N, 3), (B,), voxel, (N, K) -> (N', K): per-voxel means of ``values``."""
    sub, _, index = grid_subsample(points.detach(), lengths, voxel, return_index=True)
    sums = values.new_zeros(sub.shape[0], values.shape[1]).index_add_(0, index, values)
    counts = values.new_zeros(sub.shape[0]).index_add_(0, index, values.new_ones(index.shape[0]))
    return sums / counts.clamp_min(1)[:, None]


def nearest_raw_index(pyramid: Pyramid, layer: int) -> Tensor:
    """Raw (layer-0) point tied to each point of ``layer`` by nearest-neighbour hops.

    Each hop takes the first (nearest) column of the pooling index, layer L -> L-1, as
    the reference does to pair coarse points with observed points (docs/networks.md, Registration).

    Returns:
        (N_layer,) long into ``pyramid.points[0]``.
    """
    if not 0 <= layer < pyramid.num_layers:
        raise ValueError(f"layer must be in [0, {pyramid.num_layers}), got {layer}")
    idx = torch.arange(pyramid.points[layer].shape[0], device=pyramid.points[layer].device)
    for L in range(layer - 1, -1, -1):
        idx = pyramid.pools[L][idx, 0]
        if bool((idx >= pyramid.points[L].shape[0]).any()):
            raise RuntimeError(f"a layer-{L + 1} point has no layer-{L} neighbour (radius too small)")
    return idx
