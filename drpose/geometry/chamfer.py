"""Chamfer distances (SPD's squared-L2 nn_distance and PoinTr's ChamferDistanceL1)."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from .neighbors import _check_pair, _chunk_rows, knn, pairwise_dist
from .sampling import gather_points

__all__ = ["nn_dist2", "chamfer_distance"]


def nn_dist2(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Squared distance from each point of ``a`` to its nearest point of ``b``.

    Args:
        a: (B, N, D); b: (B, M, D), M >= 1.

    Returns:
        d2: (B, N) squared distances, differentiable in a and b (gradient through the
            selected pair only, as the CUDA chamfer kernels do).
        idx: (B, N) long indices into M.
    """
    d2, idx = knn(a, b, 1)
    return d2[..., 0], idx[..., 0]


def _nn_both(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest-neighbour indices a->b (B, N) and b->a (B, M) from one distance pass."""
    bsz, n, _ = a.shape
    m = b.shape[1]
    i_ab = torch.empty(bsz, n, dtype=torch.long, device=a.device)
    best_ba = torch.full((bsz, m), float("inf"), dtype=a.dtype, device=a.device)
    i_ba = torch.zeros(bsz, m, dtype=torch.long, device=a.device)
    step = _chunk_rows(bsz, m)
    with torch.no_grad():
        a_, b_ = a.detach(), b.detach()
        for s in range(0, n, step):
            d = pairwise_dist(a_[:, s : s + step], b_)  # (B, c, M)
            i_ab[:, s : s + step] = d.topk(1, dim=-1, largest=False).indices[..., 0]
            col, arg = d.min(1)
            # Strict < keeps the earliest row on ties, like a global argmin.
            better = col < best_ba
            best_ba = torch.where(better, col, best_ba)
            i_ba = torch.where(better, arg + s, i_ba)
    return i_ab, i_ba


def _safe_sqrt(x: Tensor) -> Tensor:
    # sqrt has an infinite derivative at 0 (coincident points); use 0 there instead of NaN.
    pos = x > 0
    return torch.where(pos, x.clamp_min(torch.finfo(x.dtype).tiny).sqrt(), torch.zeros_like(x))


def chamfer_distance(
    a: Tensor,
    b: Tensor,
    *,
    variant: Literal["l2", "l1"] = "l2",
    reduction: Literal["mean", "none"] = "mean",
) -> Tensor:
    """Symmetric Chamfer distance between point sets.

    Args:
        a: (B, N, 3); b: (B, M, 3); N, M >= 1.
        variant: ``"l2"``: mean_i d2(a_i, b) + mean_j d2(b_j, a) with squared distances
            (SPD's nn_distance loss). ``"l1"``: 0.5 * (mean_i d(a_i, b) + mean_j d(b_j, a))
            with Euclidean distances (PoinTr's ChamferDistanceL1).
        reduction: ``"none"`` returns (B,), ``"mean"`` their mean (a scalar).

    Returns:
        (B,) or () tensor, differentiable in a and b.
    """
    _check_pair("a", a, "b", b)
    if a.shape[1] == 0 or b.shape[1] == 0:
        raise ValueError(f"chamfer needs non-empty sets, got {tuple(a.shape)} and {tuple(b.shape)}")
    if variant not in ("l2", "l1"):
        raise ValueError(f"variant must be 'l2' or 'l1', got {variant!r}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    i_ab, i_ba = _nn_both(a, b)
    d_ab = (a - gather_points(b, i_ab, validate=False)).square().sum(-1)
    d_ba = (b - gather_points(a, i_ba, validate=False)).square().sum(-1)
    if variant == "l2":
        per = d_ab.mean(1) + d_ba.mean(1)
    else:
        per = 0.5 * (_safe_sqrt(d_ab).mean(1) + _safe_sqrt(d_ba).mean(1))
    return per.mean() if reduction == "mean" else per
