"""DR-Pose scaled registration network (reference spec sections 1.5 and 4; paper section 3.3).

Per instance the network takes the observed points (source, metres, camera frame) and
the deformed prior (target, NOCS units) and predicts, for every coarse source point, a
soft correspondence A over the coarse target points, its NOCS coordinate
NOCS_i = gamma_i * sum_j A_ij t_j and the per-point scaling factor gamma_i.

Pipeline: multi-scale neighbourhoods (:mod:`.neighborhood`) -> shared KPFCN to the coarse
level (:mod:`.kpconv`) -> sinusoidal position code added once -> self then cross attention
(:mod:`.transformer`) -> scale branch (gamma) and projected dot-product similarity ->
row softmax.

Choices that differ from the reference (all documented in docs/networks.md):
- the source is centred at its mean and divided by its bounding-box diagonal before the
  backbone (``source_normalization="center_scale"``), so the same KPConv radii and grids
  mean the same relative neighbourhood on both clouds (NOCS objects have diagonal 1).
  Returned coarse and matched points are metric again;
- instance norm per cloud (``norm="cloud"``) so an instance's result does not depend on
  its batch-mates; ``norm="stacked"`` reproduces the reference;
- KPConv divides by the number of real neighbours.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal, NamedTuple

import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import Tensor, nn

from drpose.utils.config import StrictModel

from .common import PresetConfig
from .kpconv import KPFCN
from .neighborhood import (
    MIN_RADIUS_TO_GRID,
    Pyramid,
    build_pyramid,
    carry_to_layer,
    layer_grids,
    layer_radii,
    nearest_raw_index,
    segment_ids,
)
from .transformer import CoarseTransformer, sinusoidal_encoding

__all__ = [
    "RegistrationConfig",
    "RegistrationLossConfig",
    "RegistrationBatch",
    "RegistrationOutput",
    "RegistrationNet",
    "prepare_registration_batch",
    "coarse_nocs_targets",
    "correspondence_loss",
    "matching_loss",
    "assignment_entropy",
    "registration_loss",
    "REGISTRATION_PRESETS",
]


REGISTRATION_PRESETS: dict[str, dict[str, Any]] = {
    # Reference sizes: 15 kernel points, r 0.0125 doubling, grids 0.01/0.02/0.04, 30
    # neighbours, 4 layers, coarse layer 2, d 528, 4 heads, LeakyReLU 0.1.
    "paper": {},
    # Trains on 2 CPU cores; bigger radii because its clouds are sparser.
    "small": dict(
        num_layers=3,
        coarse_layer=1,
        first_feats_dim=32,
        max_neighbors=16,
        base_radius=0.05,
        base_grid=0.04,
        d_model=64,
        num_heads=4,
        global_dim=128,
        scale_hidden=[64, 32],
        # ⟨f_s, f_t⟩/d of 64-d features stays near uniform for long; a learnt scale sharpens A.
        learn_temperature=True,
    ),
}


class RegistrationConfig(PresetConfig):
    """Sizes of the registration network; the defaults are the ``paper`` preset (the
    reference network), ``preset('small')`` trains on a 2-core CPU."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = REGISTRATION_PRESETS

    # KPFCN backbone
    num_kernel_points: int = Field(15, ge=1)
    kernel_shell_radius: float = Field(0.66, gt=0.0, le=1.0, description="kernel shell / conv radius")
    kernel_extent: float = Field(0.8, gt=0.0, description="influence extent / conv radius")
    base_radius: float = Field(0.0125, gt=0.0, description="layer-0 conv radius; doubles per layer")
    base_grid: float = Field(0.01, gt=0.0, description="voxel layer 0 -> 1; doubles per layer")
    num_layers: int = Field(4, ge=1)
    coarse_layer: int = Field(2, ge=0)
    max_neighbors: int = Field(30, ge=1)
    first_feats_dim: int = Field(256, ge=8)
    leaky_slope: float = Field(0.1, ge=0.0)
    norm: Literal["cloud", "stacked"] = "cloud"
    # transformer
    d_model: int = Field(528, ge=6)
    num_heads: int = Field(4, ge=1)
    layer_types: list[Literal["self", "cross"]] = Field(default_factory=lambda: ["self", "cross"])
    pe_voxel: float = Field(0.01, gt=0.0)
    pe_origin: tuple[float, float, float] = (-1.7, -1.8, 0.25)
    pe_temperature: float = Field(10000.0, gt=1.0)
    # heads
    global_dim: int = Field(1024, ge=1)
    scale_hidden: list[int] = Field(default_factory=lambda: [512, 256])
    scale_clamp: float = Field(0.4, ge=0.0, lt=0.5, description="|gamma - 1| bound")
    learn_temperature: bool = Field(
        False, description="learn a global logit scale exp(tau), tau starting at 0 (the reference has none)"
    )
    # inputs
    source_normalization: Literal["center_scale", "center", "none"] = "center_scale"
    min_source_points: int = Field(32, ge=1)

    @model_validator(mode="after")
    def _check(self) -> RegistrationConfig:
        if self.coarse_layer >= self.num_layers:
            raise ValueError(f"coarse_layer ({self.coarse_layer}) must be < num_layers ({self.num_layers})")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        if self.first_feats_dim % 8:
            raise ValueError(f"first_feats_dim ({self.first_feats_dim}) must be a multiple of 8")
        if self.num_layers > 1 and not self.base_radius > MIN_RADIUS_TO_GRID * self.base_grid:
            raise ValueError(
                f"base_radius ({self.base_radius}) must exceed sqrt(3)/2 * base_grid ({self.base_grid})"
            )
        if any(h < 1 for h in self.scale_hidden):
            raise ValueError("scale_hidden sizes must be >= 1")
        return self

    @property
    def radii(self) -> list[float]:
        return layer_radii(self.base_radius, self.num_layers)

    @property
    def grids(self) -> list[float]:
        return layer_grids(self.base_grid, self.num_layers)


class RegistrationLossConfig(StrictModel):
    """Paper weights: L = w_corr (w0 L_corr0 + w1 L_corr1) + w_entropy L_entropy (+ w_match L_match,
    off in the paper)."""

    corr0_weight: float = Field(0.6, ge=0.0, description="lambda2: NOCS before the scaling factors")
    corr1_weight: float = Field(0.4, ge=0.0, description="lambda3: NOCS after the scaling factors")
    corr_weight: float = Field(1.0, ge=0.0, description="lambda4")
    entropy_weight: float = Field(1e-4, ge=0.0, description="lambda5")
    beta: float = Field(0.1, gt=0.0, description="quadratic/linear switch of the correspondence loss")
    match_weight: float = Field(
        0.0, ge=0.0, description="weight of the matching loss -log A_ij* (j* = target point nearest the GT "
        "NOCS; not in the paper, Lepard-style supervision of A)"
    )


@dataclass(frozen=True)
class RegistrationBatch:
    """Network input after neighbourhood preprocessing (can be built in a data worker).

    Clouds are stacked sources first, then targets: [src_0..src_{B-1}, tgt_0..tgt_{B-1}].

    Attributes:
        pyramid: multi-scale neighbourhoods of the (normalised) sources and the targets.
        source_raw: (sum Ns, 3) raw metric source points, stacked.
        source_lengths, target_lengths: (B,) long.
        source_center: (B, 3), source_scale: (B,): normalised = (raw - center) / scale.
        coarse_layer: pyramid layer of the coarse points.
        target_raw: (sum Mt, 3) the targets as given when they require grad (joint training),
            else None. The neighbourhoods never depend on it; the coarse targets in A @ P do.
    """

    pyramid: Pyramid
    source_raw: Tensor
    source_lengths: Tensor
    target_lengths: Tensor
    source_center: Tensor
    source_scale: Tensor
    coarse_layer: int
    target_raw: Tensor | None = None

    @property
    def num_instances(self) -> int:
        return int(self.source_lengths.numel())

    def to(self, device: torch.device | str) -> RegistrationBatch:
        return replace(
            self,
            pyramid=self.pyramid.to(device),
            source_raw=self.source_raw.to(device),
            source_lengths=self.source_lengths.to(device),
            target_lengths=self.target_lengths.to(device),
            source_center=self.source_center.to(device),
            source_scale=self.source_scale.to(device),
            target_raw=None if self.target_raw is None else self.target_raw.to(device),
        )


class RegistrationOutput(NamedTuple):
    """Batched network output, padded to the largest instance (masks mark real rows).

    Attributes:
        source_points: (B, N, 3) coarse source points, metres (camera frame).
        source_mask: (B, N) bool.
        target_points: (B, M, 3) coarse target points, NOCS units.
        target_mask: (B, M) bool.
        assignment: (B, N, M) A, row-softmax over the instance's targets (0 on padding).
        log_assignment: (B, N, M) log A (-inf on padded targets).
        gamma: (B, N) scaling factors 1 + clamp(sigmoid(z) - 0.5, +-scale_clamp).
        nocs_unscaled: (B, N, 3) A @ target_points (rows sum to 1).
        nocs: (B, N, 3) gamma * nocs_unscaled (rows of gamma*A sum to gamma).
        matched_points: (B, N, 3) raw observed point paired with each coarse point, metres
            (nearest raw point through the pooling hops, as the reference).
        matched_index: (B, N) long index of that point in the instance's input (-1 on padding).
        batch: the prepared input (for :func:`coarse_nocs_targets`).
    """

    source_points: Tensor
    source_mask: Tensor
    target_points: Tensor
    target_mask: Tensor
    assignment: Tensor
    log_assignment: Tensor
    gamma: Tensor
    nocs_unscaled: Tensor
    nocs: Tensor
    matched_points: Tensor
    matched_index: Tensor
    batch: RegistrationBatch

    @property
    def num_instances(self) -> int:
        return self.source_points.shape[0]

    def instance(self, i: int) -> dict[str, Tensor]:
        """Unpadded tensors of instance ``i``: points (Nc,3), nocs (Nc,3), assignment
        (Nc,Mt), gamma (Nc,), matched_points (Nc,3), matched_index (Nc,), target_points (Mt,3), ...
        """
        n = int(self.source_mask[i].sum())
        m = int(self.target_mask[i].sum())
        return {
            "source_points": self.source_points[i, :n],
            "nocs": self.nocs[i, :n],
            "nocs_unscaled": self.nocs_unscaled[i, :n],
            "gamma": self.gamma[i, :n],
            "assignment": self.assignment[i, :n, :m],
            "matched_points": self.matched_points[i, :n],
            "matched_index": self.matched_index[i, :n],
            "target_points": self.target_points[i, :m],
        }


def _stack_clouds(x: Tensor | Sequence[Tensor], lengths: Tensor | None, name: str) -> tuple[Tensor, Tensor]:
    """Accept a list of (Ni, 3), a (B, N, 3) tensor, or (sum Ni, 3) with lengths -> stacked, lengths."""
    if isinstance(x, Tensor):
        if x.dim() == 3:
            if lengths is not None:
                raise ValueError(f"{name}: lengths must be None for a (B, N, 3) tensor")
            b, n, _ = x.shape
            lengths = torch.full((b,), n, dtype=torch.long, device=x.device)
            x = x.reshape(b * n, x.shape[-1])
        elif x.dim() == 2 and lengths is None:
            lengths = torch.tensor([x.shape[0]], device=x.device)
        elif x.dim() != 2:
            raise ValueError(f"{name} must be (N, 3), (B, N, 3) or a list of (Ni, 3), got {tuple(x.shape)}")
        pts = x
    else:
        clouds = list(x)
        if not clouds or not all(isinstance(c, Tensor) and c.dim() == 2 for c in clouds):
            raise ValueError(f"{name} must be a non-empty list of (Ni, 3) tensors")
        if lengths is not None:
            raise ValueError(f"{name}: lengths must be None for a list of clouds")
        pts = torch.cat(clouds, 0)
        lengths = torch.tensor([c.shape[0] for c in clouds], device=pts.device)
    if pts.shape[-1] != 3 or not pts.is_floating_point():
        raise ValueError(f"{name} must hold float xyz points (last dim 3), got {pts.dtype} {tuple(pts.shape)}")
    lengths = torch.as_tensor(lengths, device=pts.device).long()
    if lengths.dim() != 1 or int(lengths.sum()) != pts.shape[0]:
        raise ValueError(f"{name}: lengths {lengths.tolist()} do not sum to {pts.shape[0]} points")
    if not bool(torch.isfinite(pts).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return pts, lengths


def _normalise_source(pts: Tensor, lengths: Tensor, mode: str) -> tuple[Tensor, Tensor]:
    """Per-cloud centre (B, 3) and scale (B,) of the stacked source clouds."""
    b = lengths.numel()
    seg = segment_ids(lengths)
    if mode == "none":
        return pts.new_zeros(b, 3), pts.new_ones(b)
    center = pts.new_zeros(b, 3).index_add_(0, seg, pts) / lengths[:, None].to(pts.dtype)
    if mode == "center":
        return center, pts.new_ones(b)
    idx = seg[:, None].expand(-1, 3)
    lo = pts.new_full((b, 3), math.inf).scatter_reduce(0, idx, pts, "amin")
    hi = pts.new_full((b, 3), -math.inf).scatter_reduce(0, idx, pts, "amax")
    scale = (hi - lo).norm(dim=1)  # bounding-box diagonal of the observed points
    bad = (scale <= 1e-9).nonzero().flatten().tolist()
    if bad:
        raise ValueError(f"source clouds {bad} are degenerate (all points coincide); cannot normalise")
    return center, scale


def prepare_registration_batch(
    source: Tensor | Sequence[Tensor],
    target: Tensor | Sequence[Tensor],
    config: RegistrationConfig,
    *,
    source_lengths: Tensor | None = None,
    target_lengths: Tensor | None = None,
) -> RegistrationBatch:
    """Stack, normalise and build the neighbourhood pyramid (runs on the points' device).

    Args:
        source: observed points per instance, metres: list of (Ni, 3), (B, N, 3), or
            stacked (sum Ni, 3) with ``source_lengths``. Each Ni >= config.min_source_points.
        target: deformed prior per instance, NOCS units, same forms (e.g. (B, 1024, 3)).
        config: network config (radii, grids, neighbours, normalisation).

    Returns:
        :class:`RegistrationBatch`.
    """
    src, sl = _stack_clouds(source, source_lengths, "source")
    tgt, tl = _stack_clouds(target, target_lengths, "target")
    if sl.numel() != tl.numel():
        raise ValueError(f"{sl.numel()} source clouds but {tl.numel()} target clouds")
    if src.device != tgt.device:
        raise ValueError(f"source on {src.device} but target on {tgt.device}")
    small = (sl < config.min_source_points).nonzero().flatten().tolist()
    if small:
        raise ValueError(
            f"source clouds {small} have fewer than {config.min_source_points} points ({sl[small].tolist()})"
        )
    if int(tl.min()) < 1:
        raise ValueError(f"every target cloud needs points, got lengths {tl.tolist()}")
    src = src.detach()
    target_raw = tgt.to(src.dtype) if tgt.requires_grad else None  # a differentiable prior (joint training)
    tgt = tgt.detach().to(src.dtype)
    center, scale = _normalise_source(src, sl, config.source_normalization)
    seg = segment_ids(sl)
    src_n = (src - center[seg]) / scale[seg, None]
    pyr = build_pyramid(
        torch.cat([src_n, tgt], 0),
        torch.cat([sl, tl]),
        radii=config.radii,
        grids=config.grids,
        max_neighbors=config.max_neighbors,
        upsample_from=config.coarse_layer,
    )
    return RegistrationBatch(pyr, src, sl, tl, center, scale, config.coarse_layer, target_raw)


def _pad(flat: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """(sum Ni, C) stacked rows -> (B, max Ni, C) zero-padded and (B, max Ni) bool mask."""
    b = lengths.numel()
    n = int(lengths.max())
    seg = segment_ids(lengths)
    offsets = torch.cumsum(lengths, 0) - lengths
    pos = torch.arange(flat.shape[0], device=flat.device) - offsets[seg]
    out = flat.new_zeros(b, n, *flat.shape[1:])
    out[seg, pos] = flat
    mask = torch.zeros(b, n, dtype=torch.bool, device=flat.device)
    mask[seg, pos] = True
    return out, mask


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """(B, N, C), (B, N) -> (B, C) mean over the real rows."""
    w = mask.to(x.dtype)[..., None]
    return (x * w).sum(1) / w.sum(1).clamp(min=1.0)


def _mlp(sizes: Sequence[int], final_relu: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if final_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class RegistrationNet(nn.Module):
    """Scaled registration network: coarse correspondences, NOCS and scaling factors.

    Example::

        net = RegistrationNet(RegistrationConfig.preset("small"))
        out = net([obs0, obs1], [prior0, prior1])     # (Ni, 3) metres, (1024, 3) NOCS
        gt = coarse_nocs_targets(out, [nocs0, nocs1])  # per-raw-point GT NOCS
        losses = registration_loss(out, gt)          # losses["loss"] is the total
    """

    config_class = RegistrationConfig

    def __init__(self, config: RegistrationConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else RegistrationConfig.preset("paper")
        d, g = cfg.d_model, cfg.global_dim
        self.backbone = KPFCN(
            in_dim=1,
            first_dim=cfg.first_feats_dim,
            out_dim=d,
            radii=cfg.radii,
            coarse_layer=cfg.coarse_layer,
            num_kernel_points=cfg.num_kernel_points,
            shell_radius=cfg.kernel_shell_radius,
            extent_ratio=cfg.kernel_extent,
            slope=cfg.leaky_slope,
            norm=cfg.norm,
        )
        self.coarse_transformer = CoarseTransformer(d, cfg.num_heads, cfg.layer_types)
        self.inst_global = _mlp([d, d, g], final_relu=True)
        self.category_global = _mlp([d, d, g], final_relu=True)
        self.scale_net = _mlp([d + 2 * g, *cfg.scale_hidden, 1], final_relu=False)
        self.mlp_s = nn.Linear(d, d)
        self.mlp_t = nn.Linear(d, d)
        if cfg.learn_temperature:
            self.log_logit_scale = nn.Parameter(torch.zeros(()))

    def prepare(
        self,
        source: Tensor | Sequence[Tensor],
        target: Tensor | Sequence[Tensor],
        *,
        source_lengths: Tensor | None = None,
        target_lengths: Tensor | None = None,
    ) -> RegistrationBatch:
        """:func:`prepare_registration_batch` with this network's config."""
        return prepare_registration_batch(
            source, target, self.config, source_lengths=source_lengths, target_lengths=target_lengths
        )

    def forward(
        self,
        source: Tensor | Sequence[Tensor] | RegistrationBatch,
        target: Tensor | Sequence[Tensor] | None = None,
        *,
        source_lengths: Tensor | None = None,
        target_lengths: Tensor | None = None,
    ) -> RegistrationOutput:
        """Run on raw clouds (see :func:`prepare_registration_batch`) or a prepared batch."""
        if isinstance(source, RegistrationBatch):
            if target is not None:
                raise ValueError("pass either a RegistrationBatch or source and target clouds")
            batch = source
        else:
            if target is None:
                raise ValueError("target clouds are required")
            batch = self.prepare(source, target, source_lengths=source_lengths, target_lengths=target_lengths)
        return self.forward_batch(batch)

    def forward_batch(self, batch: RegistrationBatch) -> RegistrationOutput:
        cfg = self.config
        param = self.mlp_s.weight
        pyr = batch.pyramid
        if pyr.points[0].device != param.device:
            raise ValueError(f"inputs are on {pyr.points[0].device} but the network on {param.device}")
        if pyr.num_layers != cfg.num_layers or batch.coarse_layer != cfg.coarse_layer:
            raise ValueError(
                f"batch was prepared for {pyr.num_layers} layers / coarse layer {batch.coarse_layer}, "
                f"the network has {cfg.num_layers} / {cfg.coarse_layer}"
            )
        dt = param.dtype
        if pyr.points[0].dtype != dt:
            pyr = replace(pyr, points=[p.to(dt) for p in pyr.points])
        b = batch.num_instances
        cl = cfg.coarse_layer
        d = cfg.d_model

        feats = self.backbone(pyr.points[0].new_ones(pyr.points[0].shape[0], 1), pyr)  # (Nc, d)
        lens = pyr.lengths[cl]
        src_len, tgt_len = lens[:b], lens[b:]
        ns = int(src_len.sum())
        pts = pyr.points[cl]
        pe = dict(voxel=cfg.pe_voxel, origin=cfg.pe_origin, temperature=cfg.pe_temperature)
        # Position code on the coordinates the backbone saw (normalised source, NOCS target).
        feats = feats + sinusoidal_encoding(pts, d, **pe)
        src_f, src_mask = _pad(feats[:ns], src_len)
        tgt_f, tgt_mask = _pad(feats[ns:], tgt_len)
        src_f, tgt_f = self.coarse_transformer(src_f, tgt_f, src_mask, tgt_mask)

        # Scale branch on the features before the final projections.
        g_inst = _masked_mean(self.inst_global(src_f), src_mask)  # (B, G)
        g_cat = _masked_mean(self.category_global(tgt_f), tgt_mask)
        n = src_f.shape[1]
        per_point = [src_f, g_inst[:, None].expand(-1, n, -1), g_cat[:, None].expand(-1, n, -1)]
        z = self.scale_net(torch.cat(per_point, -1))  # (B, N, 1)
        sigma = torch.sigmoid(z.squeeze(-1)) - 0.5
        gamma = 1.0 + sigma.clamp(-cfg.scale_clamp, cfg.scale_clamp)

        fs = self.mlp_s(src_f) / math.sqrt(d)
        ft = self.mlp_t(tgt_f) / math.sqrt(d)
        logits = fs @ ft.transpose(1, 2)
        if cfg.learn_temperature:
            logits = logits * self.log_logit_scale.exp()
        logits = logits.masked_fill(~tgt_mask[:, None, :], -math.inf)
        log_a = F.log_softmax(logits, dim=-1)
        a = log_a.exp()
        tgt_coarse = pts[ns:]
        if batch.target_raw is not None:  # same barycentres, differentiable in the given targets
            raw = batch.target_raw.to(dt)
            full = torch.cat([raw.new_zeros(batch.source_raw.shape[0], 3), raw], 0)
            tgt_coarse = carry_to_layer(pyr, full, cl, keep_grad=True)[ns:]
        tgt_pts, _ = _pad(tgt_coarse, tgt_len)
        nocs0 = a @ tgt_pts
        nocs = gamma[..., None] * nocs0

        # Back to metres: barycentres commute with the affine normalisation.
        seg = segment_ids(src_len)
        src_metric = pts[:ns] * batch.source_scale[seg, None].to(dt) + batch.source_center[seg].to(dt)
        src_pts, _ = _pad(src_metric, src_len)
        raw_idx = nearest_raw_index(pyr, cl)[:ns]  # into the stacked raw sources
        offsets = torch.cumsum(batch.source_lengths, 0) - batch.source_lengths
        local, _ = _pad((raw_idx - offsets[seg])[:, None], src_len)
        matched, _ = _pad(batch.source_raw[raw_idx].to(dt), src_len)
        keep = src_mask[..., None]
        return RegistrationOutput(
            source_points=src_pts,
            source_mask=src_mask,
            target_points=tgt_pts,
            target_mask=tgt_mask,
            assignment=a * keep,
            log_assignment=log_a,
            gamma=gamma * src_mask,
            nocs_unscaled=nocs0 * keep,
            nocs=nocs * keep,
            matched_points=matched,
            matched_index=local[..., 0].masked_fill(~src_mask, -1),
            batch=batch,
        )


def coarse_nocs_targets(
    output: RegistrationOutput | RegistrationBatch,
    source_nocs: Tensor | Sequence[Tensor],
) -> Tensor:
    """Ground-truth NOCS of the coarse source points, through the same subsampling.

    Each coarse point is a nested voxel barycentre of raw points; its GT is the same
    nested barycentre of the raw points' GT NOCS (:func:`.neighborhood.carry_to_layer`).

    Args:
        output: network output (or the prepared batch) of these clouds.
        source_nocs: GT NOCS of every raw source point, in input order: list of (Ni, 3),
            (B, N, 3) or stacked (sum Ni, 3).

    Returns:
        (B, N, 3) padded like ``output.nocs`` (zeros on padding). No gradient.
    """
    batch = output.batch if isinstance(output, RegistrationOutput) else output
    if isinstance(source_nocs, Tensor) and source_nocs.dim() == 2:
        vals, lens = _stack_clouds(source_nocs, batch.source_lengths, "source_nocs")
    else:
        vals, lens = _stack_clouds(source_nocs, None, "source_nocs")
    if not torch.equal(lens.cpu(), batch.source_lengths.cpu()):
        raise ValueError(f"source_nocs lengths {lens.tolist()} differ from the source's {batch.source_lengths.tolist()}")
    pyr = batch.pyramid
    vals = vals.detach().to(device=pyr.points[0].device, dtype=pyr.points[0].dtype)
    n_tgt = pyr.points[0].shape[0] - vals.shape[0]
    full = torch.cat([vals, vals.new_zeros(n_tgt, 3)], 0)
    layer = batch.coarse_layer
    coarse = carry_to_layer(pyr, full, layer)
    b = batch.num_instances
    src_len = pyr.lengths[layer][:b]
    out, _ = _pad(coarse[: int(src_len.sum())], src_len)
    return out


def correspondence_loss(pred: Tensor, gt: Tensor, mask: Tensor, beta: float = 0.1) -> Tensor:
    """Paper's L_corr: per coordinate e = |x - y|, e^2/(2 beta) if e <= beta else e - beta/2
    (beta = 0.1: 5 e^2 and e - 0.05); summed over xyz, averaged over an instance's points,
    then over instances.

    Args:
        pred, gt: (B, N, 3); mask: (B, N) bool real points.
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
    """Mean row entropy -sum_j A_ij log A_ij of the soft assignment (log A may hold -inf)."""
    finite = torch.isfinite(log_assignment)
    log_a = log_assignment.masked_fill(~finite, 0.0)
    ent = -(log_a.exp() * log_a * finite).sum(-1)
    return _instance_mean(ent, mask)


def _instance_mean(per_point: Tensor, mask: Tensor) -> Tensor:
    w = mask.to(per_point.dtype)
    per_inst = (per_point * w).sum(1) / w.sum(1).clamp(min=1.0)
    return per_inst.mean()


def registration_loss(
    output: RegistrationOutput, coarse_gt: Tensor, config: RegistrationLossConfig | None = None
) -> dict[str, Tensor]:
    """DR-Pose registration loss.

    L_corr0 on A @ P (before the scaling factors), L_corr1 on gamma * A @ P (after),
    L = corr_weight * (0.6 L_corr0 + 0.4 L_corr1) + 1e-4 * entropy(A) with the paper's
    weights.

    Args:
        output: network output.
        coarse_gt: (B, N, 3) GT NOCS of the coarse source points
            (:func:`coarse_nocs_targets`).

    Returns:
        dict with ``loss`` (the total), ``corr0``, ``corr1``, ``corr`` and ``entropy`` (scalars).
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
