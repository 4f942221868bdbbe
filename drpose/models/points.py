"""Point-set preparation for the networks: fixed-size resampling and completion normalisation."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .common import check_points

__all__ = [
    "shuffled_resample_indices",
    "resample_points",
    "normalize_points",
    "apply_normalization",
    "denormalize_points",
]


def shuffled_resample_indices(
    num: int, n: int, generator: torch.Generator | np.random.Generator
) -> Tensor:
    """Indices that bring a set of ``num`` points to exactly ``n``, for batching (:func:`resample_points`).

    ``num >= n``: ``n`` distinct indices drawn at random (without replacement), in random order.
    ``num < n``: cyclic "wrap" padding, 0, 1, ..., num-1, 0, 1, ... (numpy ``pad(..., 'wrap')``).

    Not the observed-point rule: :func:`drpose.data.observed.resample_indices` (training data and
    inference) keeps its subset in ascending order, takes only numpy generators and draws nothing
    when ``num == n``. This one also takes a ``torch.Generator`` (a permutation on its device).

    Args:
        num: size of the input set, >= 1.
        n: wanted size, >= 1.
        generator: a ``torch.Generator`` or ``np.random.Generator`` (only used when num > n).

    Returns:
        (n,) long tensor on the CPU.
    """
    if num < 1:
        raise ValueError(f"cannot resample an empty point set to {n} points")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if num < n:
        return torch.arange(n) % num
    if isinstance(generator, np.random.Generator):
        return torch.from_numpy(generator.permutation(num)[:n].astype(np.int64))
    if isinstance(generator, torch.Generator):
        return torch.randperm(num, generator=generator, device=generator.device)[:n].cpu()
    raise TypeError(
        f"generator must be a torch.Generator or np.random.Generator, got {type(generator).__name__}"
    )


def resample_points(
    points: Tensor, n: int, generator: torch.Generator | np.random.Generator
) -> Tensor:
    """Resample an (N, 3) point set to (n, 3): random subset if N >= n, wrap padding otherwise.

    Used to batch instances with different point counts; see :func:`shuffled_resample_indices`.
    """
    check_points("points", points, batched=False)
    idx = shuffled_resample_indices(points.shape[0], n, generator).to(points.device)
    return points[idx]


def normalize_points(points: Tensor, eps: float = 1e-12) -> tuple[Tensor, Tensor, Tensor]:
    """Completion normalisation: centre at the centroid, divide by the bounding-sphere diameter.

    Args:
        points: (B, N, 3).
        eps: lower bound for the diameter (a cloud of identical points maps to zeros and
            still round-trips exactly through :func:`denormalize_points`).

    Returns:
        p_hat: (B, N, 3) = (p - c) / D, inside the ball of radius 0.5.
        c: (B, 3) centroid.
        D: (B,) diameter 2 * max_i ||p_i - c||.
    """
    check_points("points", points)
    c = points.mean(dim=1)
    d = 2.0 * (points - c[:, None]).norm(dim=-1).amax(dim=1)
    d = d.clamp_min(eps)
    return (points - c[:, None]) / d[:, None, None], c, d


def apply_normalization(points: Tensor, c: Tensor, d: Tensor) -> Tensor:
    """Map (B, M, 3) points (e.g. the complete ground truth) with an existing (c (B,3), D (B,))."""
    _check_cd(points, c, d)
    return (points - c[:, None]) / d[:, None, None]


def denormalize_points(p_hat: Tensor, c: Tensor, d: Tensor) -> Tensor:
    """Inverse of :func:`normalize_points`: (B, M, 3) -> p_hat * D + c."""
    _check_cd(p_hat, c, d)
    return p_hat * d[:, None, None] + c[:, None]


def _check_cd(points: Tensor, c: Tensor, d: Tensor) -> None:
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, M, 3), got {tuple(points.shape)}")
    b = points.shape[0]
    if c.shape != (b, 3) or d.shape != (b,):
        raise ValueError(
            f"expected c (B={b}, 3) and D (B={b},), got {tuple(c.shape)} and {tuple(d.shape)}"
        )
