"""Stage ``deformation``: the completion-aided prior deformation network (paper §3.2, spec §1.3-1.4).

Trained with the frozen completion network's outputs, as the paper's cascade: per instance the
deformation net sees

* for ``deformation.completion_categories`` (default bottle, bowl, camera, can): the
  completion net's ``fine`` output -- its predicted points plus the copy of the observed
  points it appends -- de-normalised back to metres (spec §1.3, the CAMERA25 rule);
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
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from drpose.eval.report import chamfer_table
from drpose.geometry import chamfer_distance
from drpose.models import (MODEL_REGISTRY, CompletionNet, DeformationConfig, DeformationNet, apply_normalization,
                           build_from_checkpoint, deformation_loss, denormalize_points, save_checkpoint)
from drpose.utils.config import ConfigError
from pipelines.config import PipelineConfig
from pipelines.runner import StageContext
from pipelines.stages import (StageError, category_names, evenly_spaced, select_categories, finalize_weights, freeze, instance_dataset,
                              iterate_batches, load_priors, model_config, train_stage, write_stage_json)

__all__ = ["run", "network_config", "completion_categories", "load_completion", "InstancePoints",
           "instance_points", "chamfer_report"]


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


def chamfer_report(deform: DeformationNet, feed: InstancePoints, priors: Tensor, dataset: Any,
                   indices: Sequence[int], batch_size: int, names: Sequence[str]) -> dict[str, Any]:
    """Chamfer table (x 1e-3 per category, SPD's CD-L2) of the deformed priors vs the complete
    GT model points over ``dataset[indices]``, plus the mean loss terms."""
    dev = priors.device
    vals, ids, sums, n = [], [], {"loss": 0.0, "chamfer": 0.0, "delta": 0.0}, 0
    was = deform.training
    deform.eval()
    try:
        with torch.no_grad():
            for batch in iterate_batches(dataset, indices, batch_size, dev):
                cat = batch["category"]
                out = deform(feed(batch), priors[cat], cat)
                cd = chamfer_distance(out.deformed, batch["model_points"], variant="l2", reduction="none")
                vals += cd.tolist()
                ids += (cat + 1).tolist()
                terms = deformation_loss(out, batch["model_points"])
                for k in sums:
                    sums[k] += float(terms[k]) * len(cat)
                n += len(cat)
    finally:
        deform.train(was)
    return {"table": chamfer_table(np.asarray(vals), np.asarray(ids, np.int64), list(names)),
            **{k: v / max(n, 1) for k, v in sums.items()}}


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.deformation
    names = category_names(cfg)
    net_cfg = network_config(cfg)
    dev = ctx.device
    completion, trained = load_completion(ctx.inputs["completion"], dev)
    comp_cats = completion_categories(cfg, trained)
    feed = InstancePoints(completion, [names.index(c) for c in comp_cats]).to(dev)
    priors = load_priors(ctx.inputs["prior"] / "priors.pt", names, dev)
    opts = dict(n_points=sec.points, n_model_points=priors.shape[1], n_full_points=sec.points)
    train_ds = instance_dataset(ctx, sec.split, augment=sec.augment, **opts)

    val_fn = None
    val_ds, val_idx = None, []
    if sec.val_split is not None:
        val_ds = instance_dataset(ctx, sec.val_split, augment=False, **opts)
        val_idx = evenly_spaced(len(val_ds), sec.val_max)
        if val_idx:
            def val_fn(model: DeformationNet) -> dict[str, float]:
                r = chamfer_report(model, feed, priors, val_ds, val_idx, sec.train.batch_size, names)
                return {"loss": r["loss"], "chamfer": r["chamfer"], "delta": r["delta"]}

    torch.manual_seed(cfg.seed)
    model = DeformationNet(net_cfg)

    def loss_fn(net, batch):
        cat = batch["category"]
        out = deformation_loss(net(feed(batch), priors[cat], cat), batch["model_points"])
        return out["loss"], {"chamfer": out["chamfer"], "delta": out["delta"]}

    result = train_stage(ctx, model, loss_fn, train_ds, val_fn=val_fn, progress=progress)
    if not ctx.is_main:
        return {}
    which = finalize_weights(model, ctx.stage_dir, val_fn is not None)
    extra = {"completion_categories": comp_cats, "categories": names, "points": sec.points, "weights": which,
             "step": result.step}
    save_checkpoint(ctx.stage_dir / "model.pt", model, net_cfg, "deformation", extra=extra)
    report = chamfer_report(model, feed, priors, val_ds, val_idx, sec.train.batch_size, names) if val_idx else None
    metrics = {"train": result.summary(), "weights": which, "completion_categories": comp_cats,
               "samples": train_ds.category_counts(), "val": report and {k: v for k, v in report.items()
                                                                         if k != "table"},
               "chamfer": report["table"] if report else None}
    write_stage_json(ctx, "metrics.json", metrics)
    return {"completion_categories": comp_cats, "steps": result.step, "weights": which, "samples": len(train_ds),
            "chamfer_mean": report["table"]["mean"] if report else None}


def read_chamfer(stage_dir: Path) -> Optional[dict]:
    """The validation Chamfer table a deformation stage wrote (None when it had no val split)."""
    try:
        return json.loads((Path(stage_dir) / "metrics.json").read_text()).get("chamfer")
    except (OSError, json.JSONDecodeError):
        return None
