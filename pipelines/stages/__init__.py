"""Bodies of the pipeline stages, one module per stage (data, prior, segment, completion,
deformation, registration, evaluate); each exposes ``run(ctx) -> dict`` (the summary that goes into the
stage's DONE.json). :mod:`pipelines.stages.joint` holds the ablation's joint baseline, bodies
for the deformation and registration stages. The training stages declare themselves to the one
skeleton in :mod:`pipelines.stages.skeleton`.

Run-directory contract (what :class:`drpose.estimator.PoseEstimator` and the evaluate stage read):

* ``data/<split>/``: shard datasets (``val`` renders the held-out mesh instances).
* ``prior/priors.pt``: ``{'categories': [names], 'priors': (C, P, 3) float32}`` and
  ``prior/model.pt`` (kind ``prior``).
* ``segment/model.pt`` (kind ``segmentation``, extra ``categories``, ``scale``, ``image_size``) and,
  with ``segment.classifier.enabled``, ``segment/classifier.pt`` (kind ``crop_classifier``, extra
  ``categories``).
* ``completion/model.pt`` (kind ``completion``, extra ``categories``), or
  ``completion/disabled.json`` when no category is completed.
* ``deformation/model.pt`` (kind ``deformation``, extra ``completion_categories``,
  ``categories``, ``points``).
* ``registration/model.pt`` (kind ``registration``, extra ``scaling_factors``, ``points``; its
  network config holds ``min_source_points`` / ``max_source_points``).
* ``inference.json`` (beside ``config.yaml``, written by the runner): the settings the estimator
  reads (:mod:`drpose.inference`, :func:`pipelines.spec.inference_spec`).

``model.pt`` holds the final weights: the best validation checkpoint when the stage validates,
else the last. ``last.pt`` / ``best.pt`` (training state) and ``metrics.json`` sit beside it.
This module holds the config and data helpers the stage bodies share.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from datagen.config import NOCS_CATEGORIES
from drpose.models.prior import PriorsFileError
from drpose.models.prior import load_priors as read_priors
from drpose.data import InstanceDataset, collate_instances, verify_shards
from drpose.models.common import deep_merge
from drpose.utils.config import ConfigError, validate_config
from drpose.utils.io import write_json_atomic
from pipelines.config import ModelSpec, PipelineConfig
from pipelines.runner import StageContext
from pipelines.training import to_device

__all__ = [
    "StageError",
    "category_names",
    "select_categories",
    "model_config",
    "data_dir",
    "instance_dataset",
    "evenly_spaced",
    "iterate_batches",
    "freeze",
    "write_stage_json",
    "load_priors",
    "validate_pipeline",
]

# Instances with fewer valid pixels are left out of training (the reference's validity rule).
MIN_POINTS = 32


class StageError(RuntimeError):
    """A stage cannot run with the inputs it finds; the message names the file or config key."""


# ----------------------------------------------------------------------------- config
def category_names(cfg: PipelineConfig) -> list[str]:
    """The run's categories in data-config order (0-based labels everywhere in training)."""
    return cfg.data.category_names()


def select_categories(wanted: Sequence[str], available: Sequence[str], key: str) -> list[str]:
    """The names of ``wanted`` that are run categories, in ``available`` order.

    Built-in NOCS names the run does not have are dropped (the stage lists default to NOCS
    categories, so custom-category runs work unchanged); any other unknown name is an error
    naming ``key`` (a typo, or a category missing from ``data.categories``).
    """
    unknown = [c for c in wanted if c not in available and c not in NOCS_CATEGORIES]
    if unknown:
        raise ConfigError(f"{key}: categories {unknown} are not among this run's categories {list(available)}")
    return [c for c in available if c in wanted]


def model_config(config_cls: type, spec: ModelSpec, key: str, forced: Optional[Mapping[str, Any]] = None,
                 source: str = "<config>") -> Any:
    """Build ``config_cls.preset(spec.preset)`` + ``spec.overrides`` + ``forced`` values.

    ``forced`` are values the stage decides (number of categories, prior points, ...); an
    override that contradicts one is an error. Errors name ``source`` and the dotted key
    (``deformation.model.overrides.head_dims``).
    """
    presets = getattr(config_cls, "PRESETS", {"paper": {}})
    if spec.preset not in presets:
        raise ConfigError(f"{source}: {key}.preset: unknown preset '{spec.preset}' "
                          f"(choose from {sorted(presets)})")
    forced = dict(forced or {})
    for k, v in forced.items():
        if k in spec.overrides and spec.overrides[k] != v:
            raise ConfigError(f"{source}: {key}.overrides.{k}: set to {spec.overrides[k]!r}, but the stage "
                              f"needs {v!r} here (it follows from the rest of the config)")
    data = deep_merge(deep_merge(config_cls().model_dump(), presets[spec.preset]), {**spec.overrides, **forced})
    return validate_config(config_cls, data, source, prefix=f"{key}.overrides")


def validate_pipeline(cfg: PipelineConfig, source: str = "<config>") -> None:
    """Check what the stages would only find out later: network overrides and category lists.

    Called before anything runs, so a typo in ``deformation.model.overrides`` fails at once
    instead of after rendering and three training stages.
    """
    from pipelines.stages import completion, deformation, prior, registration, segment

    cats = category_names(cfg)
    prior.network_config(cfg, source)
    segment.network_config(cfg, source)
    completion.network_config(cfg, source)
    deformation.network_config(cfg, source)
    registration.network_config(cfg, source)
    enabled = select_categories(cfg.completion.enabled_categories, cats, f"{source}: completion.enabled_categories")
    deformation.completion_categories(cfg, enabled, source)
    frames = cfg.data.frames
    for stage in ("prior", "segment", "completion", "deformation", "registration"):
        sec = getattr(cfg, stage)
        if frames.get(sec.split, 0) < 1:
            raise ConfigError(f"{source}: {stage}.split: split '{sec.split}' has no frames in data.frames "
                              f"({frames})")
        if sec.val_split is not None and frames.get(sec.val_split, 0) < 1:
            raise ConfigError(f"{source}: {stage}.val_split: split '{sec.val_split}' has no frames in data.frames "
                              f"({frames}); render it or set {stage}.val_split: null")
    if frames.get(cfg.evaluate.split, 0) < 1:
        raise ConfigError(f"{source}: evaluate.split: split '{cfg.evaluate.split}' has no frames in data.frames "
                          f"({frames})")
    cfg.ablate.joint_train_config(cfg.deformation.train, source)


# ----------------------------------------------------------------------------- data
def data_dir(ctx: StageContext, split: str) -> Path:
    """``run_dir/data/<split>``; an error naming the folder when the split was not rendered.

    With ``verify_shards`` (default) every shard's SHA-256 is compared with dataset.json's the
    first time this process opens the split (:func:`drpose.data.verify_shards` memoises), so a
    file changed after rendering stops the stage with a ShardFormatError naming it.
    """
    d = ctx.run_dir / "data" / split
    if not (d / "dataset.json").is_file():
        raise StageError(f"{d}: no rendered dataset for split '{split}' (is '{split}' in data.frames?)")
    if ctx.cfg.verify_shards:
        res = verify_shards(d, progress=ctx.is_main)
        if res["hashed"]:
            ctx.log("verify_shards", split=split, shards=res["hashed"], mb=round(res["bytes"] / 1e6, 1),
                    seconds=round(res["seconds"], 2))
    return d


def instance_dataset(ctx: StageContext, split: str, *, n_points: int, n_model_points: int,
                     categories: Optional[Sequence[str]] = None, max_source_points: int = 6000,
                     min_points: int = MIN_POINTS, augment: bool = False) -> InstanceDataset:
    """:class:`InstanceDataset` over ``run_dir/data/<split>`` with labels in run-category order.

    ``categories`` selects a subset of instances (e.g. the completion categories); their
    ``category`` labels are still 0-based into the run's full category list.
    """
    names = category_names(ctx.cfg)
    ds = InstanceDataset([data_dir(ctx, split)], categories=names, n_points=n_points, max_source_points=max_source_points,
                         n_model_points=n_model_points, min_points=min_points, augment=augment, seed=ctx.cfg.seed)
    if categories is not None:
        keep = set(names.index(c) for c in categories)
        return _Subset(ds, [i for i, c in enumerate(ds.labels.tolist()) if c in keep])
    return ds


class _Subset(torch.utils.data.Dataset):
    """Samples ``indices`` of an InstanceDataset (forwards ``set_epoch``, ``labels``, ``close``)."""

    def __init__(self, base: InstanceDataset, indices: list[int]):
        self.base, self.indices = base, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return self.base[self.indices[i]]

    def set_epoch(self, epoch: int) -> None:
        self.base.set_epoch(epoch)

    @property
    def labels(self) -> np.ndarray:
        return self.base.labels[self.indices]

    def category_counts(self) -> dict[str, int]:
        counts = np.bincount(self.labels, minlength=len(self.base.categories))
        return {c: int(n) for c, n in zip(self.base.categories, counts) if n}

    def close(self) -> None:
        self.base.close()


def evenly_spaced(n: int, k: int) -> list[int]:
    """At most ``k`` indices spread evenly over ``range(n)`` (all of them when n <= k)."""
    if n <= k:
        return list(range(n))
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64)).tolist()


def iterate_batches(dataset: Any, indices: Sequence[int], batch_size: int, device: torch.device,
                    collate: Callable = collate_instances) -> Iterator[dict[str, Tensor]]:
    """Batches of ``dataset[indices]`` in order, on ``device`` (for validation)."""
    for s in range(0, len(indices), batch_size):
        yield to_device(collate([dataset[i] for i in indices[s:s + batch_size]]), device)


def freeze(model: nn.Module) -> nn.Module:
    """Eval mode, no gradients: an upstream network used as a fixed function."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


# ----------------------------------------------------------------------------- outputs
def write_stage_json(ctx: StageContext, name: str, obj: Any) -> Path:
    """Write ``stage_dir/<name>`` atomically on rank 0; returns the path."""
    path = ctx.stage_dir / name
    if ctx.is_main:
        write_json_atomic(path, obj)
    return path


def load_priors(path: Path, categories: Sequence[str], device: torch.device | str = "cpu") -> Tensor:
    """``priors.pt`` -> (C, P, 3) float32 in the order of ``categories``; errors name the file."""
    try:
        pri, _ = read_priors(path, categories)
    except PriorsFileError as e:
        raise StageError(str(e)) from None
    return pri.to(device=device)
