"""The observed-point rule: one instance's depth pixels -> camera-frame points (docs/networks.md).

Training (:class:`drpose.data.InstanceDataset`) and inference (:class:`drpose.estimator.PoseEstimator`)
both call :func:`observed_points`, so the networks get at inference the point sets they were
trained on, drawn the same way (DR-Pose/SPD's rule).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from drpose.geometry import backproject

__all__ = ["ObservedPoints", "observed_points", "resample_indices"]


class ObservedPoints(NamedTuple):
    """Result of :func:`observed_points` (L = min(num_valid, cap))."""

    full: Tensor  # (L, 3) float64 metres, camera frame, kept pixels in random order
    pixels: Tensor  # (L, 2) long [row, column] of each full point
    pick: Tensor  # (n_points,) long indices into full; empty when L = 0 or n_points is None
    num_valid: int  # pixels with mask and depth > 0 (finite), before the cap


def resample_indices(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices into ``range(n)`` giving exactly ``k`` items, as DR-Pose/SPD resample.

    More than ``k``: a random subset without replacement, kept in ascending order.
    Fewer: all of them, cyclically repeated (``np.pad(..., 'wrap')``); exactly ``k``: all of
    them, in order. Only the first case draws from ``rng``. Returns (k,) int64.

    The rule for observed points (:func:`observed_points`) and for complete model points and
    prior clouds (InstanceDataset, the prior stage). ``drpose.models.shuffled_resample_indices``
    is a different helper (subset in random order, torch generators) for batching.
    """
    if n <= 0:
        raise ValueError(f"cannot resample {k} items from an empty set")
    if n > k:
        return np.sort(rng.choice(n, size=k, replace=False)).astype(np.int64)
    return np.pad(np.arange(n, dtype=np.int64), (0, k - n), mode="wrap")


def observed_points(
    depth: Tensor, mask: Tensor, K: Tensor, rng: np.random.Generator, *, cap: int, n_points: int | None
) -> ObservedPoints:
    """Observed points of one instance: valid pixels -> at most ``cap`` points -> ``n_points``.

    Valid pixels are those of ``mask`` with finite depth > 0. They are put in a random order
    and the first ``cap`` of them kept; they are back-projected
    (:func:`drpose.geometry.backproject`) to the registration set ``full``. ``pick`` resamples
    ``full`` to exactly ``n_points`` (:func:`resample_indices`), so both sets are in random
    order: ball queries that keep the first hits (docs/networks.md) see a random part of
    each ball, not its top rows.

    ``rng`` is drawn in this order: the permutation (only when num_valid > 0), then the
    resampling (only when L > n_points); callers that go on drawing (augmentation, RANSAC)
    depend on that order.

    Args:
        depth: (H, W) float64 metres.
        mask: (H, W) bool.
        K: (3, 3) intrinsics.
        rng: the caller's generator.
        cap: most points kept (the registration net's ``max_source_points``), >= 1.
        n_points: size of the resampled set; None skips the resampling.

    Returns:
        :class:`ObservedPoints` (full (L,3) float64, pixels (L,2) long, pick (n_points,) long,
        num_valid int).
    """
    if not isinstance(depth, Tensor) or depth.dtype != torch.float64:
        raise ValueError(f"depth must be a float64 tensor in metres, got {getattr(depth, 'dtype', type(depth))} "
                         "(the rule is defined in float64 so training and inference agree bit for bit)")
    full, pixels = backproject(depth, K, mask)
    num_valid = int(full.shape[0])
    if num_valid > 0:
        # Random order, not row-major: a ball query keeps the first hits in index order, so on
        # row-major points every truncated ball would be the strip of its top rows.
        keep = torch.from_numpy(rng.permutation(num_valid)[:cap])
        full, pixels = full[keep], pixels[keep]
    if full.shape[0] == 0 or n_points is None:
        pick = torch.zeros(0, dtype=torch.long)
    else:
        pick = torch.from_numpy(resample_indices(int(full.shape[0]), n_points, rng))
    return ObservedPoints(full, pixels, pick, num_valid)
