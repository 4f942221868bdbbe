"""Heads of the registration network on the coarse features (docs/networks.md, Registration;
paper §III-D): per-cloud global features, the scale-factor head and the soft assignment.

Features are padded per instance, (B, N, d) with a (B, N) bool mask of the real rows. The
MLP heads are :class:`~torch.nn.Sequential` so that their layers keep the checkpoint names
``<head>.<i>.weight``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["mlp_layers", "GlobalFeature", "ScaleHead", "SoftAssignment"]


def mlp_layers(sizes: Sequence[int], final_relu: bool) -> list[nn.Module]:
    """Linear layers sizes[0] -> ... -> sizes[-1] with ReLU between them (and after the last
    if ``final_relu``)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if final_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))
    return layers


class GlobalFeature(nn.Sequential):
    """Global feature of each cloud: MLP d -> d -> G with ReLUs, then the mean over its real points.

    Forward: x (B, N, d), mask (B, N) bool -> (B, G).
    """

    def __init__(self, in_dim: int, global_dim: int) -> None:
        super().__init__(*mlp_layers([in_dim, in_dim, global_dim], final_relu=True))

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:  # type: ignore[override]
        y = super().forward(x)
        w = mask.to(y.dtype)[..., None]
        return (y * w).sum(1) / w.sum(1).clamp(min=1.0)


class ScaleHead(nn.Sequential):
    """Per-point scaling factor gamma_i from [f_i, g_inst, g_cat]: MLP to one logit z, then
    gamma = 1 + clamp(sigmoid(z) - 0.5, +-clamp) (the same clamp in training and inference).

    Forward: src_f (B, N, d), g_inst (B, G), g_cat (B, G) -> gamma (B, N).
    """

    def __init__(self, in_dim: int, hidden: Sequence[int], clamp: float) -> None:
        super().__init__(*mlp_layers([in_dim, *hidden, 1], final_relu=False))
        self.clamp = clamp

    def forward(self, src_f: Tensor, g_inst: Tensor, g_cat: Tensor) -> Tensor:  # type: ignore[override]
        n = src_f.shape[1]
        per_point = [src_f, g_inst[:, None].expand(-1, n, -1), g_cat[:, None].expand(-1, n, -1)]
        z = super().forward(torch.cat(per_point, -1))  # (B, N, 1)
        sigma = torch.sigmoid(z.squeeze(-1)) - 0.5
        return 1.0 + sigma.clamp(-self.clamp, self.clamp)


class SoftAssignment(nn.Module):
    """Soft assignment A of each source point over its instance's targets: row log-softmax of
    ⟨f_s, f_t⟩ / d (the reference code's / d, not the paper's / sqrt d), optionally times a
    learnt scale exp(tau). No parameters: the projections W_s, W_t and tau belong to the net.

    Forward: fs (B, N, d), ft (B, M, d) projected features, tgt_mask (B, M) bool,
    log_scale () tau or None -> log A (B, N, M), -inf on padded targets.
    """

    def forward(self, fs: Tensor, ft: Tensor, tgt_mask: Tensor, log_scale: Tensor | None = None) -> Tensor:
        root_d = math.sqrt(fs.shape[-1])
        logits = (fs / root_d) @ (ft / root_d).transpose(1, 2)
        if log_scale is not None:
            logits = logits * log_scale.exp()
        logits = logits.masked_fill(~tgt_mask[:, None, :], -math.inf)
        return F.log_softmax(logits, dim=-1)
