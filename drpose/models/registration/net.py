"""The scaled registration network: KPFCN to the coarse level, position code, self/cross
attention, scale-factor head and soft assignment (docs/networks.md, Registration; paper §III-D)."""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ..kpconv import KPFCN
from ..neighborhood import Pyramid, carry_to_layer, nearest_raw_index, segment_ids
from ..transformer import CoarseTransformer, sinusoidal_encoding
from .batch import RegistrationBatch, pad_stacked, prepare_registration_batch
from .config import RegistrationConfig
from .heads import GlobalFeature, ScaleHead, SoftAssignment

__all__ = ["RegistrationOutput", "RegistrationNet"]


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
        batch: the prepared input (for :func:`~drpose.models.registration.coarse_nocs_targets`).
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


def coarse_target_points(batch: RegistrationBatch, pyr: Pyramid, num_source: int) -> Tensor:
    """(sum Mc, 3) coarse target points, NOCS; differentiable in ``batch.target_raw`` when given
    (the same barycentres as ``pyr.points[coarse_layer]``). ``num_source``: coarse source rows."""
    cl = batch.coarse_layer
    if batch.target_raw is None:
        return pyr.points[cl][num_source:]
    raw = batch.target_raw.to(pyr.points[cl].dtype)
    full = torch.cat([raw.new_zeros(batch.source_raw.shape[0], 3), raw], 0)
    return carry_to_layer(pyr, full, cl, keep_grad=True)[num_source:]


def matched_raw_points(batch: RegistrationBatch, pyr: Pyramid, src_len: Tensor) -> tuple[Tensor, Tensor]:
    """Raw observed point paired with each coarse source point (nearest through the pooling hops).

    Args:
        src_len: (B,) coarse source points per instance.

    Returns:
        (B, N, 3) matched points, metres, and (B, N, 1) long index into the instance's input
        (zero-padded).
    """
    ns = int(src_len.sum())
    seg = segment_ids(src_len)
    raw_idx = nearest_raw_index(pyr, batch.coarse_layer)[:ns]  # into the stacked raw sources
    offsets = torch.cumsum(batch.source_lengths, 0) - batch.source_lengths
    local, _ = pad_stacked((raw_idx - offsets[seg])[:, None], src_len)
    matched, _ = pad_stacked(batch.source_raw[raw_idx].to(pyr.points[0].dtype), src_len)
    return matched, local


class RegistrationNet(nn.Module):
    """Scaled registration network: coarse correspondences, NOCS and scaling factors.

    Example::

        net = RegistrationNet(RegistrationConfig.preset("small"))
        src, lengths = pad_clouds([obs0, obs1])          # (Ni, 3) metres -> (2, N, 3), (2,)
        out = net(src, priors, source_lengths=lengths)   # priors (2, 1024, 3) NOCS
        gt = coarse_nocs_targets(out, pad_clouds([nocs0, nocs1])[0], lengths)  # per-raw-point GT NOCS
        losses = registration_loss(out, gt)              # losses["loss"] is the total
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
        # Scale branch; the names are the checkpoint's.
        self.inst_global = GlobalFeature(d, g)
        self.category_global = GlobalFeature(d, g)
        self.scale_net = ScaleHead(d + 2 * g, cfg.scale_hidden, cfg.scale_clamp)
        # Similarity: projections W_s, W_t (and tau) here, the softmax in a parameter-free head.
        self.mlp_s = nn.Linear(d, d)
        self.mlp_t = nn.Linear(d, d)
        self.soft_assignment = SoftAssignment()
        if cfg.learn_temperature:
            self.log_logit_scale = nn.Parameter(torch.zeros(()))

    def prepare(
        self,
        source: Tensor,
        target: Tensor,
        *,
        source_lengths: Tensor | None = None,
        target_lengths: Tensor | None = None,
        target_pyramid: Pyramid | None = None,
    ) -> RegistrationBatch:
        """:func:`~drpose.models.registration.prepare_registration_batch` with this network's config."""
        return prepare_registration_batch(
            source, target, self.config, source_lengths=source_lengths, target_lengths=target_lengths,
            target_pyramid=target_pyramid,
        )

    def forward(
        self,
        source: Tensor | RegistrationBatch,
        target: Tensor | None = None,
        *,
        source_lengths: Tensor | None = None,
        target_lengths: Tensor | None = None,
        target_pyramid: Pyramid | None = None,
    ) -> RegistrationOutput:
        """Run on padded clouds or a prepared batch.

        Args:
            source: (B, N, 3) observed points, metres, padded past ``source_lengths``; or a
                :class:`RegistrationBatch` (then nothing else).
            target: (B, M, 3) deformed priors, NOCS, padded past ``target_lengths``.
            source_lengths, target_lengths: (B,) int64, or None (all points real). See
                :func:`~drpose.models.registration.prepare_registration_batch`; lists of
                (Ni, 3): :func:`~drpose.models.registration.pad_clouds`.
            target_pyramid: the targets' pyramid built beforehand
                (:func:`~drpose.models.registration.target_pyramid`), e.g. once per cached target.
        """
        if isinstance(source, RegistrationBatch):
            if target is not None or source_lengths is not None or target_lengths is not None or \
                    target_pyramid is not None:
                raise ValueError("pass either a RegistrationBatch or source and target clouds")
            batch = source
        else:
            if target is None:
                raise ValueError("target clouds are required")
            batch = self.prepare(source, target, source_lengths=source_lengths, target_lengths=target_lengths,
                                 target_pyramid=target_pyramid)
        return self.forward_batch(batch)

    def _checked_pyramid(self, batch: RegistrationBatch) -> Pyramid:
        """The batch's pyramid, checked against this network and in its dtype."""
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
        if pyr.points[0].dtype != param.dtype:
            pyr = replace(pyr, points=[p.to(param.dtype) for p in pyr.points])
        return pyr

    def forward_batch(self, batch: RegistrationBatch) -> RegistrationOutput:
        """Run on a prepared batch; see :class:`RegistrationOutput` for the shapes."""
        cfg = self.config
        pyr = self._checked_pyramid(batch)
        b, cl, d = batch.num_instances, cfg.coarse_layer, cfg.d_model

        feats = self.backbone(pyr.points[0].new_ones(pyr.points[0].shape[0], 1), pyr)  # (Nc, d)
        lens = pyr.lengths[cl]
        src_len, tgt_len = lens[:b], lens[b:]
        ns = int(src_len.sum())
        pts = pyr.points[cl]
        pe = dict(voxel=cfg.pe_voxel, origin=cfg.pe_origin, temperature=cfg.pe_temperature)
        # Position code on the coordinates the backbone saw (normalised source, NOCS target).
        feats = feats + sinusoidal_encoding(pts, d, **pe)
        src_f, src_mask = pad_stacked(feats[:ns], src_len)
        tgt_f, tgt_mask = pad_stacked(feats[ns:], tgt_len)
        src_f, tgt_f = self.coarse_transformer(src_f, tgt_f, src_mask, tgt_mask)

        # Scale branch on the features before the final projections.
        gamma = self.scale_net(src_f, self.inst_global(src_f, src_mask), self.category_global(tgt_f, tgt_mask))
        log_a = self.soft_assignment(
            self.mlp_s(src_f), self.mlp_t(tgt_f), tgt_mask, self.log_logit_scale if cfg.learn_temperature else None
        )
        a = log_a.exp()
        tgt_pts, _ = pad_stacked(coarse_target_points(batch, pyr, ns), tgt_len)
        nocs0 = a @ tgt_pts
        nocs = gamma[..., None] * nocs0

        # Back to metres: barycentres commute with the affine normalisation.
        seg = segment_ids(src_len)
        src_metric = pts[:ns] * batch.source_scale[seg, None].to(pts.dtype) + batch.source_center[seg].to(pts.dtype)
        src_pts, _ = pad_stacked(src_metric, src_len)
        matched, local = matched_raw_points(batch, pyr, src_len)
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
