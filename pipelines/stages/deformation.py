"""Stage ``deformation``: the completion-aided prior deformation network (paper §III-C, docs/networks.md).

Trained with the frozen completion network's outputs, as the paper's cascade: per instance the
deformation net sees

* for ``deformation.completion_categories`` (default bottle, bowl, camera, can): the
  completion net's ``fine`` output -- its predicted points plus the copy of the observed
  points it appends -- de-normalised back to metres (docs/pipeline.md, "Stages");
* for the others (laptop, mug): the raw observed points.

Instances of both kinds share a batch by cyclic ``wrap`` padding of the shorter (raw) point
sets to the completed length (as the reference resamples: duplicates do not change PointNet++'s
max-pooled ball features). The prior is ``prior/priors.pt`` of the instance's category; the
loss is :func:`~drpose.models.deformation_loss` (5 CD-L2 + 0.01 mean |D|) against the complete
GT model points (``prior.points`` of them, NOCS).

Writes ``model.pt`` (kind ``deformation``, extra ``completion_categories``, ``categories``,
``points``) and ``metrics.json`` with the validation Chamfer table (x 1e-3 per category, the
paper's Table II) of the final weights.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from drpose.eval.report import chamfer_table
from drpose.geometry import chamfer_distance
from drpose.models import (MODEL_REGISTRY, CompletionNet, DeformationConfig, DeformationNet, apply_normalization,
                           build_from_checkpoint, deformation_loss, denormalize_points)
from drpose.utils.config import ConfigError
from pipelines.config import PipelineConfig
from pipelines.runner import StageContext
from pipelines.stages import (StageError, category_names, freeze, instance_dataset, load_priors, model_config,
                              select_categories)
from pipelines.stages.skeleton import (Checkpoint, TermsFn, Trained, TrainingStage, Validation, run_training,
                                       split_validation, validate)

__all__ = ["run", "network_config", "completion_categories", "load_completion", "InstancePoints",
           "instance_points", "inputs", "deformation_terms", "chamfer_report", "read_chamfer"]


def network_config(cfg: PipelineConfig, source: str = "<config>") -> DeformationConfig:
    """Deformation net config with one output head per run category."""
    return model_config(DeformationConfig, cfg.deformation.model, "deformation.model",
                        {"num_categories": len(category_names(cfg))}, source)


def completion_categories(cfg: PipelineConfig, trained: Sequence[str], source: str = "<config>") -> list[str]:
    """Categories whose deformation input is completed: ``deformation.completion_categories``
    among the run's categories (see :func:`~pipelines.stages.select_categories`). Each must be
    one the completion net was ``trained`` on (``completion.enabled_categories``); a run
    category listed without a trained completion is an error naming both keys.
    """
    names = category_names(cfg)
    cats = select_categories(cfg.deformation.completion_categories, names,
                             f"{source}: deformation.completion_categories")
    untrained = [c for c in cats if c not in trained]
    if untrained:
        raise ConfigError(f"{source}: deformation.completion_categories: {untrained} are not completed by the "
                          f"completion net (completion.enabled_categories gives {list(trained)}); add them there "
                          "or remove them here")
    return cats


def load_completion(completion_dir: Path, device: torch.device) -> tuple[Optional[CompletionNet], list[str]]:
    """The frozen completion net of a run and the categories it was trained on (None, [] when disabled)."""
    path = Path(completion_dir) / "model.pt"
    if not path.exists():
        if (Path(completion_dir) / "disabled.json").exists():
            return None, []
        raise StageError(f"{path}: missing (and no disabled.json): the completion stage did not finish")
    net, ckpt = build_from_checkpoint(path, MODEL_REGISTRY, device, kind="completion")
    return freeze(net), list(ckpt["extra"].get("categories", []))


class InstancePoints(nn.Module):
    """Deformation input of a batch: observed points, or for completion categories the frozen
    completion net's de-normalised ``fine`` output (see the module docstring).

    ``forward(batch) -> (B, N', 3)`` metres; N' = completed length when any instance of the batch
    is completed (raw sets wrap-padded), else the observed length. No gradient.
    """

    def __init__(self, completion: Optional[CompletionNet], category_ids: Sequence[int]):
        super().__init__()
        self.completion = completion
        self.register_buffer("ids", torch.as_tensor(list(category_ids), dtype=torch.long), persistent=False)

    @torch.no_grad()
    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        return instance_points(batch["points"], batch["category"], batch["norm_center"], batch["norm_scale"],
                               self.completion, self.ids)


@torch.no_grad()
def instance_points(points: Tensor, category: Tensor, center: Tensor, scale: Tensor,
                    completion: Optional[CompletionNet], ids: Tensor) -> Tensor:
    """points (B,N,3) metres, category (B,) 0-based, center (B,3)/scale (B,) their normalisation,
    ids (K,) completion categories -> (B, N', 3) deformation input (see :class:`InstancePoints`)."""
    if completion is None or ids.numel() == 0:
        return points
    use = torch.isin(category, ids.to(category.device))
    if not bool(use.any()):
        return points
    c, d = center[use], scale[use]
    was = completion.training
    completion.eval()
    try:
        fine = completion(apply_normalization(points[use], c, d)).fine
    finally:
        completion.train(was)
    fine = denormalize_points(fine, c, d).to(points.dtype)
    n = fine.shape[1]
    out = points[:, torch.arange(n, device=points.device) % points.shape[1]].clone()  # wrap padding
    out[use] = fine
    return out


def inputs(ctx: StageContext) -> tuple[list[str], InstancePoints, Tensor]:
    """What the deformation net is trained on besides the data: the completion categories, the
    frozen completion feed and the (C, P, 3) priors, all on ``ctx.device``."""
    names = category_names(ctx.cfg)
    completion, trained = load_completion(ctx.inputs["completion"], ctx.device)
    comp_cats = completion_categories(ctx.cfg, trained)
    feed = InstancePoints(completion, [names.index(c) for c in comp_cats]).to(ctx.device)
    return comp_cats, feed, load_priors(ctx.inputs["prior"] / "priors.pt", names, ctx.device)


def deformation_terms(feed: InstancePoints, priors: Tensor) -> TermsFn:
    """(net, batch) -> :func:`~drpose.models.deformation_loss` of the batch (``loss``, ``chamfer``, ``delta``)."""
    def terms(net: nn.Module, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        cat = batch["category"]
        return deformation_loss(net(feed(batch), priors[cat], cat), batch["model_points"])

    return terms


def chamfer_report(deform: DeformationNet, feed: InstancePoints, priors: Tensor, val: Validation,
                   names: Sequence[str]) -> dict[str, Any]:
    """Chamfer table (x 1e-3 per category, SPD's CD-L2) of the deformed priors vs the complete
    GT model points over ``val``'s instances, plus the mean loss terms."""
    vals, ids = [], []

    def terms(net: nn.Module, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        cat = batch["category"]
        out = net(feed(batch), priors[cat], cat)
        vals.extend(chamfer_distance(out.deformed, batch["model_points"], variant="l2", reduction="none").tolist())
        ids.extend((cat + 1).tolist())
        return deformation_loss(out, batch["model_points"])

    means = validate(deform, replace(val, terms=terms, total=dict))
    return {"table": chamfer_table(np.asarray(vals), np.asarray(ids, np.int64), list(names)), **means}


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.deformation
    names = category_names(cfg)
    net_cfg = network_config(cfg)
    comp_cats, feed, priors = inputs(ctx)
    opts = dict(n_points=sec.points, n_model_points=priors.shape[1], max_source_points=sec.points)
    train_ds = instance_dataset(ctx, sec.split, augment=sec.augment, **opts)
    terms = deformation_terms(feed, priors)
    val = split_validation(ctx, sec, terms, **opts)

    def report(t: Trained) -> tuple[dict, dict]:
        r = chamfer_report(t.model, feed, priors, val, names) if val else None
        metrics = {"completion_categories": comp_cats, "samples": train_ds.category_counts(),
                   "val": r and {k: v for k, v in r.items() if k != "table"}, "chamfer": r["table"] if r else None}
        return metrics, {"completion_categories": comp_cats, "steps": t.result.step, "weights": t.weights,
                         "samples": len(train_ds), "chamfer_mean": r["table"]["mean"] if r else None}

    extra = {"completion_categories": comp_cats, "categories": names, "points": sec.points}
    return run_training(ctx, TrainingStage(
        build=lambda: DeformationNet(net_cfg), train_set=train_ds, losses=terms, val=val, report=report,
        checkpoints=[Checkpoint("model.pt", "deformation", net_cfg, extra)]), progress=progress)


def read_chamfer(stage_dir: Path) -> Optional[dict]:
    """The validation Chamfer table a deformation stage wrote (None when it had no val split)."""
    try:
        return json.loads((Path(stage_dir) / "metrics.json").read_text()).get("chamfer")
    except (OSError, json.JSONDecodeError):
        return None
