"""Completion-aided prior deformation network (DR-Pose stage 1b, SGPA's deformation head).

Two PointNet++ MSG encoders (instance points; category prior), a self-attention "prior
adaptor" per branch, average-pooled global features, and a per-prior-point MLP that
regresses the deformation field D. P_def = P + D (NOCS units).

Optionally (``basis_rank`` K > 0; ours, docs/networks.md "Deformation") D gains a low-rank
term: per category K learned deformation fields over the prior's points, mixed by K
coefficients an MLP reads from the instance's global feature. The SGPA head sees each prior
point only through translation-invariant PointNet++ features, so the point-specific part of
an instance's deformation is slow to learn from the Chamfer loss; a free field per point is not.

Input units: instance points are metric camera-frame points (metres); they are centred at
their mean before the encoder (the encoder only sees relative coordinates, so this changes
nothing but floating-point conditioning). They are not rescaled: the ball radii are metric.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn

from drpose.geometry import chamfer_distance

from .common import PresetConfig, check_points
from .pointnet2 import PointNet2Config, PointNet2MSG

__all__ = [
    "DeformationConfig",
    "DeformationNet",
    "DeformationOutput",
    "SelfAttention",
    "deformation_loss",
    "low_rank_field",
]

_SMALL_ENCODER = PointNet2Config.PRESETS["small"]


class DeformationConfig(PresetConfig):
    """Deformation network. Defaults = ``paper`` (docs/networks.md, Deformation)."""

    num_categories: int = Field(6, ge=1)
    instance_encoder: PointNet2Config = Field(default_factory=PointNet2Config)
    prior_encoder: PointNet2Config = Field(default_factory=PointNet2Config)
    attention_heads: int = Field(4, ge=1)
    global_dims: tuple[int, int] = (128, 1024)  # Conv1d widths before average pooling
    head_dims: tuple[int, ...] = (512, 256)
    head_init_std: float = Field(1e-4, ge=0.0)  # last layer ~ N(0, std), bias 0: D starts ~ 0
    center_points: bool = True
    # K deformation fields per category over the prior's points (0: SGPA's head alone); needs
    # prior_points, the prior's point count (the stage sets it from prior.points)
    basis_rank: int = Field(0, ge=0)
    prior_points: Optional[int] = Field(None, ge=3)
    basis_init_std: float = Field(0.01, gt=0.0)  # the fields start ~ N(0, std); their coefficients ~ 0

    PRESETS = {
        "paper": {},
        "small": {
            "instance_encoder": _SMALL_ENCODER,
            "prior_encoder": _SMALL_ENCODER,
            "global_dims": (64, 256),
            "head_dims": (256, 128),
        },
    }

    @model_validator(mode="after")
    def _check(self) -> "DeformationConfig":
        ci, cp = self.instance_encoder.out_channels, self.prior_encoder.out_channels
        if ci != cp:
            raise ValueError(f"instance and prior encoders must output the same width ({ci} vs {cp})")
        if ci % self.attention_heads:
            raise ValueError(f"encoder width {ci} is not divisible by attention_heads={self.attention_heads}")
        if self.basis_rank and self.prior_points is None:
            raise ValueError(f"basis_rank={self.basis_rank} needs prior_points (the prior's point count)")
        return self

    @property
    def feature_dim(self) -> int:
        """Per-prior-point deformation feature: [cat_local, cat_global, inst_global] (2176 paper)."""
        return 2 * self.prior_encoder.out_channels + 2 * self.global_dims[-1]


class SelfAttention(nn.Module):
    """Multi-head self-attention over points (SGPA's PriorAdaptor without dropout).

    (B, C, N) -> (B, C, N); separate biased q/k/v/out projections, softmax(QK^T / sqrt(d_k)).
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} not divisible by heads {heads}")
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, c, n = x.shape
        t = x.transpose(1, 2)  # (B, N, C)

        def split(h: Tensor) -> Tensor:
            return h.view(b, n, self.heads, c // self.heads).transpose(1, 2)

        a = nn.functional.scaled_dot_product_attention(split(self.q(t)), split(self.k(t)), split(self.v(t)))
        return self.out(a.transpose(1, 2).reshape(b, n, c)).transpose(1, 2)


class DeformationOutput(NamedTuple):
    deltas: Tensor  # (B, Np, 3) deformation field D
    deformed: Tensor  # (B, Np, 3) P_def = P + D


def _global_mlp(cin: int, dims: tuple[int, int]) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv1d(cin, dims[0], 1), nn.ReLU(), nn.Conv1d(dims[0], dims[1], 1), nn.ReLU(),
        nn.AdaptiveAvgPool1d(1),
    )


class DeformationNet(nn.Module):
    """forward(points (B,N,3) metric, prior (B,Np,3) or (Np,3) NOCS, category (B,) long 0-based)
    -> DeformationOutput(deltas, deformed), both (B, Np, 3).

    N is free (observed 1024, completed 1152/2176, or as few as 3); Np too.
    """

    config_class = DeformationConfig

    def __init__(self, config: DeformationConfig) -> None:
        super().__init__()
        self.config = config
        c = config.instance_encoder.out_channels
        self.instance_encoder = PointNet2MSG(config.instance_encoder)
        self.prior_encoder = PointNet2MSG(config.prior_encoder)
        self.instance_attention = SelfAttention(c, config.attention_heads)
        self.prior_attention = SelfAttention(c, config.attention_heads)
        self.instance_global = _global_mlp(2 * c, config.global_dims)
        self.prior_global = _global_mlp(2 * c, config.global_dims)
        layers: list[nn.Module] = []
        cin = config.feature_dim
        for width in config.head_dims:
            layers += [nn.Conv1d(cin, width, 1), nn.ReLU()]
            cin = width
        last = nn.Conv1d(cin, 3 * config.num_categories, 1)
        nn.init.normal_(last.weight, 0.0, config.head_init_std)
        nn.init.zeros_(last.bias)
        self.head = nn.Sequential(*layers, last)
        self.basis: Optional[nn.Parameter] = None
        if config.basis_rank:
            k, g = config.basis_rank, config.global_dims[-1]
            self.basis = nn.Parameter(torch.randn(config.num_categories, k, config.prior_points, 3)
                                      * config.basis_init_std)
            coef_last = nn.Linear(config.head_dims[-1], k * config.num_categories)
            nn.init.normal_(coef_last.weight, 0.0, config.head_init_std)
            nn.init.zeros_(coef_last.bias)
            self.coefficients = nn.Sequential(nn.Linear(g, config.head_dims[-1]), nn.ReLU(), coef_last)

    def forward(self, points: Tensor, prior: Tensor, category: Tensor | None = None) -> DeformationOutput:
        check_points("points", points, min_points=3)
        b = points.shape[0]
        if prior.dim() == 2:
            prior = prior.unsqueeze(0).expand(b, -1, -1)
        check_points("prior", prior, min_points=3)
        if prior.shape[0] != b:
            raise ValueError(f"prior batch {prior.shape[0]} != points batch {b}")
        category = self._check_category(category, b, points.device)
        if self.config.center_points:
            points = points - points.mean(dim=1, keepdim=True)

        f_inst = self.instance_encoder(points)  # (B, C, N)
        inst_local = torch.cat([f_inst, self.instance_attention(f_inst)], dim=1)
        inst_global = self.instance_global(inst_local)  # (B, G, 1)
        f_prior = self.prior_encoder(prior)  # (B, C, Np)
        prior_local = torch.cat([f_prior, self.prior_attention(f_prior)], dim=1)
        prior_global = self.prior_global(prior_local)

        n_p = prior.shape[1]
        feat = torch.cat(
            [prior_local, prior_global.expand(-1, -1, n_p), inst_global.expand(-1, -1, n_p)], dim=1
        )
        out = self.head(feat).view(b, self.config.num_categories, 3, n_p)
        rows = torch.arange(b, device=out.device)
        deltas = out[rows, category].transpose(1, 2)  # (B, Np, 3)
        if self.basis is not None:
            if n_p != self.config.prior_points:
                raise ValueError(f"prior has {n_p} points, but this network's deformation basis is over "
                                 f"{self.config.prior_points} (basis_rank={self.config.basis_rank})")
            coef = self.coefficients(inst_global[..., 0]).view(b, self.config.num_categories, -1)[rows, category]
            deltas = deltas + low_rank_field(self.basis[category], coef)
        return DeformationOutput(deltas, prior + deltas)

    def _check_category(self, category: Tensor | None, b: int, device: torch.device) -> Tensor:
        k = self.config.num_categories
        if category is None:
            if k != 1:
                raise ValueError(f"category is required: this network has {k} category heads")
            return torch.zeros(b, dtype=torch.long, device=device)
        category = torch.as_tensor(category, device=device)
        if category.dim() == 0:
            category = category.expand(b)
        if category.shape != (b,) or category.is_floating_point():
            raise ValueError(f"category must be (B={b},) integer indices, got {category.dtype} {tuple(category.shape)}")
        lo, hi = int(category.min()), int(category.max())
        if lo < 0 or hi >= k:
            raise ValueError(f"category index out of range [0, {k}): min {lo}, max {hi} (indices are 0-based)")
        return category.long()


def low_rank_field(basis: Tensor, coefficients: Tensor) -> Tensor:
    """basis (B, K, Np, 3) deformation fields, coefficients (B, K) -> (B, Np, 3) their mix."""
    return torch.einsum("bknd,bk->bnd", basis, coefficients)


def deformation_loss(
    out: DeformationOutput,
    gt_points: Tensor,
    *,
    chamfer_weight: float = 5.0,
    delta_weight: float = 0.01,
) -> dict[str, Tensor]:
    """DR-Pose stage-1 loss: chamfer_weight * CD_L2(P_def, GT) + delta_weight * mean ||D||.

    Args:
        out: the network output (deltas and deformed prior, (B, Np, 3)).
        gt_points: (B, M, 3) complete model points in NOCS units.

    Returns:
        {'loss', 'chamfer', 'delta'} scalars. CD_L2 = mean squared NN distance each way,
        summed, averaged over the batch (SPD); ``delta`` is the mean L2 norm of D.
    """
    check_points("gt_points", gt_points)
    if gt_points.shape[0] != out.deformed.shape[0]:
        raise ValueError(f"gt_points batch {gt_points.shape[0]} != prediction batch {out.deformed.shape[0]}")
    cd = chamfer_distance(out.deformed, gt_points, variant="l2")
    delta = out.deltas.norm(dim=-1).mean()
    return {"loss": chamfer_weight * cd + delta_weight * delta, "chamfer": cd, "delta": delta}
