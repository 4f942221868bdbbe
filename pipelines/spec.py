"""The run's inference spec (:class:`drpose.inference.InferenceSpec`) from its pipeline config.

The runner writes it as ``runs/<name>/inference.json`` beside ``config.yaml``
(:func:`pipelines.runner.write_run_config`), so the estimator and ``predict`` read every
setting from one typed file (docs/pipeline.md, "Run folder").
"""
from __future__ import annotations

from drpose.inference import CameraSpec, InferenceSpec
from pipelines.config import PipelineConfig

__all__ = ["inference_spec"]


def inference_spec(cfg: PipelineConfig, source: str = "<config>") -> InferenceSpec:
    """What inference on a run of ``cfg`` needs besides the network weights."""
    from pipelines.stages import category_names, completion, deformation, segment  # the stages' own rules

    cam = cfg.data.camera
    return InferenceSpec(
        categories=category_names(cfg),
        completion_categories=deformation.completion_categories(cfg, completion.enabled_categories(cfg), source),
        points=cfg.deformation.points,
        scaling_factors=cfg.registration.scaling_factors,
        size_quantile=cfg.evaluate.size_quantile,
        detected_mask_erosion=cfg.evaluate.detected_mask_erosion,
        detected_mask_min_height=cfg.evaluate.detected_mask_min_height,
        camera=CameraSpec(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height),
        segmenter=segment.segmenter_spec(cfg),
    )
