"""Umeyama least-squares similarity (NOCS ``estimateSimilarityUmeyama`` semantics)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["umeyama", "umeyama_is_degenerate"]


def _prepare(src: Tensor, dst: Tensor | None, weights: Tensor | None):
    """Validate and lift to batched (B, N, 3); returns (src, dst, weights, unbatched)."""
    if not isinstance(src, Tensor) or not src.is_floating_point():
        raise ValueError("src must be a floating-point tensor")
    unbatched = src.dim() == 2
    if src.dim() not in (2, 3) or src.shape[-1] != 3:
        raise ValueError(f"src must be (N, 3) or (B, N, 3), got {tuple(src.shape)}")
    if src.shape[-2] < 1:
        raise ValueError("src has no points")
    if dst is not None:
        if not isinstance(dst, Tensor) or not dst.is_floating_point():
            raise ValueError("dst must be a floating-point tensor")
        if dst.shape != src.shape:
            raise ValueError(f"dst shape {tuple(dst.shape)} differs from src shape {tuple(src.shape)}")
        if dst.dtype != src.dtype or dst.device != src.device:
            raise ValueError(f"dst ({dst.dtype}, {dst.device}) and src ({src.dtype}, {src.device}) differ")
    if weights is not None:
        if not isinstance(weights, Tensor) or not weights.is_floating_point():
            raise ValueError("weights must be a floating-point tensor")
        if weights.shape != src.shape[:-1]:
            raise ValueError(f"weights must have shape {tuple(src.shape[:-1])}, got {tuple(weights.shape)}")
        if bool((weights < 0).any()) or not bool(torch.isfinite(weights).all()):
            raise ValueError("weights must be finite and non-negative")
        weights = weights.to(src.dtype)
    if unbatched:
        src = src[None]
        dst = dst[None] if dst is not None else None
        weights = weights[None] if weights is not None else None
    return src, dst, weights, unbatched


def _moments(src: Tensor, weights: Tensor | None) -> tuple[Tensor, Tensor, Tensor | None]:
    """Mean (B, 3), total variance (B,) and normalised weights (B, N) or None."""
    if weights is None:
        mu = src.mean(1)
        var = (src - mu[:, None]).square().sum(-1).mean(1)
        return mu, var, None
    w = weights / weights.sum(-1, keepdim=True).clamp_min(torch.finfo(src.dtype).tiny)
    mu = (w[..., None] * src).sum(1)
    var = (w * (src - mu[:, None]).square().sum(-1)).sum(1)
    return mu, var, w


def umeyama(
    src: Tensor, dst: Tensor, weights: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares similarity with dst ~= scale * R @ src + t.

    NOCS semantics: covariance Sigma = mean (dst - dst_mean)(src - src_mean)^T,
    Sigma = U D V^T; if det(U) det(V^T) < 0 the last singular value and the last column of
    U are negated; R = U V^T; scale = sum(D) / var(src) with var the sum of per-axis
    (biased) variances; t = dst_mean - scale R src_mean. With weights, means and variances
    are weighted (weights are normalised to sum 1 per batch item).

    Args:
        src: (B, N, 3) or (N, 3).
        dst: same shape as src.
        weights: (B, N) or (N,) non-negative, or None for uniform.

    Returns:
        scale: (B,) or (); R: (B, 3, 3) or (3, 3); t: (B, 3) or (3,).
        Always finite for finite input; for degenerate input (see
        :func:`umeyama_is_degenerate`) scale is 0 and R arbitrary. Differentiable where the
        singular values of Sigma are distinct.
    """
    src, dst, weights, unbatched = _prepare(src, dst, weights)
    if not (bool(torch.isfinite(src).all()) and bool(torch.isfinite(dst).all())):
        raise ValueError("src/dst contain NaN or inf")
    mu_s, var, w = _moments(src, weights)
    mu_d = dst.mean(1) if w is None else (w[..., None] * dst).sum(1)
    sc = src - mu_s[:, None]
    dc = dst - mu_d[:, None]
    if w is None:
        cov = dc.transpose(1, 2) @ sc / src.shape[1]
    else:
        cov = (dc * w[..., None]).transpose(1, 2) @ sc
    U, D, Vh = torch.linalg.svd(cov)
    with torch.no_grad():
        reflect = torch.linalg.det(U) * torch.linalg.det(Vh) < 0
        flip = torch.ones_like(D)
        flip[:, 2] = torch.where(reflect, -1.0, 1.0).to(D.dtype)
    U = U * flip[:, None, :]
    D = D * flip
    R = U @ Vh
    scale = D.sum(-1) / var.clamp_min(torch.finfo(src.dtype).tiny)
    t = mu_d - scale[:, None] * (R @ mu_s[..., None])[..., 0]
    if unbatched:
        return scale[0], R[0], t[0]
    return scale, R, t


def umeyama_is_degenerate(src: Tensor, weights: Tensor | None = None) -> Tensor:
    """True where the (weighted) source points are all (numerically) the same point.

    Then var(src) = 0 and NOCS' Umeyama divides 0 by 0. Collinear sets (rank 1) are not
    flagged: scale is still defined, only the rotation about the line is arbitrary.

    Args:
        src: (B, N, 3) or (N, 3); weights: (B, N) or (N,) or None.

    Returns:
        (B,) or () bool.
    """
    src, _, weights, unbatched = _prepare(src, None, weights)
    mu, var, w = _moments(src, weights)
    # Rounding leaves var ~ (eps |x|)^2 for identical points; the margin covers sums over N.
    sq = src.square().sum(-1)
    mean_sq = sq.mean(1) if w is None else (w * sq).sum(1)
    eps = torch.finfo(src.dtype).eps
    tol = (64 * eps) ** 2 * mean_sq + torch.finfo(src.dtype).tiny
    deg = var <= tol
    if weights is not None:
        deg = deg | (weights.sum(-1) <= 0)
    return deg[0] if unbatched else deg
