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
``points``), and for the final weights ``metrics.json`` and ``chamfer.md`` with the Chamfer
tables (x 1e-3 per category, the paper's Table II) of the deformed prior beside the undeformed
category prior, and the relative reduction, on two instance sets:

* ``chamfer_val``: ``val_split`` (held-out meshes: generalisation); its deformed table is
  also ``chamfer``, the key :func:`read_chamfer` and the ablation table read;
* ``chamfer_train``: at most ``val_max`` evenly spaced, un-augmented instances of ``split``
  (the meshes trained on: whether the net fits at all).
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
from drpose.utils.io import write_text_atomic
from pipelines.config import PipelineConfig
from pipelines.runner import StageContext
from pipelines.stages import (StageError, category_names, evenly_spaced, freeze, instance_dataset, load_priors,
                              model_config, select_categories)
from pipelines.stages.skeleton import (Checkpoint, TermsFn, Trained, TrainingStage, Validation, run_training,
                                       split_validation, validate)

__all__ = ["run", "network_config", "completion_categories", "load_completion", "InstancePoints",
           "instance_points", "inputs", "deformation_terms", "chamfer_report", "relative_reduction", "fit_subset",
           "split_chamfer", "render_chamfer_splits", "read_chamfer"]


def network_config(cfg: PipelineConfig, source: str = "<config>") -> DeformationConfig:
    """Deformation net config with one output head per run category (and, with a deformation
    basis, ``prior_points`` = ``prior.points``)."""
    forced: dict[str, Any] = {"num_categories": len(category_names(cfg))}
    if cfg.deformation.model.overrides.get("basis_rank") or DeformationConfig.PRESETS.get(
            cfg.deformation.model.preset, {}).get("basis_rank"):
        forced["prior_points"] = cfg.prior.points
    return model_config(DeformationConfig, cfg.deformation.model, "deformation.model", forced, source)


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


# Keys of :func:`chamfer_report` that are tables; the others are the mean loss terms.
TABLE_KEYS = ("table", "prior", "reduction_pct")


def chamfer_report(deform: DeformationNet, feed: InstancePoints, priors: Tensor, val: Validation,
                   names: Sequence[str]) -> dict[str, Any]:
    """Chamfer tables (x 1e-3 per category, SPD's CD-L2) vs the complete GT model points over
    ``val``'s instances: ``table`` of the deformed priors, ``prior`` of the undeformed category
    priors, ``reduction_pct`` (:func:`relative_reduction`), plus the mean loss terms
    (``loss``, ``chamfer``, ``delta``)."""
    deformed, undeformed, ids = [], [], []

    def terms(net: nn.Module, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        cat, gt = batch["category"], batch["model_points"]
        out = net(feed(batch), priors[cat], cat)
        deformed.extend(chamfer_distance(out.deformed, gt, variant="l2", reduction="none").tolist())
        undeformed.extend(chamfer_distance(priors[cat], gt, variant="l2", reduction="none").tolist())
        ids.extend((cat + 1).tolist())
        return deformation_loss(out, gt)

    means = validate(deform, replace(val, terms=terms, total=dict))
    ids_np = np.asarray(ids, np.int64)
    table = chamfer_table(np.asarray(deformed), ids_np, list(names))
    prior = chamfer_table(np.asarray(undeformed), ids_np, list(names))
    return {"table": table, "prior": prior, "reduction_pct": relative_reduction(table, prior), **means}


def relative_reduction(deformed: dict[str, Any], prior: dict[str, Any]) -> dict[str, Any]:
    """100 (1 - deformed / prior) per category and of the means, for two :func:`chamfer_table`
    outputs over the same instances: positive = the deformation helps. None where either is
    missing or the prior's CD is 0."""
    def pct(d: Optional[float], p: Optional[float]) -> Optional[float]:
        return None if d is None or p is None or p <= 0 else 100.0 * (1.0 - d / p)

    per = {n: pct(v, prior["per_class"].get(n)) for n, v in deformed["per_class"].items()}
    return {"per_class": per, "mean": pct(deformed["mean"], prior["mean"])}


def fit_subset(ctx: StageContext, sec: Any, terms: TermsFn, **opts: Any) -> Validation:
    """The training split as a validation set: a fresh, un-augmented dataset of ``sec.split``
    (``opts`` as for :func:`~pipelines.stages.instance_dataset`), at most ``sec.val_max``
    evenly spaced instances, in batches of ``sec.train.batch_size``.

    Fresh so that its samples are epoch 0's (per-sample RNG ``[seed, 0, index]``), whatever
    epoch the training set reached: the same instances and points on every call.
    """
    ds = instance_dataset(ctx, sec.split, augment=False, **opts)
    return Validation(ds, evenly_spaced(len(ds), sec.val_max), sec.train.batch_size, terms)


def split_chamfer(report: Optional[dict[str, Any]], split: str, val: Optional[Validation]) -> Optional[dict]:
    """The metrics.json entry of one split from its :func:`chamfer_report` (None without one):
    ``split``, ``instances`` (evaluated) of ``available``, ``deformed`` / ``prior`` tables,
    ``reduction_pct`` and the mean loss ``terms``."""
    if report is None or val is None:
        return None
    return {"split": split, "instances": len(val.indices), "available": len(val.dataset),
            "deformed": report["table"], "prior": report["prior"], "reduction_pct": report["reduction_pct"],
            "terms": {k: v for k, v in report.items() if k not in TABLE_KEYS}}


def _cells(entry: dict[str, Any], name: Optional[str]) -> list[str]:
    """n, deformed, prior, reduction % of one split entry for category ``name`` (None: the mean)."""
    def get(t: dict[str, Any]) -> Optional[float]:
        return t["mean"] if name is None else t["per_class"].get(name)

    n = entry["instances"] if name is None else entry["deformed"]["count"].get(name, 0)
    d, p, r = get(entry["deformed"]), get(entry["prior"]), get(entry["reduction_pct"])
    return [str(n), *("n/a" if v is None else f"{v:.2f}" for v in (d, p)), "n/a" if r is None else f"{r:+.1f}"]


def render_chamfer_splits(entries: Sequence[Optional[dict[str, Any]]], names: Sequence[str]) -> str:
    """chamfer.md: a row per category then ``mean``; for each :func:`split_chamfer` entry (None
    ones skipped) the columns n (instances), deformed, prior (CD x 1e-3) and reduction (%)."""
    entries = [e for e in entries if e]
    cols = ("n", "deformed", "prior", "reduction %")
    lines = ["# Deformation: Chamfer distance of the deformed vs the undeformed prior", "",
             "CD-L2 (×10⁻³) to the complete model points, final weights; reduction = 100 (1 − deformed / prior); "
             "mean = over categories. " + "; ".join(
                 f"`{e['split']}`: {e['instances']} of {e['available']} instances" for e in entries)
             + " (un-augmented, evenly spaced).", "",
             "| category | " + " | ".join(f"{e['split']} {c}" for e in entries for c in cols) + " |",
             "|---|" + "---:|" * (len(cols) * len(entries))]
    for n in [*names, None]:
        lines.append(f"| {n or 'mean'} | " + " | ".join(c for e in entries for c in _cells(e, n)) + " |")
    return "\n".join(lines) + "\n"


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    cfg, sec = ctx.cfg, ctx.cfg.deformation
    names = category_names(cfg)
    net_cfg = network_config(cfg)
    comp_cats, feed, priors = inputs(ctx)
    opts = dict(n_points=sec.points, n_model_points=priors.shape[1], max_source_points=sec.points)
    train_ds = instance_dataset(ctx, sec.split, augment=sec.augment, **opts)
    terms = deformation_terms(feed, priors)
    val = split_validation(ctx, sec, terms, **opts)
    fit = fit_subset(ctx, sec, terms, **opts)  # the same table on training instances: fit vs generalisation

    def report(t: Trained) -> tuple[dict, dict]:
        r = chamfer_report(t.model, feed, priors, val, names) if val else None
        on_val = split_chamfer(r, sec.val_split, val)
        on_train = split_chamfer(chamfer_report(t.model, feed, priors, fit, names), sec.split, fit)
        write_text_atomic(ctx.stage_dir / "chamfer.md", render_chamfer_splits([on_val, on_train], names))
        metrics = {"completion_categories": comp_cats, "samples": train_ds.category_counts(),
                   "val": on_val and on_val["terms"], "chamfer": r["table"] if r else None,
                   "chamfer_val": on_val, "chamfer_train": on_train}
        return metrics, {"completion_categories": comp_cats, "steps": t.result.step, "weights": t.weights,
                         "samples": len(train_ds), "chamfer_mean": r["table"]["mean"] if r else None,
                         "chamfer_train_mean": on_train["deformed"]["mean"]}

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
