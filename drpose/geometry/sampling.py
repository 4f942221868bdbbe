"""Point sampling: farthest point sampling, index gathers, voxel-grid subsampling.

Pure PyTorch replacements of the CUDA/C++ ops used by PoinTr, SGPA's pointnet2 and
KPConv (semantics in docs/networks.md, Registration). Tensors follow the input's device
and dtype.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["farthest_point_sample", "gather_points", "grid_subsample"]

# pointnet2_ops ignores points this close to the origin (zero padding) when skip_small_norm is on.
_SMALL_NORM2 = 1e-3
_FPS_INIT = 1e10


def _require_float(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")


def farthest_point_sample(
    points: Tensor, n: int, *, skip_small_norm: bool = False, start: int = 0
) -> Tensor:
    """Iterative farthest point sampling.

    Args:
        points: (B, N, D) coordinates (D is usually 3).
        n: number of samples, 1 <= n <= N.
        skip_small_norm: PoinTr's ``pointnet2_ops`` rule: points with ||p||^2 <= 1e-3 never
            have their distance updated and are never picked (the start point is still
            returned first). SGPA's variant is ``skip_small_norm=False``.
        start: index of the first sample (0 in both reference implementations).

    Returns:
        (B, n) long indices into N. The running minimum squared distance starts at 1e10 and
        each step picks its argmax (first index on ties). If every remaining candidate is
        skipped, index 0 is returned for the remaining steps (as the CUDA kernel does).
    """
    _require_float("points", points)
    if points.dim() != 3:
        raise ValueError(f"points must be (B, N, D), got shape {tuple(points.shape)}")
    b, num, _ = points.shape
    if not isinstance(n, int) or isinstance(n, bool):
        raise TypeError(f"n must be an int, got {type(n).__name__}")
    if n < 1 or n > num:
        raise ValueError(f"n must be in [1, N={num}], got {n}")
    if not 0 <= start < num:
        raise ValueError(f"start must be in [0, N={num}), got {start}")

    # Half precision would overflow the 1e10 initial distance; use at least float32.
    pts = points.detach()
    if pts.element_size() < 4:
        pts = pts.float()
    idx = torch.empty(b, n, dtype=torch.long, device=points.device)
    dist = torch.full((b, num), _FPS_INIT, dtype=pts.dtype, device=pts.device)
    if skip_small_norm:
        valid = pts.square().sum(-1) > _SMALL_NORM2
        # -1 is below every real distance, so skipped points are never the argmax.
        dist = torch.where(valid, dist, torch.full_like(dist, -1.0))
    else:
        valid = None
    # (B, D, N) layout: reducing over a middle dim of size D is ~10x faster than over a
    # trailing dim of size 3 on CPU.
    pts_t = pts.transpose(1, 2).contiguous()
    d_dim = pts_t.shape[1]
    cur = torch.full((b,), start, dtype=torch.long, device=points.device)
    for j in range(n):
        idx[:, j] = cur
        if j == n - 1:
            break
        last = pts_t.gather(2, cur.view(b, 1, 1).expand(b, d_dim, 1))  # (B, D, 1)
        d = (pts_t - last).square_().sum(1)
        upd = torch.minimum(dist, d)
        dist = upd if valid is None else torch.where(valid, upd, dist)
        cur = dist.argmax(dim=1)
    return idx


def gather_points(points: Tensor, idx: Tensor, *, validate: bool = True) -> Tensor:
    """Batched index gather.

    Args:
        points: (B, N, C).
        idx: (B, ...) long indices into N.
        validate: check 0 <= idx < N (one host sync); pass False inside hot loops.

    Returns:
        (B, ..., C) with ``out[b, ...] = points[b, idx[b, ...]]``. Differentiable in points.
    """
    if points.dim() != 3:
        raise ValueError(f"points must be (B, N, C), got shape {tuple(points.shape)}")
    if idx.dtype not in (torch.long, torch.int32):
        raise ValueError(f"idx must be an integer (long) tensor, got dtype {idx.dtype}")
    if idx.dim() < 1 or idx.shape[0] != points.shape[0]:
        raise ValueError(
            f"idx must be (B, ...) with B={points.shape[0]}, got shape {tuple(idx.shape)}"
        )
    if validate and idx.numel() > 0:
        lo, hi = int(idx.min()), int(idx.max())
        if lo < 0 or hi >= points.shape[1]:
            raise ValueError(f"idx out of range [0, {points.shape[1]}): min {lo}, max {hi}")
    b, n, c = points.shape
    # index_select on the flattened batch, not advanced indexing: the backward of points[b, idx]
    # (index_put_ with accumulate) sums in a thread-dependent order on CPU, so training with
    # more than one thread would not be reproducible run to run; index_select's is (and faster).
    offset = (torch.arange(b, device=points.device) * n).view(b, *([1] * (idx.dim() - 1)))
    flat = (idx.long() + offset).reshape(-1)
    return points.reshape(b * n, c).index_select(0, flat).view(*idx.shape, c)


def grid_subsample(
    points: Tensor, lengths: Tensor, voxel: float, *, return_index: bool = False
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """KPConv grid subsampling of a stacked batch: one barycentre per occupied voxel.

    Args:
        points: (N, 3) clouds concatenated along dim 0.
        lengths: (B,) long sizes of the clouds, summing to N (zeros allowed).
        voxel: voxel edge length > 0.
        return_index: also return each input point's output row, so other per-point
            values can be averaged over the same voxels (``index_add_`` / counts).

    Returns:
        sub_points: (N', 3) barycentres, stacked per cloud in cloud order
            (differentiable in points).
        sub_lengths: (B,) long number of occupied voxels per cloud.
        index: (N,) long in [0, N'), only if ``return_index``.

    The grid origin of each cloud is floor(min / voxel) * voxel (per axis); a point falls in
    voxel floor((p - origin) / voxel). Within a cloud, voxels are ordered by KPConv's linear
    index i + nx*(j + ny*k) (x fastest), which makes the output deterministic.
    """
    _require_float("points", points)
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {tuple(points.shape)}")
    lengths = _check_lengths("lengths", lengths, points.shape[0], points.device)
    if not (math.isfinite(voxel) and voxel > 0.0):
        raise ValueError(f"voxel must be a finite positive number, got {voxel}")
    if not torch.isfinite(points).all():
        raise ValueError("points contain NaN or inf")
    b = lengths.shape[0]
    dev = points.device
    if points.shape[0] == 0:
        empty = (points.new_zeros(0, 3), torch.zeros(b, dtype=torch.long, device=dev))
        return (*empty, torch.zeros(0, dtype=torch.long, device=dev)) if return_index else empty

    cloud = torch.repeat_interleave(torch.arange(b, device=dev), lengths)  # (N,)
    pts = points.detach()
    cmin = torch.full((b, 3), float("inf"), dtype=pts.dtype, device=dev)
    cmin = cmin.scatter_reduce(0, cloud[:, None].expand(-1, 3), pts, "amin", include_self=True)
    origin = torch.floor(cmin / voxel) * voxel
    ijk = torch.floor((pts - origin[cloud]) / voxel).long()  # (N, 3), >= 0
    # Sorting rows (cloud, k, j, i) lexicographically equals sorting by the linear index, and
    # so does sorting one int64 key with those digits (torch.unique over rows, dim=0, compares
    # row by row and cost a quarter of a registration training step).
    extent = ijk.max(0).values + 1  # (3,) voxels per axis, >= 1
    if float(b) * float(extent.prod()) >= 2.0**62:
        raise ValueError(f"voxel {voxel} is too small for the extent of the points (grid {extent.tolist()})")
    key = ((cloud * extent[2] + ijk[:, 2]) * extent[1] + ijk[:, 1]) * extent[0] + ijk[:, 0]
    uniq_key, inverse = torch.unique(key, sorted=True, return_inverse=True)
    m = uniq_key.shape[0]
    counts = torch.zeros(m, dtype=points.dtype, device=dev).index_add_(
        0, inverse, torch.ones_like(points[:, 0])
    )
    sums = torch.zeros(m, 3, dtype=points.dtype, device=dev).index_add_(0, inverse, points)
    sub_points = sums / counts[:, None]
    sub_lengths = torch.bincount(uniq_key // (extent[2] * extent[1] * extent[0]), minlength=b)
    if return_index:
        return sub_points, sub_lengths, inverse
    return sub_points, sub_lengths


def _check_lengths(name: str, lengths: Tensor, total: int, device: torch.device) -> Tensor:
    """Validate a (B,) stacked-batch length vector; returns it as long on ``device``."""
    if not isinstance(lengths, Tensor):
        lengths = torch.as_tensor(lengths)
    if lengths.dim() != 1 or lengths.is_floating_point() or lengths.dtype == torch.bool:
        raise ValueError(f"{name} must be a (B,) integer tensor, got {lengths.dtype} {tuple(lengths.shape)}")
    lengths = lengths.to(device=device, dtype=torch.long)
    if lengths.numel() and int(lengths.min()) < 0:
        raise ValueError(f"{name} must be non-negative")
    if int(lengths.sum()) != total:
        raise ValueError(f"{name} sum to {int(lengths.sum())} but there are {total} points")
    return lengths
