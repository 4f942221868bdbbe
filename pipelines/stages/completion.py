"""Stage ``completion``: train the PoinTr-variant completion network (docs/networks.md, "Completion").

Training pairs come from :class:`~drpose.data.InstanceDataset`: the observed points
(``completion.points`` of them, metres) normalised by their centroid c and bounding-sphere
diameter D, and the instance's complete model points posed into the camera frame and
normalised with the same (c, D) (``complete_points``; our choice, docs/pipeline.md "Stages":
DR-Pose's own ground truth was never published). Loss: CD-L1 on the coarse centres and on the fine
output (:func:`~drpose.models.completion_loss`), as stock PoinTr. Only instances of
``completion.enabled_categories`` are used (default bottle, bowl, camera, can; laptop and mug
skip completion, paper §IV-E).

Writes ``model.pt`` (kind ``completion``, extra ``categories``), or, when no category of the
run is enabled, only ``disabled.json`` (the deformation then gets raw points everywhere).
"""
from __future__ import annotations

from typing import Any

import torch

from drpose.geometry import chamfer_distance
from drpose.models import CompletionConfig, CompletionNet, apply_normalization, completion_loss
from pipelines.config import PipelineConfig
from pipelines.runner import StageContext
from pipelines.stages import category_names, instance_dataset, model_config, select_categories, write_stage_json
from pipelines.stages.skeleton import Checkpoint, Trained, TrainingStage, run_training, split_validation

__all__ = ["run", "network_config", "enabled_categories", "DISABLED"]

DISABLED = "disabled.json"


def network_config(cfg: PipelineConfig, source: str = "<config>") -> CompletionConfig:
    return model_config(CompletionConfig, cfg.completion.model, "completion.model", None, source)


def enabled_categories(cfg: PipelineConfig) -> list[str]:
    """``completion.enabled_categories`` among the run's categories (see :func:`select_categories`)."""
    return select_categories(cfg.completion.enabled_categories, category_names(cfg), "completion.enabled_categories")


def _losses(net: CompletionNet, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    partial = apply_normalization(batch["points"], batch["norm_center"], batch["norm_scale"])
    return completion_loss(net(partial), batch["complete_points"])


def _val_terms(net: CompletionNet, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-instance CD-L1 (B,) of the fine, coarse and predicted points to the complete GT."""
    out = net(apply_normalization(batch["points"], batch["norm_center"], batch["norm_scale"]))
    return {k: chamfer_distance(getattr(out, k), batch["complete_points"], variant="l1", reduction="none")
            for k in ("fine", "coarse", "pred")}


def _val_total(means: dict[str, float]) -> dict[str, float]:
    return {"loss": means["coarse"] + means["fine"], **means}  # the training loss's two terms


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.completion
    enabled = enabled_categories(cfg)
    if not enabled:
        write_stage_json(ctx, DISABLED, {"enabled_categories": [], "reason": "no category of the run is in "
                                         "completion.enabled_categories"})
        ctx.log("disabled", categories=category_names(cfg))
        return {"enabled_categories": [], "trained": False}
    net_cfg = network_config(cfg)
    opts = dict(n_points=sec.points, n_model_points=sec.points, max_source_points=max(sec.points, 1), categories=enabled)
    train_ds = instance_dataset(ctx, sec.split, augment=sec.augment, **opts)
    val = split_validation(ctx, sec, _val_terms, _val_total, **opts)

    def report(t: Trained) -> tuple[dict, dict]:
        last_val = t.result.last_val
        return ({"enabled_categories": enabled, "samples": train_ds.category_counts(), "val": last_val},
                {"enabled_categories": enabled, "trained": True, "steps": t.result.step, "weights": t.weights,
                 "samples": len(train_ds), "val_cd_l1_pred": (last_val or {}).get("pred")})

    return run_training(ctx, TrainingStage(
        build=lambda: CompletionNet(net_cfg), train_set=train_ds, losses=_losses, val=val, report=report,
        checkpoints=[Checkpoint("model.pt", "completion", net_cfg, {"categories": enabled, "points": sec.points})]),
        progress=progress)
