"""The skeleton every training stage runs (prior, completion, deformation, registration and the
ablation's joint baseline), written once so that the stages cannot drift apart.

A stage body works out its network config, datasets and validation, and declares them with
its losses, checkpoints and report in a :class:`TrainingStage`; :func:`run_training` then

1. seeds torch with the run seed and builds the network (its initial weights),
2. trains it with :func:`pipelines.training.train_loop` on the stage's ``train`` section,
   validating with :func:`validate` (resuming from ``last.pt`` when the runner found the
   stage partial),
3. on rank 0 loads the final weights: ``best.pt`` when the stage validated, else ``last.pt``,
4. writes each checkpoint (:func:`drpose.models.save_checkpoint`; its ``extra`` gains
   ``weights`` = 'best' | 'last' and ``step``),
5. writes ``metrics.json`` = ``train`` (the loop's summary), ``weights`` and the report's keys,
   and returns the report's DONE summary.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import torch
from torch import Tensor, nn

from drpose.data import collate_instances
from drpose.models import save_checkpoint
from pipelines.runner import StageContext
from pipelines.stages import MIN_POINTS, StageError, evenly_spaced, instance_dataset, iterate_batches, write_stage_json
from pipelines.training import TrainResult, load_weights, train_loop

__all__ = ["TermsFn", "Validation", "validate", "split_validation", "Checkpoint", "Trained", "TrainingStage",
           "run_training", "finalize_weights"]

# (net, batch) -> named loss terms (0-d tensors, or (B,) per instance in validation)
TermsFn = Callable[[nn.Module, dict[str, Tensor]], Mapping[str, Tensor]]


def _same(x: Any) -> Any:
    return x


# ----------------------------------------------------------------------------- validation
@dataclass(frozen=True)
class Validation:
    """What a stage validates: ``terms`` over ``dataset[indices]``, in order, ``batch_size`` at a time.

    ``terms(net, batch)`` maps names to per-instance values (B,) or batch means (0-d).
    ``total(means)`` returns the reported dict; it must hold ``loss`` (what ``best.pt``
    minimises), so terms without one add it there.
    """

    dataset: Any
    indices: Sequence[int]
    batch_size: int
    terms: TermsFn
    total: Callable[[dict[str, float]], dict[str, float]] = _same
    collate: Callable[[list], Any] = collate_instances


def validate(model: nn.Module, val: Validation) -> dict[str, float]:
    """``val.total`` of each term's mean per instance over ``val.indices``.

    Runs without gradients in eval mode (the previous mode is restored), on the model's device.
    """
    dev = next(model.parameters()).device
    sums: dict[str, float] = {}
    n = 0
    was = model.training
    model.eval()
    try:
        with torch.no_grad():
            for batch in iterate_batches(val.dataset, val.indices, val.batch_size, dev, val.collate):
                b = len(next(v for v in batch.values() if isinstance(v, Tensor)))
                for k, v in val.terms(model, batch).items():
                    sums[k] = sums.get(k, 0.0) + (float(v.sum()) if v.dim() else float(v) * b)
                n += b
    finally:
        model.train(was)
    return val.total({k: v / max(n, 1) for k, v in sums.items()})


def split_validation(ctx: StageContext, sec: Any, terms: TermsFn, total: Callable = _same,
                     **opts: Any) -> Optional[Validation]:
    """Validation on the instances of ``sec.val_split`` (un-augmented; ``opts`` as for
    :func:`~pipelines.stages.instance_dataset`): at most ``sec.val_max`` of them, evenly
    spaced, in batches of ``sec.train.batch_size``. None when the split is null or empty."""
    if sec.val_split is None:
        return None
    ds = instance_dataset(ctx, sec.val_split, augment=False, **opts)
    idx = evenly_spaced(len(ds), sec.val_max)
    return Validation(ds, idx, sec.train.batch_size, terms, total) if idx else None


# ----------------------------------------------------------------------------- the stage
@dataclass(frozen=True)
class Checkpoint:
    """A network file of a stage: ``part`` of the trained model, saved with ``config``, ``kind``
    and ``extra`` (which :func:`run_training` completes with ``weights`` and ``step``)."""

    file: str
    kind: str
    config: Any
    extra: Mapping[str, Any]
    part: Callable[[nn.Module], nn.Module] = _same


@dataclass(frozen=True)
class Trained:
    """What a stage's report gets: the model with its final weights loaded, on rank 0."""

    model: nn.Module
    result: TrainResult
    weights: str  # 'best' | 'last'


@dataclass(frozen=True)
class TrainingStage:
    """A training stage's declaration (see the module docstring for what runs it).

    ``losses(net, batch)`` returns the named terms of a batch; ``loss`` is the total that is
    optimised (the weighted sum its loss function forms), every other term is logged beside
    it. ``report(trained)`` returns ``(metrics, summary)``: the ``metrics.json`` keys after
    ``train`` and ``weights``, and the DONE summary; it may write the stage's other outputs.
    """

    build: Callable[[], nn.Module]  # the network; called right after torch is seeded
    train_set: Any  # map-style dataset
    losses: TermsFn
    checkpoints: Sequence[Checkpoint]
    report: Callable[[Trained], tuple[dict[str, Any], dict[str, Any]]]
    val: Optional[Validation] = None
    collate: Optional[Callable[[list], Any]] = collate_instances  # None: torch's default_collate


def finalize_weights(model: nn.Module, stage_dir: Path, validated: bool) -> str:
    """Load the final weights into ``model``: ``best.pt`` when the stage validated (and one was
    written), else ``last.pt``. Returns which one ('best' | 'last')."""
    best = stage_dir / "best.pt"
    which = "best" if validated and best.exists() else "last"
    load_weights(model, stage_dir / f"{which}.pt")
    return which


def _split_total(losses: TermsFn) -> Callable[[nn.Module, dict[str, Tensor]], tuple[Tensor, dict[str, Tensor]]]:
    def loss_fn(net: nn.Module, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        terms = dict(losses(net, batch))
        return terms.pop("loss"), terms

    return loss_fn


def run_training(ctx: StageContext, stage: TrainingStage, *, progress: bool = True) -> dict[str, Any]:
    """Train, finalise and report ``stage`` (steps 1-5 of the module docstring); the DONE summary
    on rank 0, ``{}`` on the other ranks."""
    if len(stage.train_set) == 0:
        raise StageError(f"{ctx.stage}: no training samples (split '{ctx.section.split}' has no instance with "
                         f">= {MIN_POINTS} visible pixels of the selected categories)")
    torch.manual_seed(ctx.cfg.seed)  # initial weights (the loop seeds the rest)
    model = stage.build()
    val = stage.val
    result = train_loop(model, _split_total(stage.losses), stage.train_set, ctx.section.train, ctx.stage_dir,
                        collate_fn=stage.collate, val_fn=None if val is None else (lambda m: validate(m, val)),
                        device=ctx.device, log=ctx.log, seed=ctx.cfg.seed, resume=ctx.resume,
                        progress=progress and ctx.is_main)
    if not ctx.is_main:
        return {}
    which = finalize_weights(model, ctx.stage_dir, val is not None)
    for c in stage.checkpoints:
        save_checkpoint(ctx.stage_dir / c.file, c.part(model), c.config, c.kind,
                        extra={**c.extra, "weights": which, "step": result.step})
    metrics, summary = stage.report(Trained(model, result, which))
    write_stage_json(ctx, "metrics.json", {"train": result.summary(), "weights": which, **metrics})
    return summary
