"""Typed pipeline config: one YAML file describes a whole run (data -> ... -> evaluate).

Every section is a :class:`~drpose.utils.config.StrictModel`, so an unknown key is an error
naming the file and the dotted key. Defaults follow the reference optimisers (docs/pipeline.md, Defaults) where
one exists (see docs/pipeline.md for the table and what is ours).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, ClassVar, Literal, Optional, Sequence, Union

from pydantic import BaseModel, Field, field_validator, model_validator

from datagen.config import DataConfig
from pipelines.ablations import ABLATION_VARIANTS, ABLATIONS, AblationVariant  # noqa: F401 (re-exported)
from drpose.inference import MAX_TABLE_HEIGHT
from drpose.models.registration import RegistrationLossConfig
from drpose.utils.config import ConfigError, StrictModel, read_yaml, validate_config
from drpose.utils.overrides import apply_overrides, override_source, parse_override

__all__ = [
    "ScheduleConfig",
    "TrainConfig",
    "ModelSpec",
    "PriorStage",
    "SegmentClassifier",
    "SegmentStage",
    "CompletionStage",
    "DeformationStage",
    "RegistrationStage",
    "EvaluateStage",
    "AblateConfig",
    "AblationVariant",
    "ABLATIONS",
    "ABLATION_VARIANTS",
    "PipelineConfig",
    "load_pipeline_config",
    "config_source",
    "check_pipeline_config",
    "resolve_config_paths",
    "resolve_threads",
    "lr_factor",
    "hash_record",
]


class ScheduleConfig(StrictModel):
    """Learning-rate factor as a function of the step (fractions are of ``TrainConfig.steps``).

    * ``none``: constant 1.
    * ``step``: piecewise constant; ``factors[i]`` applies from step ``milestones[i] * steps`` on,
      1 before the first milestone (SGPA: milestones [0, 1/3, 2/3], factors [1, 0.6, 0.3]).
    * ``exp``: ``max(gamma ** (step / (every * steps)), min_factor)`` (smooth exponential).
    * ``lambda``: ``max(gamma ** floor(step / (every * steps)), min_factor)`` — PoinTr's LambdaLR
      staircase (x0.9 every 21 of 300 epochs, floor 0.02) and Lepard's per-epoch ExponentialLR.
    * ``poly``: ``max((1 - step / steps) ** power, min_factor)`` (DeepLab's poly decay, power 0.9).
    """

    kind: Literal["none", "step", "exp", "lambda", "poly"] = "none"
    milestones: list[float] = Field(default_factory=list)
    factors: list[float] = Field(default_factory=list)
    gamma: float = Field(1.0, gt=0)
    every: float = Field(1.0, gt=0)
    min_factor: float = Field(0.0, ge=0)
    power: float = Field(0.9, gt=0)

    @model_validator(mode="after")
    def _check(self) -> "ScheduleConfig":
        if self.kind == "step":
            if len(self.milestones) != len(self.factors) or not self.milestones:
                raise ValueError("schedule kind 'step' needs milestones and factors of the same, non-zero length")
            if any(not 0.0 <= m <= 1.0 for m in self.milestones) or self.milestones != sorted(self.milestones):
                raise ValueError(f"milestones must be ascending fractions in [0, 1], got {self.milestones}")
            if any(f < 0 for f in self.factors):
                raise ValueError(f"factors must be >= 0, got {self.factors}")
        return self


def hash_record(section: BaseModel, result: bool = False) -> dict[str, Any]:
    """What the runner hashes of a config section: ``section.model_dump(mode="json")`` without,
    at any depth, the keys a class lists in ``LATER`` while they hold the value given there
    (options added after runs existed, at the value that behaves as before: adding one leaves
    those runs done), and with ``result`` also without the keys listed in ``OPERATIONAL``
    (the result hash: no weight depends on them; docs/pipeline.md, "Input hashes")."""

    def strip(model: Any, dump: Any) -> Any:
        if isinstance(model, BaseModel) and isinstance(dump, dict):
            for key, earlier in getattr(type(model), "LATER", {}).items():
                if key in dump and dump[key] == earlier:
                    del dump[key]
            for key in getattr(type(model), "OPERATIONAL", ()) if result else ():
                dump.pop(key, None)
            for name in type(model).model_fields:
                if name in dump:
                    strip(getattr(model, name), dump[name])
        elif isinstance(model, (list, tuple)) and isinstance(dump, list):
            for m, d in zip(model, dump):
                strip(m, d)
        return dump

    return strip(section, section.model_dump(mode="json"))


def lr_factor(step: int, schedule: ScheduleConfig, total_steps: int) -> float:
    """Learning-rate multiplier at ``step`` (0-based) of a run of ``total_steps``."""
    if schedule.kind == "none":
        return 1.0
    if schedule.kind == "step":
        f = 1.0
        for m, fac in zip(schedule.milestones, schedule.factors):
            if step >= m * total_steps:
                f = fac
        return f
    if schedule.kind == "poly":
        return max((1.0 - min(step / max(total_steps, 1), 1.0)) ** schedule.power, schedule.min_factor)
    period = max(schedule.every * total_steps, 1e-12)
    n = step / period if schedule.kind == "exp" else float(int(step // period))
    return max(schedule.gamma**n, schedule.min_factor)


class TrainConfig(StrictModel):
    """Knobs shared by every training stage (consumed by :func:`pipelines.training.train_loop`)."""

    # how often it writes and logs, and who loads the samples (each sample draws from its own
    # seeded generator): no weight depends on them, so editing one leaves the stage done
    # (:func:`hash_record`). Not ``val_every``: it chooses ``best.pt``.
    OPERATIONAL: ClassVar[tuple[str, ...]] = ("checkpoint_every", "log_every", "num_workers")

    steps: int = Field(1000, ge=1)  # optimiser steps (batches) in total, over all ranks' epochs
    batch_size: int = Field(24, ge=1)  # per process
    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    optimizer: Literal["adam", "adamw", "sgd"] = "adam"
    momentum: float = Field(0.9, ge=0, lt=1)  # sgd only
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    grad_clip: Optional[float] = Field(None, gt=0)  # max global gradient norm
    amp: bool = False  # mixed precision; CUDA only (ignored on CPU)
    checkpoint_every: int = Field(500, ge=1)
    val_every: int = Field(0, ge=0)  # 0: validate only at the end (when there is a val_fn)
    num_workers: int = Field(2, ge=0)
    log_every: int = Field(50, ge=1)
    max_nonfinite: int = Field(20, ge=1)  # consecutive NaN/inf steps before stopping


class ModelSpec(StrictModel):
    """Network preset plus overrides; the stage validates it against the network's config class."""

    preset: str = "small"
    overrides: dict[str, Any] = Field(default_factory=dict)


def _train(**kw: Any) -> Any:
    return Field(default_factory=lambda: TrainConfig.model_validate(kw))


class _TrainStage(StrictModel):
    """A training stage. A ``train:`` mapping in the config is merged key by key over the stage's
    reference recipe (``train: {steps: 100}`` keeps the optimiser and schedule); a ``schedule``
    given there replaces the default schedule as a whole."""

    @field_validator("train", mode="before", check_fields=False)
    @classmethod
    def _merge_train(cls, v: Any) -> Any:
        if isinstance(v, dict):
            default = cls.model_fields["train"].default_factory().model_dump()
            return {**default, **v}
        return v

    split: str = "train"  # data split trained on
    val_split: Optional[str] = "val"  # data split validated on (None: no validation)
    val_max: int = Field(512, ge=1)  # validation uses at most this many samples (evenly spaced)


class _InstanceStage(_TrainStage):
    augment: bool = True  # SGPA/SPD point augmentation (global shift, clipped jitter) in training


class PriorStage(_TrainStage):
    """Shape-prior autoencoder (categorical mean shapes). SPD's recipe: Adam 1e-4, batch 32,
    decays [1, 0.6, 0.3, 0.1, 0.01] at 0/10/20/30/40 of 50 epochs."""

    train: TrainConfig = _train(
        steps=50000, batch_size=32, lr=1e-4, optimizer="adam",
        schedule={"kind": "step", "milestones": [0.0, 0.2, 0.4, 0.6, 0.8], "factors": [1.0, 0.6, 0.3, 0.1, 0.01]},
    )
    model: ModelSpec = Field(default_factory=ModelSpec)
    points: int = Field(1024, ge=16)  # points per prior shape


class SegmentClassifier(StrictModel):
    """``segment.classifier``: the per-instance category classifier on full-resolution crops
    (docs/networks.md, Segmentation, "Instance classifier"), trained after the segmentation net
    on the ground-truth instances of ``segment.split`` (validated on ``segment.val_split``).
    Adam 1e-3 with the poly decay, as the segmentation net; the recipe is ours. A ``train:``
    mapping merges key by key over it, as for the stages."""

    @field_validator("train", mode="before")
    @classmethod
    def _merge_train(cls, v: Any) -> Any:
        if isinstance(v, dict):
            return {**cls.model_fields["train"].default_factory().model_dump(), **v}
        return v

    OPERATIONAL: ClassVar[tuple[str, ...]] = ("cache_mb",)  # changes no value (below)

    enabled: bool = True  # false: no classifier.pt; the segmenter's own semantic head names the instances
    model: ModelSpec = Field(default_factory=ModelSpec)
    train: TrainConfig = _train(steps=3000, batch_size=64, lr=1e-3, optimizer="adam",
                                schedule={"kind": "poly", "power": 0.9})
    crop_size: int = Field(64, ge=16)  # crops are crop_size x crop_size
    margin: float = Field(0.15, ge=0.0, le=1.0)  # box side = longer bbox side x (1 + 2 margin)
    min_pixels: int = Field(32, ge=1)  # instances with fewer mask pixels with depth are skipped
    val_max: int = Field(1024, ge=1)  # validation crops (evenly spaced over the val split's instances)
    # memory (MB, per process) for the decoded crop windows: with train.num_workers 0 an epoch
    # after the first reads no shard (~4x faster on 2 cores); changes no value
    cache_mb: int = Field(0, ge=0)
    # a background class (logit C): distractors and table blobs, `background_fraction` of the
    # training and val samples, `blob_share` of those blobs; the segmenter drops instances it
    # finds likeliest background (docs/networks.md, "Instance classifier")
    background: bool = False
    background_fraction: float = Field(0.2, ge=0.0, lt=1.0)
    blob_share: float = Field(0.5, ge=0.0, le=1.0)
    # a mask head: the classifier also redraws each proposal's mask at crop resolution (binary
    # cross-entropy x `mask_weight` on the object samples; docs/networks.md, "Instance classifier")
    refine_masks: bool = False
    mask_weight: float = Field(1.0, gt=0.0)
    # an in-frame channel in the crops (1 in the frame, 0 beyond its border), and the share of
    # training crops cut by a made-up border (docs/networks.md, "Instance classifier")
    frame_channel: bool = False
    truncate: float = Field(0.0, ge=0.0, le=1.0)
    # inference (segmenter, evaluate, predict): average the softmax and mask logits over each crop
    # and its mirror image; keep the instances the background class finds likeliest, at their
    # category's score (false) or drop them (true) (docs/networks.md, "Instance classifier")
    flip_test: bool = False
    drop_background: bool = True

    # added 2026-12-18 (flip_test, drop_background) and 2026-12-25 (frame_channel, truncate)
    LATER: ClassVar[dict[str, Any]] = {"flip_test": False, "drop_background": True, "frame_channel": False,
                                       "truncate": 0.0}


class SegmentStage(_TrainStage):
    """Instance segmentation from RGB-D (docs/networks.md, Segmentation): Panoptic-DeepLab's
    bottom-up heads trained on the rendered frames. Adam 1e-3 with the poly decay
    (power 0.9) that Panoptic-DeepLab uses; the step count is ours. Then the per-instance
    classifier (``classifier``) that names the detected instances."""

    train: TrainConfig = _train(
        steps=20000, batch_size=8, lr=1e-3, optimizer="adam", schedule={"kind": "poly", "power": 0.9},
    )
    model: ModelSpec = Field(default_factory=ModelSpec)
    # frames are resized by `scale` before the network, in training and at inference
    scale: float = Field(0.5, gt=0.0, le=4.0)
    # training crop (rows, columns) of the resized frame; default: the whole 640x480 frame at 0.5
    crop: tuple[int, int] = (240, 320)
    augment: bool = True  # flips, colour jitter, scale jitter, the generator's depth noise
    scale_jitter: tuple[float, float] = (0.8, 1.25)  # x `scale` per training sample
    noise_prob: float = Field(0.5, ge=0.0, le=1.0)  # probability of extra depth noise per sample
    score_threshold: float = Field(0.1, ge=0.0, le=1.0)  # detections below are dropped (evaluate, predict)
    # cross-entropy over the hardest fraction of pixels (Panoptic-DeepLab: 0.2); 1 = every pixel
    hard_pixel_fraction: float = Field(0.2, gt=0.0, le=1.0)
    val_max: int = Field(64, ge=1)  # validation frames
    # objects of no run category (distractors): background for the net, or "other", a class of
    # their own that the net proposes and the classifier's background class rejects at full
    # resolution (docs/networks.md, "Other objects"; needs classifier.background when enabled)
    distractors: Literal["background", "other"] = "background"
    # MiB of decoded frames the net's and the classifier's training keep in memory (a 640x480
    # frame is 1.8 MiB; docs/pipeline.md, "Frame cache"): changes no value
    cache_mb: int = Field(0, ge=0)
    classifier: SegmentClassifier = Field(default_factory=SegmentClassifier)

    OPERATIONAL: ClassVar[tuple[str, ...]] = ("cache_mb",)
    # options added on 2026-12-18 (hash_record): distractors, then cache_mb
    LATER: ClassVar[dict[str, Any]] = {"distractors": "background", "cache_mb": 0}

    @model_validator(mode="after")
    def _other_needs_a_background_class(self) -> "SegmentStage":
        c = self.classifier
        if self.distractors == "other" and c.enabled and not c.background:
            raise ValueError("distractors: other makes the net propose objects of no run category, and only a "
                             "classifier with a background class can reject them: set classifier.background: "
                             "true (or distractors: background)")
        return self

    @field_validator("crop")
    @classmethod
    def _crop(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 16:
            raise ValueError(f"crop {list(v)} must be at least 16 pixels each way")
        return v

    @field_validator("scale_jitter")
    @classmethod
    def _jitter(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 < v[0] <= v[1]:
            raise ValueError(f"scale_jitter {list(v)} must be 0 < low <= high")
        return v


NOCS_COMPLETION = ["bottle", "bowl", "camera", "can"]  # laptop and mug skip completion (paper §IV-E)


class CompletionStage(_InstanceStage):
    """PoinTr-style completion. Stock PoinTr (PCN): AdamW 5e-4, wd 5e-4, x0.9 every 21 of 300
    epochs down to 0.02, batch 48."""

    train: TrainConfig = _train(
        steps=100000, batch_size=48, lr=5e-4, weight_decay=5e-4, optimizer="adamw",
        schedule={"kind": "lambda", "gamma": 0.9, "every": 21 / 300, "min_factor": 0.02},
    )
    model: ModelSpec = Field(default_factory=ModelSpec)
    points: int = Field(1024, ge=16)  # observed points per sample (input) and complete GT points
    enabled_categories: list[str] = Field(default_factory=lambda: list(NOCS_COMPLETION))


class DeformationStage(_InstanceStage):
    """Prior deformation. SGPA: Adam 1e-4, batch 24, 15 x 8000 iterations, factors 1 / 0.6 / 0.3
    per third."""

    train: TrainConfig = _train(
        steps=120000, batch_size=24, lr=1e-4, optimizer="adam",
        schedule={"kind": "step", "milestones": [0.0, 1 / 3, 2 / 3], "factors": [1.0, 0.6, 0.3]},
    )
    model: ModelSpec = Field(default_factory=ModelSpec)
    points: int = Field(1024, ge=16)  # observed points per instance (docs/networks.md), completion input too
    completion_categories: list[str] = Field(default_factory=lambda: list(NOCS_COMPLETION))


class RegistrationStage(_InstanceStage):
    """KPConv/transformer registration. Lepard: SGD 0.015, momentum 0.93, wd 1e-6, x0.95 per
    epoch, batch 8 (the epoch length, 1/30 of the run, is ours)."""

    train: TrainConfig = _train(
        steps=60000, batch_size=8, lr=0.015, momentum=0.93, weight_decay=1e-6, optimizer="sgd",
        schedule={"kind": "lambda", "gamma": 0.95, "every": 1 / 30},
    )
    model: ModelSpec = Field(default_factory=ModelSpec)
    scaling_factors: bool = True
    # True: each training instance's target (the frozen first stage's deformed prior) is computed
    # once, from its un-augmented epoch-0 points, and reused; saves the completion + deformation
    # forward of every step (~20 % of a CPU step) for ~12 KB per instance of memory.
    cache_targets: bool = False
    # loss weights (paper defaults); without scaling factors corr0/corr1 are forced to 1/0
    loss: RegistrationLossConfig = Field(default_factory=RegistrationLossConfig)

    @model_validator(mode="before")
    @classmethod
    def _moved_keys(cls, data: Any) -> Any:
        if isinstance(data, dict) and "full_points" in data:
            raise ValueError("'full_points' is now the registration network's 'max_source_points': write "
                             "registration.model.overrides.max_source_points (docs/pipeline.md, 'Migrating')")
        return data


class EvaluateStage(StrictModel):
    split: str = "val"  # data split evaluated
    # 'predicted': the run's segmenter (GT-mask results beside them); 'gt'; a folder of .npz detections or a COCO results .json file
    masks: Union[Literal["gt", "predicted"], Path] = "predicted"
    symmetric: Optional[list[str]] = None  # None: categories with symmetry 'y' in the data config
    # size = 2 * this quantile of |deformed prior| per axis; 1 = the reference's 2 max |S|.
    # Also used by `predict` on the run.
    size_quantile: float = Field(1.0, ge=0.5, le=1.0)
    # pixels eroded off each mask of the run's segmenter before its depth points go to the pose
    # networks (trained on exact masks: a mask's edge adds background points). Also used by
    # `predict` on the run; other tools' masks and GT masks are used as given.
    detected_mask_erosion: int = Field(0, ge=0, le=16)
    # metres: a segmenter mask's pixels lower than this above the frame's table plane are dropped
    # before the erosion (a detected mask's edge lies on the table); `predict` on the run too
    detected_mask_min_height: float = Field(0.0, ge=0.0, le=MAX_TABLE_HEIGHT)
    vis_worst: int = Field(8, ge=0)  # worst instances drawn per category in evaluate's vis/; 0 disables


class AblateConfig(StrictModel):
    """``drpose-pipeline ablate``: variants of the run trained on the same data (not part of any
    stage hash). ``joint_train``: the single-stage baseline's training recipe (default: the
    deformation stage's ``train``, SGPA-style one optimiser for both networks)."""

    variants: list[Literal[ABLATION_VARIANTS]] = Field(default_factory=lambda: list(ABLATION_VARIANTS))
    # TrainConfig keys merged over deformation.train (e.g. {steps: 400, batch_size: 8}).
    joint_train: dict[str, Any] = Field(default_factory=dict)
    # < 1: a cheaper study. The completion, deformation, registration (and joint) step counts are
    # multiplied by this for every row, the base included (retrained as runs/<name>-ablate/base);
    # only data and prior come from the base run.
    train_scale: float = Field(1.0, gt=0.0, le=1.0)
    # training seeds of the study; empty: the run's seed alone. Each seed but the run's trains
    # every row again with that `seed` (same data) under runs/<name>-ablate/seed<s>/, and the
    # tables show the mean and spread over the seeds (docs/pipeline.md, "Ablations").
    seeds: list[int] = Field(default_factory=list)
    # the masks every row's pose is scored with: 'gt' or 'predicted'; None: evaluate.masks. 'gt'
    # where evaluate.masks is 'predicted' spares each row its segmentation pass, and a run's own row
    # (the base at train_scale 1) is read from its evaluate/gt_masks/ (docs/pipeline.md, "Ablations")
    masks: Optional[Literal["gt", "predicted"]] = None

    @field_validator("seeds")
    @classmethod
    def _unique_seeds(cls, v: list[int]) -> list[int]:
        if any(s < 0 for s in v) or len(set(v)) != len(v):
            raise ValueError(f"seeds must be distinct integers >= 0, got {v}")
        return v

    def joint_train_config(self, deformation_train: TrainConfig, source: str = "<config>") -> TrainConfig:
        """The joint baseline's recipe: ``joint_train`` over the deformation stage's ``train``."""
        return validate_config(TrainConfig, {**deformation_train.model_dump(), **self.joint_train}, source,
                               prefix="ablate.joint_train")


class PipelineConfig(StrictModel):
    name: str = Field(..., min_length=1, pattern=r"^[A-Za-z0-9._-]+$")  # run directory name
    seed: int = Field(0, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # torch intra-op threads of every stage (pipelines.runner sets them before each stage and
    # records them in its DONE.json); 0: all usable cores, shared among torchrun's local ranks.
    # Not part of any stage hash, but float results depend on it: resume with the same value.
    threads: int = Field(0, ge=0)
    # Check each shard's SHA-256 against dataset.json the first time a process of the run opens
    # its split (docs/pipeline.md); false skips the check for datasets too large to hash.
    verify_shards: bool = True
    # Mirror the training stages' train/val records to TensorBoard under <stage>/tb/ (the
    # optional extra: pip install -e .[tb]); curves.png and metrics.csv are written either way.
    # Not part of any stage hash.
    tensorboard: bool = False
    data: DataConfig = Field(default_factory=DataConfig)
    prior: PriorStage = Field(default_factory=PriorStage)
    segment: SegmentStage = Field(default_factory=SegmentStage)
    completion: CompletionStage = Field(default_factory=CompletionStage)
    deformation: DeformationStage = Field(default_factory=DeformationStage)
    registration: RegistrationStage = Field(default_factory=RegistrationStage)
    evaluate: EvaluateStage = Field(default_factory=EvaluateStage)
    ablate: AblateConfig = Field(default_factory=AblateConfig)

    @field_validator("name")
    @classmethod
    def _not_dots(cls, v: str) -> str:
        if v in (".", ".."):
            raise ValueError("name must not be '.' or '..'")
        return v


def load_pipeline_config(path: str | Path, overrides: Sequence[str] = ()) -> PipelineConfig:
    """Load a pipeline YAML; ``name`` defaults to the file's stem. Errors name file and dotted key.

    ``overrides`` (``KEY=VALUE`` with a dotted key, :mod:`drpose.utils.overrides`) are merged into
    the file's mapping before validation; an error in a key they set names ``command line``
    instead of the file. Relative paths (mesh folders, ``data.meshes.shapenet_root``,
    ``data.scene.background``, an ``evaluate.masks`` folder or file) are relative to the config file,
    as in :func:`datagen.config.load_data_config` (those of overrides to the current
    directory); the returned config holds them absolute.
    """
    parsed = [parse_override(o) for o in overrides]
    data = apply_overrides(read_yaml(path), parsed)
    data.setdefault("name", Path(path).stem)
    cfg = validate_config(PipelineConfig, data, str(path),
                          source_for=lambda key: override_source(key, parsed, str(path)))
    resolve_config_paths(cfg, Path(path).resolve().parent, config_source(path, overrides))
    return cfg


def config_source(path: str | Path, overrides: Sequence[str] = ()) -> str:
    """How errors found after validation name the config: the file, ``+ overrides`` when any."""
    return f"{path} (with {len(overrides)} override{'s' if len(overrides) != 1 else ''})" if overrides else str(path)


def _absolute(p: Optional[Path], base: Path) -> Optional[Path]:
    return p if p is None or p.is_absolute() else (base / p).resolve()


def resolve_config_paths(cfg: PipelineConfig, base: Path, source: str = "<config>") -> PipelineConfig:
    """Make the config's relative paths absolute against ``base`` (in place; returns ``cfg``).

    Mirrors :func:`datagen.config.load_data_config`, including its check that a ShapeNet
    category has a ``shapenet_root``.
    """
    d = cfg.data
    for c in d.categories:
        c.folder = _absolute(c.folder, base)
    d.meshes.shapenet_root = _absolute(d.meshes.shapenet_root, base)
    d.scene.background = _absolute(d.scene.background, base)
    for c in d.categories:
        if c.source == "shapenet" and d.meshes.shapenet_root is None:
            raise ConfigError(f"{source}: data.categories[{c.name}]: source 'shapenet' needs data.meshes.shapenet_root")
    if cfg.evaluate.masks not in ("gt", "predicted"):
        cfg.evaluate.masks = _absolute(Path(cfg.evaluate.masks), base)
    return cfg


def resolve_threads(threads: int) -> int:
    """torch intra-op threads for one process: ``threads``, or for 0 the cores this process may
    use divided among torchrun's local ranks (``LOCAL_WORLD_SIZE``), at least 1."""
    if threads > 0:
        return threads
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(int(os.environ.get("LOCAL_WORLD_SIZE", "1")), 1))


def check_pipeline_config(path: str | Path, overrides: Sequence[str] = (), *, runs_root: str | Path = "runs",
                          read_meshes: bool = False) -> list[str]:
    """``drpose-pipeline config validate``: everything that can be checked before a run, as report
    lines (``warning: ...`` for what does not stop it). Raises ConfigError (or the mesh source's
    FileNotFoundError / ValueError, BadMeshError with ``data.meshes.strict``) naming the file and key.

    Checks: keys and types (with ``overrides``), the data section's mesh sources (folders,
    ShapeNet synsets; with ``read_meshes`` every file loaded as rendering loads it), every stage's network overrides,
    category lists and splits (:func:`pipelines.stages.validate_pipeline`).
    """
    from datagen.sources import list_models
    from pipelines.stages import validate_pipeline

    cfg = load_pipeline_config(path, overrides)
    source = config_source(path, overrides)
    validate_pipeline(cfg, source)
    try:
        models = list_models(cfg.data)
    except (FileNotFoundError, ValueError) as e:
        raise ConfigError(f"{source}: data.categories: {e}") from None
    lines = [f"{source}: ok, run folder {Path(runs_root) / cfg.name}",
             f"  data: {len(cfg.data.categories)} categor{'y' if len(cfg.data.categories) == 1 else 'ies'}; frames "
             + ", ".join(f"{k} {v}" for k, v in cfg.data.frames.items())]
    skipped: dict[str, list[str]] = {}
    if read_meshes:
        skipped = _read_meshes(cfg.data, models)
    for cat in cfg.data.categories:
        mine = [m for m in models if m.category == cat.name]
        n_val = sum(m.split == "val" for m in mine)
        bad = skipped.get(cat.name, [])
        lines.append(f"  meshes: {cat.name}: {len(mine)} {cat.source} ({len(mine) - n_val} train, {n_val} held out)"
                     + (f", {len(mine) - len(bad)} read" if read_meshes else ""))
        held_out_split = [s for s in ("val", "test") if cfg.data.frames.get(s, 0) > 0]
        if n_val == 0 and held_out_split:
            lines.append(f"warning: {source}: data.categories[{cat.name}]: no held-out instance, so the "
                         f"{'/'.join(held_out_split)} frames never show this category (more models, or "
                         "data.meshes.val_fraction > 0)")
        lines += [f"warning: {reason} (skipped when rendering)" for reason in bad]
    lines.append("  stages: networks, category lists and splits of prior, segment, completion, deformation, "
                 "registration, evaluate check out")
    if cfg.tensorboard:
        from pipelines.curves import tensorboard_problem

        problem = tensorboard_problem()
        if problem:
            lines.append(f"warning: {source}: {problem}")
    return lines


def _read_meshes(cfg: DataConfig, models: list) -> dict[str, list[str]]:
    """Load every mesh file of ``models`` as rendering does (read, geometry checks, cleaning;
    no cache), with a progress bar; ``{category: [reason, ...]}`` of the bad ones, or
    BadMeshError at the first with ``data.meshes.strict``."""
    from tqdm import tqdm

    from datagen.meshes import BadMeshError, load_canonical

    cats = {c.name: c for c in cfg.categories}
    bad: dict[str, list[str]] = {}
    files = [m for m in models if m.path is not None]
    for m in tqdm(files, desc="meshes", unit="file", disable=len(files) < 20):
        try:
            load_canonical(m, cats[m.category], cfg.meshes, cache_dir=None)
        except BadMeshError as e:
            if cfg.meshes.strict:
                raise
            bad.setdefault(m.category, []).append(str(e))
    return bad
