"""Sinusoidal positional encoding and the self/cross attention transformer of DR-Pose
(Lepard's attention layer, without its repositioning layers; docs/networks.md, Registration).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["sinusoidal_encoding", "GeometryAttentionLayer", "CoarseTransformer"]


def sinusoidal_encoding(
    xyz: Tensor,
    d_model: int,
    *,
    voxel: float = 0.01,
    origin: Sequence[float] = (-1.7, -1.8, 0.25),
    temperature: float = 10000.0,
) -> Tensor:
    """Per-axis sinusoidal code of 3-D positions.

    The position is voxelised, v = (xyz - origin) / voxel. Each axis gets c = 2 * (d // 6)
    channels: [sin(v w_k), cos(v w_k)] for w_k = temperature^(-2k/c), k < c/2, the sin
    block before the cos block; the axes are concatenated x|y|z and the d - 3c leftover
    channels (d not a multiple of 6) are zero. For d = 528: 176 per axis, 88 frequencies.

    Args:
        xyz: (..., 3) positions.
        d_model: code width d >= 6.

    Returns:
        (..., d_model) code, same dtype/device as ``xyz``.
    """
    if xyz.shape[-1] != 3:
        raise ValueError(f"xyz must be (..., 3), got {tuple(xyz.shape)}")
    if d_model < 6:
        raise ValueError(f"d_model must be >= 6, got {d_model}")
    c = 2 * (d_model // 6)
    k = torch.arange(c // 2, device=xyz.device, dtype=xyz.dtype)
    freq = torch.exp(-(2.0 * k) * math.log(temperature) / c)  # (c/2,)
    v = (xyz - xyz.new_tensor(list(origin))) / voxel  # (..., 3)
    ang = v[..., :, None] * freq  # (..., 3, c/2)
    code = torch.cat([ang.sin(), ang.cos()], -1).flatten(-2)  # (..., 3c)
    pad = d_model - 3 * c
    if pad:
        code = torch.cat([code, code.new_zeros(*code.shape[:-1], pad)], -1)
    return code


class GeometryAttentionLayer(nn.Module):
    """Multi-head attention message + feed-forward update.

    message = LN1(merge(MHA(q=W_q x, k=W_k s, v=W_v s))), all maps bias-free;
    out = x + LN2(FFN([x, message])), FFN = Linear(2d, 2d) -> ReLU -> Linear(2d, d).
    """

    def __init__(self, d_model: int, num_heads: int) -> None:
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} must be divisible by num_heads {num_heads}")
        self.d, self.h = d_model, num_heads
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(2 * d_model, d_model, bias=False),
        )
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: Tensor, source: Tensor, source_mask: Tensor | None = None) -> Tensor:
        """
        Args:
            x: (B, N, d) queries' features.
            source: (B, M, d) keys'/values' features.
            source_mask: (B, M) bool, True = real key (padded keys are ignored).

        Returns:
            (B, N, d) updated ``x``.
        """
        b, n, _ = x.shape
        m = source.shape[1]
        hd = self.d // self.h
        q = self.q_proj(x).view(b, n, self.h, hd).transpose(1, 2)
        k = self.k_proj(source).view(b, m, self.h, hd).transpose(1, 2)
        v = self.v_proj(source).view(b, m, self.h, hd).transpose(1, 2)
        attn_mask = None if source_mask is None else source_mask[:, None, None, :]
        msg = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)  # scale 1/sqrt(hd)
        msg = self.norm1(self.merge(msg.transpose(1, 2).reshape(b, n, self.d)))
        return x + self.norm2(self.mlp(torch.cat([x, msg], -1)))


class CoarseTransformer(nn.Module):
    """Stack of attention layers applied to both clouds.

    'self': src <- L(src, src), tgt <- L(tgt, tgt) (one set of weights for both);
    'cross': src <- L(src, tgt), then tgt <- L(tgt, src_updated).
    Parameters with more than one dimension are Xavier-uniform initialised.
    """

    def __init__(self, d_model: int, num_heads: int, layer_types: Sequence[str] = ("self", "cross")) -> None:
        super().__init__()
        for t in layer_types:
            if t not in ("self", "cross"):
                raise ValueError(f"layer type must be 'self' or 'cross', got {t!r}")
        self.layer_types = list(layer_types)
        self.layers = nn.ModuleList(GeometryAttentionLayer(d_model, num_heads) for _ in layer_types)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, src: Tensor, tgt: Tensor, src_mask: Tensor, tgt_mask: Tensor) -> tuple[Tensor, Tensor]:
        """(B, N, d), (B, M, d) features with (B, N), (B, M) validity masks -> updated pair."""
        for kind, layer in zip(self.layer_types, self.layers):
            if kind == "self":
                src = layer(src, src, src_mask)
                tgt = layer(tgt, tgt, tgt_mask)
            else:
                src = layer(src, tgt, tgt_mask)
                tgt = layer(tgt, src, src_mask)
        return src, tgt
