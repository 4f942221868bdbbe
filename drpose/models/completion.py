"""Point-cloud completion network: DR-Pose's PoinTr variant (docs/networks.md, Completion), pure PyTorch.

Pipeline on a normalised partial cloud (see :func:`normalize_points`):
DGCNN grouper -> proxy points + features -> geometry-aware transformer encoder (rotary
position code on the residual stream, kNN branch in the first block) -> global feature ->
coarse centres + queries -> transformer decoder (kNN branches in the first block) ->
FoldingNet around each centre -> fine points, centre-major.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn

from drpose.geometry import chamfer_distance, gather_points, knn

from .common import NormKind, PresetConfig, check_points, make_norm
from .pointnet2 import FpsStart, sample_farthest
from .points import apply_normalization, denormalize_points, normalize_points

__all__ = [
    "CompletionConfig",
    "CompletionNet",
    "CompletionOutput",
    "completion_loss",
    "complete_points",
    "normalize_points",
    "apply_normalization",
    "denormalize_points",
    "rotary_tables",
    "apply_rotary",
]


class CompletionConfig(PresetConfig):
    """PoinTr variant. Defaults = ``paper`` (32 centres x 36 = 1152 predicted points)."""

    dim: int = Field(384, ge=6)
    heads: int = Field(6, ge=1)
    mlp_ratio: float = Field(2.0, gt=0)
    encoder_depth: int = Field(6, ge=1)
    decoder_depth: int = Field(8, ge=1)
    knn_layers: int = Field(1, ge=0)  # leading encoder/decoder blocks with the kNN branch
    transformer_k: int = Field(8, ge=1)
    # DGCNN grouper: input_trans width, then the four EdgeConv widths; two FPS stages.
    grouper_k: int = Field(16, ge=1)
    grouper_dims: tuple[int, int, int, int, int] = (8, 32, 64, 64, 128)
    grouper_points: tuple[int, int] = (512, 128)  # the second is the number of proxies
    grouper_groups: int = Field(4, ge=1)  # GroupNorm groups inside the grouper (reference: 4)
    num_query: int = Field(32, ge=1)  # predicted centres
    fold_step: int = Field(6, ge=2)  # fold_step**2 points per centre
    fold_hidden: tuple[int, int] = (256, 128)
    global_dim: int = Field(1024, ge=1)
    hidden_dim: int = Field(1024, ge=1)  # coarse_pred and mlp_query hidden widths
    # Rotary code: voxel coordinates (xyz - origin) / voxel, base 10000 (reference values).
    rotary: bool = True
    rotary_voxel: float = Field(0.04, gt=0)
    rotary_origin: tuple[float, float, float] = (-3.6, -2.4, 1.14)
    rotary_base: float = Field(10000.0, gt=1)
    norm: NormKind = "group"  # for the layers the reference gives BatchNorm
    norm_groups: int = Field(8, ge=1)
    fps_start: FpsStart = "farthest"
    fps_skip_small_norm: bool = False  # the reference kernel's quirk (docs/networks.md); off by default
    append_input: bool = True  # fine = [predicted, input copy], as the reference

    PRESETS = {
        "paper": {},
        "small": {
            "dim": 96,
            "heads": 4,
            "encoder_depth": 2,
            "decoder_depth": 2,
            "grouper_dims": (8, 16, 32, 32, 64),
            "grouper_points": (256, 64),
            "num_query": 16,
            "fold_step": 4,
            "fold_hidden": (64, 64),
            "global_dim": 256,
            "hidden_dim": 256,
        },
    }

    @model_validator(mode="after")
    def _check(self) -> "CompletionConfig":
        if self.dim % self.heads:
            raise ValueError(f"dim={self.dim} must be divisible by heads={self.heads}")
        if self.rotary and self.dim % 6:
            raise ValueError(f"rotary code needs dim divisible by 6 (3 axes x channel pairs), got {self.dim}")
        if any(c % self.grouper_groups for c in self.grouper_dims[1:]):
            raise ValueError(f"grouper_dims[1:] must be divisible by grouper_groups={self.grouper_groups}")
        if min(self.grouper_points) < 1 or min(self.grouper_dims) < 1:
            raise ValueError("grouper_points and grouper_dims must be positive")
        return self

    @property
    def points_per_centre(self) -> int:
        return self.fold_step**2

    @property
    def num_pred(self) -> int:
        return self.num_query * self.points_per_centre


class CompletionOutput(NamedTuple):
    coarse: Tensor  # (B, Q, 3) predicted centres
    pred: Tensor  # (B, Q*S, 3) predicted points, centre-major
    fine: Tensor  # (B, Q*S (+N), 3) pred, then the input copy when append_input


# ----------------------------------------------------------------------------- helpers


def _edge_features(ref_feats: Tensor, idx: Tensor, ctr_feats: Tensor) -> Tensor:
    """EdgeConv input [f_nbr - f_ctr, f_ctr].

    Args:
        ref_feats: (B, N, C) features of the neighbour set.
        idx: (B, M, k) neighbour indices into N.
        ctr_feats: (B, M, C) features of the query points.

    Returns:
        (B, M, k, 2C).
    """
    nbr = gather_points(ref_feats, idx, validate=False)
    ctr = ctr_feats[:, :, None, :].expand_as(nbr)
    return torch.cat([nbr - ctr, ctr], dim=-1)


def _knn_idx(query: Tensor, ref: Tensor, k: int) -> Tensor:
    return knn(query.detach(), ref.detach(), min(k, ref.shape[1]))[1]


def rotary_tables(
    xyz: Tensor, dim: int, voxel: float, origin: tuple[float, float, float], base: float
) -> tuple[Tensor, Tensor]:
    """Rotary position code of 3D points (DR-Pose's encoder variant).

    Each axis gets dim/3 channels = dim/6 pairs with frequencies base^(-2k/(dim/3)); the
    angle of pair k is v_axis * w_k with v = (xyz - origin) / voxel, both channels of a pair
    share it; axes are concatenated x | y | z.

    Args:
        xyz: (B, P, 3).

    Returns:
        cos, sin: (B, P, dim).
    """
    per_axis = dim // 3
    k = torch.arange(per_axis // 2, device=xyz.device, dtype=xyz.dtype)
    freq = base ** (-2.0 * k / per_axis)  # (per_axis/2,)
    v = (xyz - xyz.new_tensor(origin)) / voxel  # (B, P, 3)
    angle = (v[..., None] * freq).repeat_interleave(2, dim=-1)  # (B, P, 3, per_axis)
    angle = angle.flatten(-2)
    return angle.cos(), angle.sin()


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """x * cos + rot(x) * sin with rot mapping each channel pair (a, b) to (-b, a). x: (B, P, dim)."""
    pairs = x.unflatten(-1, (-1, 2))
    rot = torch.stack([-pairs[..., 1], pairs[..., 0]], dim=-1).flatten(-2)
    return x * cos + rot * sin


class _Attention(nn.Module):
    """Multi-head attention without q/k/v bias, scale 1/sqrt(head_dim). (B, M, C) x (B, N, C)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        context = x if context is None else context
        b, m, c = x.shape

        def split(h: Tensor) -> Tensor:
            return h.unflatten(-1, (self.heads, c // self.heads)).transpose(1, 2)

        a = nn.functional.scaled_dot_product_attention(
            split(self.q(x)), split(self.k(context)), split(self.v(context))
        )
        return self.proj(a.transpose(1, 2).reshape(b, m, c))


class _KnnBranch(nn.Module):
    """Local geometry branch: EdgeConv over kNN, merged with an attention output."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.edge = nn.Sequential(nn.Linear(2 * dim, dim), nn.LeakyReLU(0.2))
        self.merge = nn.Linear(2 * dim, dim)

    def forward(self, attn: Tensor, ref: Tensor, idx: Tensor, ctr: Tensor) -> Tensor:
        local = self.edge(_edge_features(ref, idx, ctr)).amax(dim=2)
        return self.merge(torch.cat([attn, local], dim=-1))


def _mlp(dim: int, ratio: float) -> nn.Sequential:
    hidden = int(dim * ratio)
    return nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))


class _EncoderBlock(nn.Module):
    def __init__(self, dim: int, heads: int, ratio: float, with_knn: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = _Attention(dim, heads)
        self.knn = _KnnBranch(dim) if with_knn else None
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = _mlp(dim, ratio)

    def forward(self, x: Tensor, knn_idx: Tensor | None) -> Tensor:
        h = self.norm1(x)
        a = self.attn(h)
        if self.knn is not None:
            a = self.knn(a, h, knn_idx, h)
        x = x + a
        return x + self.mlp(self.norm2(x))


class _DecoderBlock(nn.Module):
    def __init__(self, dim: int, heads: int, ratio: float, with_knn: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.self_attn = _Attention(dim, heads)
        self.norm_q = nn.LayerNorm(dim)
        self.norm_v = nn.LayerNorm(dim)
        self.cross_attn = _Attention(dim, heads)
        self.self_knn = _KnnBranch(dim) if with_knn else None
        self.cross_knn = _KnnBranch(dim) if with_knn else None
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = _mlp(dim, ratio)

    def forward(self, q: Tensor, v: Tensor, self_idx: Tensor | None, cross_idx: Tensor | None) -> Tensor:
        h = self.norm1(q)
        a = self.self_attn(h)
        if self.self_knn is not None:
            a = self.self_knn(a, h, self_idx, h)
        q = q + a
        hq, hv = self.norm_q(q), self.norm_v(v)
        a = self.cross_attn(hq, hv)
        if self.cross_knn is not None:
            a = self.cross_knn(a, hv, cross_idx, hq)
        q = q + a
        return q + self.mlp(self.norm2(q))


class _DGCNNGrouper(nn.Module):
    """Partial cloud (B, N, 3) -> proxy coordinates (B, P, 3) and features (B, P, C)."""

    def __init__(self, cfg: CompletionConfig) -> None:
        super().__init__()
        c0, c1, c2, c3, c4 = cfg.grouper_dims
        g = cfg.grouper_groups
        self.k = cfg.grouper_k
        self.points = cfg.grouper_points
        self.fps_start = cfg.fps_start
        self.skip_small_norm = cfg.fps_skip_small_norm
        self.input_trans = nn.Conv1d(3, c0, 1)

        def edge_conv(cin: int, cout: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(2 * cin, cout, 1, bias=False), nn.GroupNorm(g, cout), nn.LeakyReLU(0.2)
            )

        self.layer1 = edge_conv(c0, c1)
        self.layer2 = edge_conv(c1, c2)
        self.layer3 = edge_conv(c2, c3)
        self.layer4 = edge_conv(c3, c4)

    def _edge(self, layer: nn.Module, q_xyz: Tensor, q_f: Tensor, r_xyz: Tensor, r_f: Tensor) -> Tensor:
        idx = _knn_idx(q_xyz, r_xyz, self.k)
        e = _edge_features(r_f, idx, q_f).permute(0, 3, 1, 2)  # (B, 2C, M, k)
        return layer(e).amax(dim=-1).transpose(1, 2)  # (B, M, C')

    def _fps(self, xyz: Tensor, f: Tensor, n: int) -> tuple[Tensor, Tensor]:
        idx = sample_farthest(xyz, n, start=self.fps_start, skip_small_norm=self.skip_small_norm)
        return gather_points(xyz, idx, validate=False), gather_points(f, idx, validate=False)

    def forward(self, xyz: Tensor) -> tuple[Tensor, Tensor]:
        f = self.input_trans(xyz.transpose(1, 2)).transpose(1, 2)  # (B, N, c0)
        f = self._edge(self.layer1, xyz, f, xyz, f)
        q_xyz, q_f = self._fps(xyz, f, self.points[0])
        f = self._edge(self.layer2, q_xyz, q_f, xyz, f)
        xyz = q_xyz
        f = self._edge(self.layer3, xyz, f, xyz, f)
        q_xyz, q_f = self._fps(xyz, f, self.points[1])
        f = self._edge(self.layer4, q_xyz, q_f, xyz, f)
        return q_xyz, f


def _conv_bn_act(cin: int, cout: int, norm: NormKind, groups: int, act: nn.Module) -> list[nn.Module]:
    return [nn.Conv1d(cin, cout, 1), make_norm(norm, cout, 1, groups), act]


class _Folding(nn.Module):
    """Two-stage FoldingNet: (B', C) features -> (B', 3, S) offsets around a centre."""

    def __init__(self, dim: int, step: int, hidden: tuple[int, int], norm: NormKind, groups: int) -> None:
        super().__init__()
        lin = torch.linspace(-1.0, 1.0, step)
        # seed k = (lin[k mod step], lin[k div step]); not a learned parameter, not saved.
        seed = torch.stack([lin.repeat(step), lin.repeat_interleave(step)], dim=0)  # (2, S)
        self.register_buffer("seed", seed, persistent=False)

        def fold(cin: int) -> nn.Sequential:
            h0, h1 = hidden
            return nn.Sequential(
                *_conv_bn_act(cin, h0, norm, groups, nn.ReLU()),
                *_conv_bn_act(h0, h1, norm, groups, nn.ReLU()),
                nn.Conv1d(h1, 3, 1),
            )

        self.folding1 = fold(dim + 2)
        self.folding2 = fold(dim + 3)

    def forward(self, feat: Tensor) -> Tensor:
        n, c = feat.shape
        s = self.seed.shape[1]
        f = feat[:, :, None].expand(n, c, s)
        seed = self.seed.to(feat.dtype)[None].expand(n, -1, -1)
        fd1 = self.folding1(torch.cat([seed, f], dim=1))
        return self.folding2(torch.cat([fd1, f], dim=1))


# ----------------------------------------------------------------------------- network


class CompletionNet(nn.Module):
    """forward(partial (B, N, 3) normalised) -> CompletionOutput(coarse, pred, fine).

    Inputs must already be normalised (:func:`normalize_points`); :func:`complete_points`
    wraps normalisation for metric inputs. Any N >= 1 works (FPS sizes and k clamp to N).
    """

    config_class = CompletionConfig

    def __init__(self, config: CompletionConfig) -> None:
        super().__init__()
        self.config = cfg = config
        d, norm, g = cfg.dim, cfg.norm, cfg.norm_groups
        self.grouper = _DGCNNGrouper(cfg)
        self.input_proj = nn.Sequential(
            *_conv_bn_act(cfg.grouper_dims[-1], d, norm, g, nn.LeakyReLU(0.2)), nn.Conv1d(d, d, 1)
        )
        self.encoder = nn.ModuleList(
            _EncoderBlock(d, cfg.heads, cfg.mlp_ratio, i < cfg.knn_layers) for i in range(cfg.encoder_depth)
        )
        self.query_global = self._increase_dim(d, cfg.global_dim, norm, g)
        self.coarse_pred = nn.Sequential(
            nn.Linear(cfg.global_dim, cfg.hidden_dim), nn.ReLU(), nn.Linear(cfg.hidden_dim, 3 * cfg.num_query)
        )
        self.mlp_query = nn.Sequential(
            nn.Conv1d(cfg.global_dim + 3, cfg.hidden_dim, 1), nn.LeakyReLU(0.2),
            nn.Conv1d(cfg.hidden_dim, cfg.hidden_dim, 1), nn.LeakyReLU(0.2),
            nn.Conv1d(cfg.hidden_dim, d, 1),
        )
        self.decoder = nn.ModuleList(
            _DecoderBlock(d, cfg.heads, cfg.mlp_ratio, i < cfg.knn_layers) for i in range(cfg.decoder_depth)
        )
        self.rebuild_global = self._increase_dim(d, cfg.global_dim, norm, g)
        self.reduce_map = nn.Linear(cfg.global_dim + d + 3, d)
        self.folding = _Folding(d, cfg.fold_step, cfg.fold_hidden, norm, g)

    @staticmethod
    def _increase_dim(d: int, out: int, norm: NormKind, g: int) -> nn.Sequential:
        return nn.Sequential(*_conv_bn_act(d, out, norm, g, nn.LeakyReLU(0.2)), nn.Conv1d(out, out, 1))

    def forward(self, partial: Tensor) -> CompletionOutput:
        check_points("partial", partial)
        cfg = self.config
        b = partial.shape[0]
        proxy_xyz, proxy_f = self.grouper(partial)  # (B, P, 3), (B, P, Cg)
        x = self.input_proj(proxy_f.transpose(1, 2)).transpose(1, 2)  # (B, P, d)

        enc_idx = _knn_idx(proxy_xyz, proxy_xyz, cfg.transformer_k) if cfg.knn_layers else None
        if cfg.rotary:
            cos, sin = rotary_tables(proxy_xyz, cfg.dim, cfg.rotary_voxel, cfg.rotary_origin, cfg.rotary_base)
        for i, block in enumerate(self.encoder):
            if cfg.rotary:
                x = apply_rotary(x, cos, sin)  # cumulative, on the residual stream (reference)
            x = block(x, enc_idx if i < cfg.knn_layers else None)

        g = self.query_global(x.transpose(1, 2)).amax(dim=-1)  # (B, G)
        centres = self.coarse_pred(g).view(b, cfg.num_query, 3)
        q_in = torch.cat([g[:, :, None].expand(-1, -1, cfg.num_query), centres.transpose(1, 2)], dim=1)
        q = self.mlp_query(q_in).transpose(1, 2)  # (B, Q, d)

        if cfg.knn_layers:
            self_idx = _knn_idx(centres, centres, cfg.transformer_k)
            cross_idx = _knn_idx(centres, proxy_xyz, cfg.transformer_k)
        for i, block in enumerate(self.decoder):
            use = i < cfg.knn_layers
            q = block(q, x, self_idx if use else None, cross_idx if use else None)

        g2 = self.rebuild_global(q.transpose(1, 2)).amax(dim=-1)  # (B, G)
        feat = torch.cat([g2[:, None].expand(-1, cfg.num_query, -1), q, centres], dim=-1)
        feat = self.reduce_map(feat.reshape(b * cfg.num_query, -1))
        offsets = self.folding(feat).view(b, cfg.num_query, 3, -1)
        pred = (centres[..., None] + offsets).transpose(2, 3).reshape(b, -1, 3)
        fine = torch.cat([pred, partial], dim=1) if cfg.append_input else pred
        return CompletionOutput(centres, pred, fine)


def completion_loss(
    out: CompletionOutput, gt: Tensor, *, coarse_weight: float = 1.0, fine_weight: float = 1.0
) -> dict[str, Tensor]:
    """Chamfer-L1 on the coarse centres and on the fine output, both against ``gt``.

    Args:
        out: network output (normalised frame).
        gt: (B, M, 3) complete ground truth in the SAME normalisation as the input
            (:func:`apply_normalization` with the input's c, D).

    Returns:
        {'loss', 'coarse', 'fine'}: CD-L1 = 0.5 (mean d(a->b) + mean d(b->a)), batch mean.
        ``fine`` includes the input copy when the network appends it (as stock PoinTr).
    """
    check_points("gt", gt)
    if gt.shape[0] != out.coarse.shape[0]:
        raise ValueError(f"gt batch {gt.shape[0]} != prediction batch {out.coarse.shape[0]}")
    coarse = chamfer_distance(out.coarse, gt, variant="l1")
    fine = chamfer_distance(out.fine, gt, variant="l1")
    return {"loss": coarse_weight * coarse + fine_weight * fine, "coarse": coarse, "fine": fine}


@torch.no_grad()
def complete_points(model: CompletionNet, points: Tensor) -> CompletionOutput:
    """Run completion on metric points (B, N, 3): normalise, predict, map back to metric units.

    Runs in eval mode (restoring the previous mode) without gradients.
    """
    p_hat, c, d = normalize_points(points)
    was_training = model.training
    model.eval()
    try:
        out = model(p_hat)
    finally:
        model.train(was_training)
    return CompletionOutput(*(denormalize_points(t, c, d) for t in out))
