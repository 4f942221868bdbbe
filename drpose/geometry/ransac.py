"""RANSAC around Umeyama (NOCS ``estimateSimilarityTransform`` semantics), vectorised.

All ``max_iters`` hypotheses are fitted and scored in batched calls; the sequential
early-stopping rule is then replayed on the per-hypothesis inlier counts, so the result is
the one the sequential loop would return for the same random samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .transforms import similarity_matrix
from .umeyama import umeyama, umeyama_is_degenerate

__all__ = ["RansacResult", "ransac_umeyama", "ransac_umeyama_batch", "ransac_stop_index"]

# Elements of one block of hypothesis residuals (bounds temporary memory).
_CHUNK_ELEMS = 1 << 22


@dataclass
class RansacResult:
    """Outcome of :func:`ransac_umeyama`. Callers must check ``success``.

    Attributes:
        scale: () tensor; R: (3, 3); t: (3,) such that dst ~= scale R src + t.
            NaN-filled when ``success`` is False (never a stand-in identity).
        inliers: (N,) bool, inliers of the best hypothesis (the set that was refitted);
            all False if no hypothesis had an inlier.
        inlier_ratio: best hypothesis' inlier count / N.
        iterations: hypotheses the sequential loop would have evaluated (<= max_iters).
        success: best ratio >= min_inlier_ratio and the refit was not degenerate.
        best_iteration: index of the best hypothesis (-1 if none had an inlier).
    """

    scale: Tensor
    R: Tensor
    t: Tensor
    inliers: Tensor
    inlier_ratio: float
    iterations: int
    success: bool
    best_iteration: int = -1

    def matrix(self) -> Tensor:
        """(4, 4) [[sR, t], [0, 1]] (NaN when not successful)."""
        return similarity_matrix(self.scale, self.R, self.t)


def ransac_stop_index(
    counts: Sequence[int], n_points: int, confidence: float, sample_size: int = 5
) -> tuple[int, int]:
    """Replay NOCS' sequential loop on per-hypothesis inlier counts.

    The best hypothesis is updated on a strictly larger count; after iteration i (0-based)
    the loop stops when 1 - (1 - best_ratio^sample_size)^i > confidence.

    Returns:
        (last, best): index of the last evaluated hypothesis and of the best one (-1 if
        every count is 0).
    """
    best_count, best = 0, -1
    last = len(counts) - 1
    for i, c in enumerate(counts):
        if c > best_count:
            best_count, best = c, i
        ratio = best_count / n_points
        if 1.0 - (1.0 - ratio**sample_size) ** i > confidence:
            last = i
            break
    return last, best


def _check_inputs(src: Tensor, dst: Tensor) -> None:
    for name, x in (("src", src), ("dst", dst)):
        if not isinstance(x, Tensor) or not x.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor")
        if x.dim() != 2 or x.shape[1] != 3:
            raise ValueError(f"{name} must be (N, 3), got {tuple(x.shape)}")
    if src.shape != dst.shape:
        raise ValueError(f"src {tuple(src.shape)} and dst {tuple(dst.shape)} must have the same shape")
    if src.dtype != dst.dtype or src.device != dst.device:
        raise ValueError(f"src ({src.dtype}, {src.device}) and dst ({dst.dtype}, {dst.device}) differ")
    if src.shape[0] < 1:
        raise ValueError("ransac_umeyama needs at least one correspondence")
    if not (bool(torch.isfinite(src).all()) and bool(torch.isfinite(dst).all())):
        raise ValueError("src/dst contain NaN or inf")


def ransac_umeyama(
    src: Tensor,
    dst: Tensor,
    *,
    max_iters: int = 128,
    threshold_ratio: float = 0.1,
    confidence: float = 0.99,
    min_inlier_ratio: float = 0.1,
    generator: torch.Generator | None = None,
    sample_size: int = 5,
) -> RansacResult:
    """Robust similarity dst ~= s R src + t from putative correspondences.

    NOCS algorithm: tau = threshold_ratio * diameter(src), diameter = 2 max ||src - mean||;
    each hypothesis is the Umeyama fit of ``sample_size`` correspondences drawn with
    replacement; a point is an inlier when ||dst - (s R src + t)|| < s * tau; the best inlier
    ratio is kept with the sequential early stop (see :func:`ransac_stop_index`); if the best
    ratio is below ``min_inlier_ratio`` the fit fails, otherwise Umeyama is refitted on the
    best inlier set. Hypotheses from a degenerate sample (one distinct point) score 0.

    Args:
        src: (N, 3) source points (e.g. predicted NOCS coordinates).
        dst: (N, 3) target points (e.g. observed camera-frame points).
        max_iters: number of hypotheses (NOCS: 128).
        threshold_ratio: inlier threshold as a fraction of the source diameter.
        confidence: early-stopping confidence.
        min_inlier_ratio: below this best ratio ``success`` is False.
        generator: torch.Generator for the samples, drawn as one
            ``randint(N, (max_iters, sample_size))`` on the generator's device. None uses a
            fresh generator seeded with 0, so results are reproducible.
        sample_size: correspondences per hypothesis (NOCS: 5).

    Returns:
        :class:`RansacResult` (tensors on src's device and dtype).
    """
    _check_inputs(src, dst)
    if max_iters < 1 or sample_size < 1:
        raise ValueError(f"max_iters and sample_size must be >= 1, got {max_iters}, {sample_size}")
    if not (math.isfinite(threshold_ratio) and threshold_ratio > 0):
        raise ValueError(f"threshold_ratio must be positive, got {threshold_ratio}")
    if not 0.0 <= confidence < 1.0:
        raise ValueError(f"confidence must be in [0, 1), got {confidence}")
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    n = src.shape[0]
    samples = torch.randint(n, (max_iters, sample_size), generator=generator, device=generator.device)
    samples = samples.to(src.device)

    centered = src - src.mean(0)
    tau = threshold_ratio * 2.0 * centered.norm(dim=-1).max()

    hs, hd = src[samples], dst[samples]  # (I, k, 3)
    scale, R, t = umeyama(hs, hd)
    valid = ~umeyama_is_degenerate(hs)
    masks = torch.empty(max_iters, n, dtype=torch.bool, device=src.device)
    step = max(1, _CHUNK_ELEMS // (3 * n))
    for s in range(0, max_iters, step):
        sl = slice(s, s + step)
        pred = scale[sl, None, None] * (src[None] @ R[sl].transpose(1, 2)) + t[sl, None]
        res = (dst[None] - pred).norm(dim=-1)
        masks[sl] = (res < (scale[sl] * tau)[:, None]) & valid[sl, None]
    counts = masks.sum(1).tolist()
    last, best = ransac_stop_index(counts, n, confidence, sample_size)

    ratio = counts[best] / n if best >= 0 else 0.0
    # NOCS starts from "all points" as the best set; it only matters if nothing scored.
    inliers = masks[best] if best >= 0 else torch.ones(n, dtype=torch.bool, device=src.device)
    nan_result = RansacResult(
        scale=torch.full((), math.nan, dtype=src.dtype, device=src.device),
        R=torch.full((3, 3), math.nan, dtype=src.dtype, device=src.device),
        t=torch.full((3,), math.nan, dtype=src.dtype, device=src.device),
        inliers=inliers if best >= 0 else torch.zeros_like(inliers),
        inlier_ratio=ratio,
        iterations=last + 1,
        success=False,
        best_iteration=best,
    )
    if ratio < min_inlier_ratio:
        return nan_result
    s_in, d_in = src[inliers], dst[inliers]
    if bool(umeyama_is_degenerate(s_in)):
        return nan_result
    fs, fR, ft = umeyama(s_in, d_in)
    return RansacResult(fs, fR, ft, inliers, ratio, last + 1, True, best)


def ransac_umeyama_batch(
    pairs: Sequence[tuple[Tensor, Tensor]], **kwargs
) -> list[RansacResult]:
    """:func:`ransac_umeyama` for several instances (same keyword arguments).

    With a shared ``generator`` the results equal successive single calls. Without one,
    every instance uses its own generator seeded with 0.
    """
    return [ransac_umeyama(s, d, **kwargs) for s, d in pairs]
