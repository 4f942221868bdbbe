"""The ablation's joint single-stage baseline (paper Table I): bodies of its ``deformation`` and
``registration`` stages (:func:`pipelines.ablate.run_ablation` puts them in the registry).

The deformation and registration nets are trained together by one optimiser on the summed
losses (``deformation`` + ``registration``; ``ablate.joint_train`` over the deformation stage's
recipe, SGPA-style), on the deformation stage's data and inputs. The registration loss reaches
the deformation net through the coarse target points of A @ P (barycentres of the deformed
prior); the registration's neighbourhoods are built from the detached prior, as neighbourhoods
are discrete (docs/pipeline.md, "Ablations").

The deformation stage writes ``model.pt`` (the deformation net, kind ``deformation``) and
``joint_registration.pt`` (the registration net, kind ``registration``), both with extra
``joint: true``; the registration stage copies the latter to its ``model.pt``.
"""
from __future__ import annotations

import os
import shutil
from typing import Any

from torch import Tensor, nn

from drpose.models import DeformationNet, RegistrationNet, coarse_nocs_targets, deformation_loss, registration_loss
from pipelines.runner import StageContext
from pipelines.stages import MIN_POINTS, StageError, category_names, instance_dataset
from pipelines.stages import deformation as deformation_stage
from pipelines.stages import registration as registration_stage
from pipelines.stages.skeleton import Checkpoint, TermsFn, Trained, TrainingStage, run_training, split_validation

__all__ = ["JOINT_REGISTRATION", "JointNet", "joint_terms", "joint_deformation_stage", "joint_registration_stage"]

JOINT_REGISTRATION = "joint_registration.pt"


class JointNet(nn.Module):
    """Deformation and registration nets behind one forward, so DDP sees one module."""

    def __init__(self, deformation: DeformationNet, registration: RegistrationNet):
        super().__init__()
        self.deformation, self.registration = deformation, registration

    def forward(self, points: Tensor, prior: Tensor, category: Tensor, sources: Tensor,
                source_lengths: Tensor | None = None):
        """``sources`` (B, L, 3) padded registration sources with ``source_lengths`` (B,) (None: all L real)."""
        d = self.deformation(points, prior, category)
        return d, self.registration(sources, d.deformed, source_lengths=source_lengths)


def joint_terms(feed: nn.Module, priors: Tensor, reg_loss_cfg: Any) -> TermsFn:
    """(net, batch) -> ``loss`` = ``deformation`` + ``registration`` loss, with ``chamfer`` and ``corr``."""
    def terms(net: nn.Module, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        cat = batch["category"]
        lengths = batch["full_lengths"]
        d, r = net(feed(batch), priors[cat], cat, batch["full_points"], lengths)
        dl = deformation_loss(d, batch["model_points"])
        rl = registration_loss(r, coarse_nocs_targets(r, batch["full_nocs"], lengths), reg_loss_cfg)
        return {"loss": dl["loss"] + rl["loss"], "deformation": dl["loss"], "registration": rl["loss"],
                "chamfer": dl["chamfer"], "corr": rl["corr"]}

    return terms


def _deformation_part(net: JointNet) -> nn.Module:
    return net.deformation


def _registration_part(net: JointNet) -> nn.Module:
    return net.registration


def joint_deformation_stage(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    """``deformation`` body of the joint variant: trains both nets (see the module docstring)."""
    cfg = ctx.cfg
    dsec = cfg.deformation  # its train is the ablate.joint_train recipe (pipelines.ablate.variant_config)
    names = category_names(cfg)
    d_cfg, r_cfg = deformation_stage.network_config(cfg), registration_stage.network_config(cfg)
    comp_cats, feed, priors = deformation_stage.inputs(ctx)
    terms = joint_terms(feed, priors, registration_stage.loss_config(cfg.registration))
    min_points = max(MIN_POINTS, r_cfg.min_source_points)
    opts = dict(n_points=dsec.points, n_model_points=priors.shape[1], max_source_points=r_cfg.max_source_points,
                min_points=min_points)
    train_ds = instance_dataset(ctx, dsec.split, augment=dsec.augment, **opts)
    val = split_validation(ctx, dsec, terms, **opts)

    def report(t: Trained) -> tuple[dict, dict]:
        r = deformation_stage.chamfer_report(t.model.deformation, feed, priors, val, names) if val else None
        return ({"joint": True, "val": t.result.last_val, "chamfer": r["table"] if r else None},
                {"joint": True, "steps": t.result.step, "weights": t.weights,
                 "chamfer_mean": r["table"]["mean"] if r else None})

    extra_d = {"completion_categories": comp_cats, "categories": names, "points": dsec.points, "joint": True}
    extra_r = {**registration_stage.checkpoint_extra(cfg), "joint": True}
    return run_training(ctx, TrainingStage(
        build=lambda: JointNet(DeformationNet(d_cfg), RegistrationNet(r_cfg)), train_set=train_ds, losses=terms,
        val=val, report=report,
        checkpoints=[Checkpoint("model.pt", "deformation", d_cfg, extra_d, _deformation_part),
                     Checkpoint(JOINT_REGISTRATION, "registration", r_cfg, extra_r, _registration_part)]),
        progress=progress)


def joint_registration_stage(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    """``registration`` body of the joint variant: the registration net trained jointly."""
    src = ctx.inputs["deformation"] / JOINT_REGISTRATION
    if not src.is_file():
        raise StageError(f"{src}: missing; the joint variant's deformation stage writes it")
    if ctx.is_main:
        tmp = ctx.stage_dir / ".tmp-model.pt"
        shutil.copyfile(src, tmp)
        os.replace(tmp, ctx.stage_dir / "model.pt")
    return {"joint": True, "from": str(src)}
