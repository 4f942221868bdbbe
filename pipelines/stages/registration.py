"""Stage ``registration``: the scaled registration network (paper §III-D, docs/networks.md "Registration").

Trained on the frozen deformation net's outputs (the paper's second stage): per instance

* source = its observed "full points" (at most the network's ``max_source_points``, metres, camera
  frame; the variable-size set of :class:`~drpose.data.InstanceDataset`);
* target = the deformed prior S of the frozen deformation net (fed as at inference: completed
  points for the completion categories, see :mod:`pipelines.stages.deformation`);
* ground truth = the per-pixel GT NOCS of the source points, carried to the coarse points
  through the same subsampling (:func:`~drpose.models.coarse_nocs_targets`).

With ``registration.cache_targets`` the target of each training instance is computed once
(:class:`CachedTargets`) instead of every step, and so is its neighbourhood pyramid: a step builds
the sources' pyramid only and stacks the cached ones beside it (the same pyramid bit for bit,
:func:`~drpose.models.neighborhood.concat_pyramids`).

Loss: :func:`~drpose.models.registration_loss` (0.6 L_corr0 + 0.4 L_corr1 + 1e-4 entropy, plus
``registration.loss.match_weight`` times the matching loss when set).
``registration.scaling_factors: false`` is the paper's Table IV ablation: gamma is fixed at 1
(the network's ``scale_clamp`` = 0) and the correspondence loss is L_corr0 alone.

Writes ``model.pt`` (kind ``registration``, extra ``scaling_factors``, ``points``; the source-point
limits are part of its network config) and ``metrics.json`` (validation loss terms and NOCS error).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from drpose.data import collate_instances
from drpose.models import (MODEL_REGISTRY, RegistrationConfig, RegistrationNet, build_from_checkpoint,
                           coarse_nocs_targets, registration_loss)
from drpose.models.neighborhood import Pyramid, compact_pyramid, concat_pyramids
from drpose.models.registration import RegistrationLossConfig, target_pyramid
from pipelines.config import PipelineConfig, RegistrationStage
from pipelines.runner import StageContext
from pipelines.stages import MIN_POINTS, category_names, freeze, instance_dataset, load_priors, model_config
from pipelines.stages.skeleton import Checkpoint, Trained, TrainingStage, run_training, split_validation, validate
from pipelines.stages.deformation import InstancePoints, load_completion

__all__ = ["run", "network_config", "loss_config", "registration_terms", "checkpoint_extra", "Upstream",
           "CachedTargets"]


def network_config(cfg: PipelineConfig, source: str = "<config>") -> RegistrationConfig:
    """Registration net config; without scaling factors gamma is pinned to 1 (``scale_clamp`` 0)."""
    forced = {} if cfg.registration.scaling_factors else {"scale_clamp": 0.0}
    return model_config(RegistrationConfig, cfg.registration.model, "registration.model", forced, source)


def loss_config(sec: RegistrationStage) -> RegistrationLossConfig:
    """The section's ``loss`` weights; without scaling factors L_corr = L_corr0 (paper §IV-E, ablation)."""
    return sec.loss if sec.scaling_factors else sec.loss.model_copy(update={"corr0_weight": 1.0,
                                                                            "corr1_weight": 0.0})


def registration_terms(net: nn.Module, batch: dict[str, Tensor], deformed: Tensor, pyramid: Pyramid | None,
                       loss_cfg: RegistrationLossConfig) -> dict[str, Tensor]:
    """Loss terms of one batch: sources the batch's padded ``full_points`` (B, L, 3) with
    ``full_lengths`` (B,) and their GT ``full_nocs`` (B, L, 3); targets ``deformed`` (B, P, 3) NOCS,
    with their pyramid when it was built beforehand (:meth:`CachedTargets.lookup`).

    Adds ``nocs_error``: mean Euclidean distance of the predicted to the GT NOCS of the coarse
    source points (NOCS units; no gradient).
    """
    lengths = batch["full_lengths"]
    out = net(batch["full_points"], deformed, source_lengths=lengths, target_pyramid=pyramid)
    gt = coarse_nocs_targets(out, batch["full_nocs"], lengths)
    terms = dict(registration_loss(out, gt, loss_cfg))
    with torch.no_grad():
        mask = out.source_mask
        err = (out.nocs - gt).norm(dim=-1)
        terms["nocs_error"] = (err * mask).sum() / mask.sum().clamp(min=1)
    return terms


class Upstream(nn.Module):
    """The frozen first stage: batch -> deformed prior (B, P, 3) NOCS, as at inference."""

    def __init__(self, feed: InstancePoints, deform: nn.Module, priors: Tensor):
        super().__init__()
        self.feed, self.deform = feed, deform
        self.register_buffer("priors", priors, persistent=False)

    @torch.no_grad()
    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        cat = batch["category"]
        self.deform.eval()
        return self.deform(self.feed(batch), self.priors[cat], cat).deformed


class CachedTargets(nn.Module):
    """:class:`Upstream` computed once per training sample (``registration.cache_targets``).

    The target of sample i is the upstream output for ``dataset[i]`` of an un-augmented,
    never-advanced (epoch 0) copy of the training set, so it is a function of i alone:
    a resumed run fills the same values as an uninterrupted one. Missing samples of a batch
    are computed together on first use. ``forward(batch) -> (B, P, 3)``.

    With ``network`` (the registration net's config) each target's neighbourhood pyramid is
    kept too (:func:`~drpose.models.neighborhood.compact_pyramid`: about 110 KB for a
    1024-point target of the `small` preset), and :meth:`lookup` returns the batch's.
    """

    def __init__(self, upstream: Upstream, dataset: Any, batch_size: int, network: RegistrationConfig | None = None):
        super().__init__()
        self.upstream, self.dataset, self.batch_size = upstream, dataset, max(1, int(batch_size))
        self.network = network
        self.cache: dict[int, Tensor] = {}
        self.pyramids: dict[int, Pyramid] = {}

    @torch.no_grad()
    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        samples = [int(i) for i in batch["sample"].tolist()]
        missing = sorted(set(samples) - set(self.cache))
        dev = batch["points"].device
        for lo in range(0, len(missing), self.batch_size):
            part = missing[lo:lo + self.batch_size]
            b = collate_instances([self.dataset[i] for i in part])
            out = self.upstream({k: v.to(dev) for k, v in b.items()})
            for i, t in zip(part, out):
                self.cache[i] = t.clone()
                if self.network is not None:
                    self.pyramids[i] = compact_pyramid(target_pyramid(self.cache[i][None], self.network))
        return torch.stack([self.cache[i] for i in samples])

    def lookup(self, batch: dict[str, Tensor]) -> tuple[Tensor, Pyramid | None]:
        """The batch's targets (B, P, 3) and, with ``network``, their stacked pyramid (else None)."""
        targets = self(batch)
        if self.network is None:
            return targets, None
        return targets, concat_pyramids([self.pyramids[int(i)] for i in batch["sample"].tolist()])


def frozen_upstream(inputs: dict[str, Path], names: list[str], dev: torch.device) -> Upstream:
    """The trained prior, completion and deformation of a run (``inputs``: stage -> folder) as one
    frozen :class:`Upstream`, in the run's category order ``names``."""
    completion, _ = load_completion(inputs["completion"], dev)
    deform, dckpt = build_from_checkpoint(inputs["deformation"] / "model.pt", MODEL_REGISTRY, dev,
                                          kind="deformation")
    comp_cats = list(dckpt["extra"].get("completion_categories", []))
    feed = InstancePoints(completion, [names.index(c) for c in comp_cats if c in names])
    priors = load_priors(inputs["prior"] / "priors.pt", names, dev)
    return Upstream(feed, freeze(deform), priors).to(dev)


def checkpoint_extra(cfg: PipelineConfig) -> dict[str, Any]:
    """What ``model.pt`` of a registration net records for the estimator."""
    sec = cfg.registration
    return {"scaling_factors": sec.scaling_factors, "points": cfg.deformation.points}


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.registration
    names = category_names(cfg)
    dev = ctx.device
    net_cfg = network_config(cfg)
    loss_cfg = loss_config(sec)

    upstream = frozen_upstream(ctx.inputs, names, dev)

    min_points = max(MIN_POINTS, net_cfg.min_source_points)
    opts = dict(n_points=cfg.deformation.points, n_model_points=16, max_source_points=net_cfg.max_source_points,
                min_points=min_points)
    train_ds = instance_dataset(ctx, sec.split, augment=sec.augment, **opts)

    def targets(b: dict[str, Tensor]) -> tuple[Tensor, Pyramid | None]:
        return upstream(b), None

    if sec.cache_targets:
        targets = CachedTargets(upstream, instance_dataset(ctx, sec.split, augment=False, **opts),
                                sec.train.batch_size, net_cfg).lookup
    val = split_validation(ctx, sec, lambda net, b: registration_terms(net, b, upstream(b), None, loss_cfg),
                           **opts)

    def report(t: Trained) -> tuple[dict, dict]:
        v = validate(t.model, val) if val else None  # of the final weights (best.pt may predate the last validation)
        return ({"scaling_factors": sec.scaling_factors, "samples": train_ds.category_counts(), "val": v},
                {"scaling_factors": sec.scaling_factors, "steps": t.result.step, "weights": t.weights,
                 "samples": len(train_ds), "val_nocs_error": (v or {}).get("nocs_error")})

    return run_training(ctx, TrainingStage(
        build=lambda: RegistrationNet(net_cfg), train_set=train_ds, val=val, report=report,
        losses=lambda net, b: registration_terms(net, b, *targets(b), loss_cfg),
        checkpoints=[Checkpoint("model.pt", "registration", net_cfg, checkpoint_extra(cfg))]),
        progress=progress)
