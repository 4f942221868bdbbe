"""Loss of the bottom-up segmentation network (Panoptic-DeepLab §3.2; docs/networks.md, Segmentation):
hard-pixel-mined weighted cross-entropy + centre MSE + offset L1."""
from __future__ import annotations

from collections.abc import Mapping

import torch.nn.functional as F
from torch import Tensor

from .net import SegmentationOutput, upsample_output

__all__ = ["DEFAULT_LOSS_WEIGHTS", "segmentation_loss", "hard_pixel_cross_entropy"]

# Panoptic-DeepLab's weights: semantic 1, centre 200, offset 0.01.
DEFAULT_LOSS_WEIGHTS: dict[str, float] = {"semantic": 1.0, "center": 200.0, "offset": 0.01}


def hard_pixel_cross_entropy(logits: Tensor, target: Tensor, weight: Tensor, fraction: float) -> Tensor:
    """Mean of the hardest ``fraction`` of the weighted per-pixel cross-entropies (bootstrapped CE).

    logits (B, K, h, w), target (B, h, w) int64 (-1 ignored), weight (B, h, w) (0 = ignored)
    -> 0-d. Only pixels with weight > 0 and target >= 0 compete; no such pixel -> 0.
    """
    per_pixel = F.cross_entropy(logits, target, ignore_index=-1, reduction="none") * weight
    valid = (weight > 0) & (target >= 0)
    losses = per_pixel[valid]
    if losses.numel() == 0:
        return logits.sum() * 0.0  # keeps the graph (DDP wants every parameter used)
    k = max(1, int(round(fraction * losses.numel())))
    if k < losses.numel():
        losses = losses.topk(k, sorted=False).values
    return losses.mean()


def _weighted_mean(values: Tensor, weight: Tensor) -> Tensor:
    """sum(values * weight) / sum(weight) for 0/1 weights; 0 (graph kept) when no pixel counts."""
    return (values * weight).sum() / weight.expand_as(values).sum().clamp(min=1.0)


def segmentation_loss(
    out: SegmentationOutput,
    targets: Mapping[str, Tensor],
    *,
    weights: Mapping[str, float] | None = None,
    hard_pixel_fraction: float = 0.2,
) -> dict[str, Tensor]:
    """Panoptic-DeepLab's loss.

    - semantic: cross-entropy x ``semantic_weight``, mean of the hardest ``hard_pixel_fraction``
      (20 %) of the valid pixels;
    - center: squared error to the Gaussian heatmap, mean over pixels with ``center_weight``;
    - offset: |dy| + |dx| (input pixels), mean over instance pixels (``offset_weight``);
    - loss: weights['semantic'] * semantic + weights['center'] * center + weights['offset'] * offset,
      weights defaulting to :data:`DEFAULT_LOSS_WEIGHTS` (1, 200, 0.01); a partial dict overrides.

    ``targets`` come from :func:`panoptic_targets`: either on the output grid (stride 4) or at
    full input resolution (stride 1), in which case the outputs are first upsampled
    bilinearly (:func:`upsample_output`). Returns 0-d tensors ``loss``, ``semantic``,
    ``center``, ``offset``.
    """
    w = dict(DEFAULT_LOSS_WEIGHTS)
    if weights is not None:
        unknown = set(weights) - set(w)
        if unknown:
            raise ValueError(f"unknown loss weight(s) {sorted(unknown)} (expected {sorted(w)})")
        w.update(weights)
    if not 0 < hard_pixel_fraction <= 1:
        raise ValueError(f"hard_pixel_fraction must be in (0, 1], got {hard_pixel_fraction}")
    missing = {"semantic", "semantic_weight", "center", "center_weight", "offset", "offset_weight"} - set(targets)
    if missing:
        raise ValueError(f"targets lack {sorted(missing)} (build them with panoptic_targets)")
    size = tuple(targets["semantic"].shape[-2:])
    if tuple(out.semantic.shape[-2:]) != size:
        hi_wi = out.input_size or (out.semantic.shape[-2] * out.stride, out.semantic.shape[-1] * out.stride)
        if tuple(hi_wi) != size:
            raise ValueError(
                f"targets are {size[0]}x{size[1]}: neither the output grid {tuple(out.semantic.shape[-2:])} "
                f"nor the input size {tuple(hi_wi)}"
            )
        out = upsample_output(out, size)
    if out.semantic.shape[0] != targets["semantic"].shape[0]:
        raise ValueError(f"batch of outputs {out.semantic.shape[0]} != targets {targets['semantic'].shape[0]}")
    num_classes = out.semantic.shape[1]
    if targets["semantic"].max() >= num_classes:
        raise ValueError(
            f"semantic target {int(targets['semantic'].max())} out of range for {num_classes - 1} categories"
        )

    semantic = hard_pixel_cross_entropy(
        out.semantic, targets["semantic"], targets["semantic_weight"], hard_pixel_fraction
    )
    center = _weighted_mean((out.center - targets["center"]) ** 2, targets["center_weight"])
    # |dy| + |dx| per instance pixel: sum over the 2 channels / number of instance pixels
    offset_l1 = (out.offset - targets["offset"]).abs().sum(dim=1, keepdim=True)
    offset = _weighted_mean(offset_l1, targets["offset_weight"])
    loss = w["semantic"] * semantic + w["center"] * center + w["offset"] * offset
    return {"loss": loss, "semantic": semantic, "center": center, "offset": offset}
