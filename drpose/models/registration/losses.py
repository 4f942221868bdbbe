"""Registration losses and the coarse-point ground truth they compare against
(docs/networks.md, Registration; paper §III-D).

All per-point tensors are padded per instance, (B, N, ...) with a (B, N) bool mask; every
loss averages over an instance's real points, then over instances.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..neighborhood import carry_to_layer
from .batch import RegistrationBatch, pad_stacked, unpad_clouds
from .config import RegistrationLossConfig
from .net import RegistrationOutput

__all__ = [
    "coarse_nocs_targets",
    "correspondence_loss",
    "matching_loss",
    "assignment_entropy",
    "registration_loss",
]


def coarse_nocs_targets(
    output: RegistrationOutput | RegistrationBatch,
    source_nocs: Tensor,
    lengths: Tensor | None = None,
) -> Tensor:
    """Ground-truth NOCS of the coarse source points, through the same subsampling.

    Each coarse point is a nested voxel barycentre of raw points; its GT is the same
    nested barycentre of the raw points' GT NOCS (:func:`~drpose.models.neighborhood.carry_to_layer`).

    Args:
        output: network output (or the prepared batch) of these clouds.
        source_nocs: (B, N, 3) GT NOCS of every raw source point, in input order, padded like
            the source (rows past ``lengths`` are never read).
        lengths: (B,) int64, the source's lengths; None: all N rows real.

    Returns:
        (B, N', 3) padded like ``output.nocs`` (zeros on padding). No gradient.
    """
    batch = output.batch if isinstance(output, RegistrationOutput) else output
    vals, lens = unpad_clouds(source_nocs, lengths, "source_nocs")
    if not torch.equal(lens.cpu(), batch.source_lengths.cpu()):
        raise ValueError(f"source_nocs lengths {lens.tolist()} differ from the source's {batch.source_lengths.tolist()}"
                         "; pass the source's lengths")
    pyr = batch.pyramid
    vals = vals.detach().to(device=pyr.points[0].device, dtype=pyr.points[0].dtype)
    n_tgt = pyr.points[0].shape[0] - vals.shape[0]
    full = torch.cat([vals, vals.new_zeros(n_tgt, 3)], 0)
    layer = batch.coarse_layer
    coarse = carry_to_layer(pyr, full, layer)
    b = batch.num_instances
    src_len = pyr.lengths[layer][:b]
    out, _ = pad_stacked(coarse[: int(src_len.sum())], src_len)
    return out


def _instance_mean(per_point: Tensor, mask: Tensor) -> Tensor:
    """(B, N) per-point values, (B, N) bool mask -> scalar mean over real points, then instances."""
    w = mask.to(per_point.dtype)
    per_inst = (per_point * w).sum(1) / w.sum(1).clamp(min=1.0)
    return per_inst.mean()


def correspondence_loss(pred: Tensor, gt: Tensor, mask: Tensor, beta: float = 0.1) -> Tensor:
    """Paper's L_corr: per coordinate e = |x - y|, e^2/(2 beta) if e <= beta else e - beta/2
    (beta = 0.1: 5 e^2 and e - 0.05); summed over xyz, averaged over an instance's points,
    then over instances.

    Args:
        pred, gt: (B, N, 3); mask: (B, N) bool real points.

    Returns:
        Scalar.
    """
    if pred.shape != gt.shape or pred.shape[:2] != mask.shape:
        raise ValueError(f"shapes differ: pred {tuple(pred.shape)}, gt {tuple(gt.shape)}, mask {tuple(mask.shape)}")
    e = (pred - gt).abs()
    per_point = torch.where(e <= beta, e * e / (2.0 * beta), e - beta / 2.0).sum(-1)
    return _instance_mean(per_point, mask)


def matching_loss(log_assignment: Tensor, target_points: Tensor, target_mask: Tensor, gt: Tensor,
                  mask: Tensor) -> Tensor:
    """Cross-entropy of the assignment at the target point nearest each GT NOCS.

    Args:
        log_assignment: (B, N, M) log A (-inf on padded targets).
        target_points: (B, M, 3) coarse target points, NOCS; target_mask: (B, M) bool.
        gt: (B, N, 3) GT NOCS of the coarse source points; mask: (B, N) bool.

    Returns:
        Scalar: mean over an instance's points of -log A_ij*, then over instances.
    """
    d = torch.cdist(gt, target_points).masked_fill(~target_mask[:, None, :], math.inf)
    j = d.argmin(-1, keepdim=True)  # (B, N, 1)
    nll = -log_assignment.gather(-1, j).squeeze(-1)
    return _instance_mean(nll.masked_fill(~mask, 0.0), mask)


def assignment_entropy(log_assignment: Tensor, mask: Tensor) -> Tensor:
    """Mean row entropy -sum_j A_ij log A_ij of the soft assignment (log A may hold -inf).

    Args:
        log_assignment: (B, N, M) log A; mask: (B, N) bool real source points.

    Returns:
        Scalar.
    """
    # exp(-inf) = 0 and the masked log is 0 there, so those terms vanish without a mask product
    ent = -(log_assignment.exp() * log_assignment.masked_fill(~torch.isfinite(log_assignment), 0.0)).sum(-1)
    return _instance_mean(ent, mask)


def registration_loss(
    output: RegistrationOutput, coarse_gt: Tensor, config: RegistrationLossConfig | None = None
) -> dict[str, Tensor]:
    """DR-Pose registration loss.

    L_corr0 on A @ P (before the scaling factors), L_corr1 on gamma * A @ P (after),
    L = corr_weight * (0.6 L_corr0 + 0.4 L_corr1) + 1e-4 * entropy(A) with the paper's
    weights.

    Args:
        output: network output.
        coarse_gt: (B, N, 3) GT NOCS of the coarse source points (:func:`coarse_nocs_targets`).
        config: the weights; None for the paper's.

    Returns:
        dict with ``loss`` (the total), ``corr0``, ``corr1``, ``corr`` and ``entropy``
        (scalars), and ``match`` when ``config.match_weight`` > 0.
    """
    cfg = config if config is not None else RegistrationLossConfig()
    mask = output.source_mask
    if coarse_gt.shape != output.nocs.shape:
        raise ValueError(f"coarse_gt must be {tuple(output.nocs.shape)}, got {tuple(coarse_gt.shape)}")
    gt = coarse_gt.to(output.nocs.dtype)
    corr0 = correspondence_loss(output.nocs_unscaled, gt, mask, cfg.beta)
    corr1 = correspondence_loss(output.nocs, gt, mask, cfg.beta)
    corr = cfg.corr0_weight * corr0 + cfg.corr1_weight * corr1
    entropy = assignment_entropy(output.log_assignment, mask)
    total = cfg.corr_weight * corr + cfg.entropy_weight * entropy
    terms = {"corr0": corr0, "corr1": corr1, "corr": corr, "entropy": entropy}
    if cfg.match_weight > 0:
        terms["match"] = matching_loss(output.log_assignment, output.target_points, output.target_mask, gt, mask)
        total = total + cfg.match_weight * terms["match"]
    return {"loss": total, **terms}
