"""Stage ``completion``: train the PoinTr-variant completion network (spec §1.3, §2.5).

Training pairs come from :class:`~drpose.data.InstanceDataset`: the observed points
(``completion.points`` of them, metres) normalised by their centroid c and bounding-sphere
diameter D, and the instance's complete model points posed into the camera frame and
normalised with the same (c, D) (``complete_points``; the spec's "plausible choice": DR-Pose's
own ground truth was never published). Loss: CD-L1 on the coarse centres and on the fine
output (:func:`~drpose.models.completion_loss`), as stock PoinTr. Only instances of
``completion.enabled_categories`` are used (default bottle, bowl, camera, can; laptop and mug
skip completion, paper §4.4).

Writes ``model.pt`` (kind ``completion``, extra ``categories``), or, when no category of the
run is enabled, only ``disabled.json`` (the deformation then gets raw points everywhere).
"""
from __future__ import annotations

from typing import Any

import torch

from drpose.geometry import chamfer_distance
from drpose.models import CompletionConfig, CompletionNet, apply_normalization, completion_loss, save_checkpoint
from pipelines.config import PipelineConfig
from pipelines.runner import StageContext
from pipelines.stages import (category_names, evenly_spaced, finalize_weights, instance_dataset, iterate_batches,
                              model_config, select_categories, train_stage, write_stage_json)

__all__ = ["run", "network_config", "enabled_categories", "DISABLED"]

DISABLED = "disabled.json"


def network_config(cfg: PipelineConfig, source: str = "<config>") -> CompletionConfig:
    return model_config(CompletionConfig, cfg.completion.model, "completion.model", None, source)


def enabled_categories(cfg: PipelineConfig) -> list[str]:
    """``completion.enabled_categories`` among the run's categories (see :func:`select_categories`)."""
    return select_categories(cfg.completion.enabled_categories, category_names(cfg), "completion.enabled_categories")


def _losses(net, batch) -> dict[str, torch.Tensor]:
    partial = apply_normalization(batch["points"], batch["norm_center"], batch["norm_scale"])
    return completion_loss(net(partial), batch["complete_points"])


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.completion
    enabled = enabled_categories(cfg)
    if not enabled:
        write_stage_json(ctx, DISABLED, {"enabled_categories": [], "reason": "no category of the run is in "
                                         "completion.enabled_categories"})
        ctx.log("disabled", categories=category_names(cfg))
        return {"enabled_categories": [], "trained": False}
    net_cfg = network_config(cfg)
    opts = dict(n_points=sec.points, n_model_points=sec.points, n_full_points=max(sec.points, 1), categories=enabled)
    train_ds = instance_dataset(ctx, sec.split, augment=sec.augment, **opts)

    val_fn = None
    if sec.val_split is not None:
        val_ds = instance_dataset(ctx, sec.val_split, augment=False, **opts)
        val_idx = evenly_spaced(len(val_ds), sec.val_max)
        if val_idx:
            def val_fn(model: CompletionNet) -> dict[str, float]:
                dev = next(model.parameters()).device
                sums: dict[str, float] = {}
                for batch in iterate_batches(val_ds, val_idx, sec.train.batch_size, dev):
                    partial = apply_normalization(batch["points"], batch["norm_center"], batch["norm_scale"])
                    out = model(partial)
                    n = len(partial)
                    per = {"fine": chamfer_distance(out.fine, batch["complete_points"], variant="l1", reduction="none"),
                           "coarse": chamfer_distance(out.coarse, batch["complete_points"], variant="l1",
                                                      reduction="none"),
                           "pred": chamfer_distance(out.pred, batch["complete_points"], variant="l1",
                                                    reduction="none")}
                    for k, v in per.items():
                        sums[k] = sums.get(k, 0.0) + float(v.sum())
                    sums["n"] = sums.get("n", 0.0) + n
                n = sums.pop("n")
                means = {k: v / n for k, v in sums.items()}
                return {"loss": means["coarse"] + means["fine"], **means}

    torch.manual_seed(cfg.seed)
    model = CompletionNet(net_cfg)

    def loss_fn(net, batch):
        out = _losses(net, batch)
        return out["loss"], {"coarse": out["coarse"], "fine": out["fine"]}

    result = train_stage(ctx, model, loss_fn, train_ds, val_fn=val_fn, progress=progress)
    if not ctx.is_main:
        return {}
    model = model.cpu()
    which = finalize_weights(model, ctx.stage_dir, val_fn is not None)
    save_checkpoint(ctx.stage_dir / "model.pt", model, net_cfg, "completion",
                    extra={"categories": enabled, "points": sec.points, "weights": which, "step": result.step})
    metrics = {"train": result.summary(), "weights": which, "enabled_categories": enabled,
               "samples": train_ds.category_counts(), "val": result.last_val}
    write_stage_json(ctx, "metrics.json", metrics)
    return {"enabled_categories": enabled, "trained": True, "steps": result.step, "weights": which,
            "samples": len(train_ds), "val_cd_l1_pred": (result.last_val or {}).get("pred")}
