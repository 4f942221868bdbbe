"""The inference spec of a trained run: what the estimator needs besides the network weights.

One typed file per run, ``runs/<name>/inference.json``, written by the pipeline runner from the
run's resolved config whenever it writes ``config.yaml`` (docs/pipeline.md, "Run folder").
:meth:`drpose.estimator.PoseEstimator.from_run` and ``drpose-pipeline predict`` read only this
file for settings; the networks' own configs (in their checkpoints) carry what is part of a
network, such as the registration source's point limits (``min_source_points``,
``max_source_points``, docs/networks.md).

A missing or malformed file is a :class:`InferenceSpecError` naming the file and the key.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Literal, Optional

from pydantic import Field, ValidationError, model_validator

from drpose.utils.config import StrictModel, format_validation_error
from drpose.utils.errors import not_text_reason, oserror_words
from drpose.utils.io import write_text_if_changed

__all__ = ["INFERENCE_SPEC", "MAX_TABLE_HEIGHT", "InferenceSpec", "CameraSpec", "SegmenterSpec", "InferenceSpecError",
           "read_inference_spec", "write_inference_spec"]

INFERENCE_SPEC = "inference.json"
SPEC_FORMAT = "drpose-inference"
SPEC_VERSION = 1


class InferenceSpecError(ValueError):
    """``inference.json`` is missing or malformed; the message names the file (and the key)."""


class CameraSpec(StrictModel):
    """The pinhole camera the run's data was rendered with (``predict``'s default intrinsics)."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    width: int = Field(ge=1)
    height: int = Field(ge=1)

    def matrix(self) -> list[list[float]]:
        """(3, 3) K as nested lists."""
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]


class SegmenterSpec(StrictModel):
    """How the run's segmenter (``segment/model.pt``) sees a frame (docs/networks.md, Segmentation).

    ``image_size``: (H, W) of the frames it was trained on; ``scale``: the factor frames are
    resized by before the network; ``score_threshold``: detections below are dropped.
    With an instance classifier: ``flip_test`` averages its softmax (and mask logits) over each
    crop and the crop mirrored left-right; ``drop_background`` drops the instances its background
    class finds likeliest, and False keeps them at their category's score, which the background
    probability lowers (``segment.classifier.flip_test`` / ``drop_background``; docs/networks.md,
    "Instance classifier"). Both default to the behaviour of runs written before them.
    """

    image_size: tuple[int, int]
    scale: float = Field(gt=0, le=4)
    score_threshold: float = Field(ge=0, le=1)
    flip_test: bool = False
    drop_background: bool = True


# the largest detected_mask_min_height (metres): above it the filter would cut objects, not the table
MAX_TABLE_HEIGHT = 0.05


class InferenceSpec(StrictModel):
    """Settings of a trained run's inference (version 1).

    Attributes:
        categories: category names; category id k (1-based) is ``categories[k-1]``, the row of
            the priors and the deformation head.
        completion_categories: categories whose observed points go through completion
            (``deformation.completion_categories`` among the run's categories).
        points: observed points per instance for completion and deformation
            (``deformation.points``).
        scaling_factors: whether the registration net was trained with its scaling factors
            (``registration.scaling_factors``; paper Table IV).
        size_quantile: ``evaluate.size_quantile`` (1: the size is 2 max |deformed prior| per axis).
        detected_mask_erosion: ``evaluate.detected_mask_erosion``: pixels eroded off each of the
            segmenter's masks before its points go to the pose networks (0: none; runs written
            before it have none).
        detected_mask_min_height: ``evaluate.detected_mask_min_height``: a segmenter mask's
            pixels lower than this (metres) above the frame's table plane are dropped before the
            erosion (0: none; runs written before it have none).
        camera: the data config's camera.
        segmenter: present when the run trains the ``segment`` stage.
    """

    format: Literal["drpose-inference"] = SPEC_FORMAT
    version: Literal[1] = SPEC_VERSION
    categories: list[str] = Field(min_length=1)
    completion_categories: list[str] = Field(default_factory=list)
    points: int = Field(ge=1)
    scaling_factors: bool = True
    size_quantile: float = Field(1.0, ge=0.5, le=1.0)
    detected_mask_erosion: int = Field(0, ge=0, le=16)
    detected_mask_min_height: float = Field(0.0, ge=0.0, le=MAX_TABLE_HEIGHT)
    camera: CameraSpec
    segmenter: Optional[SegmenterSpec] = None

    @model_validator(mode="after")
    def _check(self) -> InferenceSpec:
        if len(set(self.categories)) != len(self.categories):
            raise ValueError(f"duplicate category names: {self.categories}")
        stray = [c for c in self.completion_categories if c not in self.categories]
        if stray:
            raise ValueError(f"completion_categories {stray} are not among categories {self.categories}")
        return self


def write_inference_spec(run_dir: str | Path, spec: InferenceSpec) -> Path:
    """Write ``run_dir/inference.json`` (atomic); rewritten only when it changed."""
    path = Path(run_dir) / INFERENCE_SPEC
    write_text_if_changed(path, json.dumps(spec.model_dump(mode="json"), indent=1) + "\n")
    return path


def read_inference_spec(run_dir: str | Path) -> InferenceSpec:
    """The run's :class:`InferenceSpec` (``run_dir/inference.json``)."""
    path = Path(run_dir) / INFERENCE_SPEC
    if not path.is_file():
        hint = (" (runs trained before it existed: `drpose-pipeline all --run RUN` writes it and retrains "
                "nothing that is done)") if (Path(run_dir) / "config.yaml").is_file() else " (not a drpose run?)"
        raise InferenceSpecError(f"{path}: missing{hint}")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InferenceSpecError(f"{path}: cannot read: {oserror_words(e)}") from None
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise InferenceSpecError(f"{path}: {not_text_reason(e, line)}") from None
    except json.JSONDecodeError as e:
        raise InferenceSpecError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise InferenceSpecError(f"{path}: top level must be an object, got {type(data).__name__}")
    if data.get("format") != SPEC_FORMAT:
        raise InferenceSpecError(f"{path}: format: expected '{SPEC_FORMAT}', got {data.get('format')!r}")
    if data.get("version") != SPEC_VERSION:
        raise InferenceSpecError(f"{path}: version: {data.get('version')!r} is not supported (this drpose reads "
                                 f"version {SPEC_VERSION}; a newer drpose wrote it?)")
    try:
        return InferenceSpec.model_validate(data)
    except ValidationError as e:
        raise InferenceSpecError(format_validation_error(e, str(path))) from None
