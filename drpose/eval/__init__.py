"""NOCS-protocol evaluation: 3D IoU (legacy and correct conventions), pose errors,
greedy matching, VOC AP, reports and plots.

Entry points: :func:`read_predictions` -> :func:`compute_metrics` -> ``EvalResult.to_dict()``
-> :func:`render_report` / :func:`plot_ap_curves`. See docs/evaluation.md.
"""
from drpose.eval.ap import average_precision, voc_ap
from drpose.eval.errors import pose_errors
from drpose.eval.iou import CONVENTIONS, box_corners, box_iou, oriented_box_iou, pair_ious
from drpose.eval.predictions import (
    FrameRecord,
    PredictionFormatError,
    PredictionSet,
    UntrustedPickleError,
    read_predictions,
    read_result_pickles,
    synthetic_predictions,
    validate_record,
    write_predictions,
)
from drpose.eval.protocol import (
    DEFAULT_SYMMETRIC,
    METRIC_KEYS,
    NOCS_CATEGORIES,
    EvalResult,
    EvalSettings,
    compute_metrics,
    resolve_settings,
)
from drpose.eval.report import chamfer_table, render_chamfer_markdown, render_report

__all__ = [
    "CONVENTIONS", "DEFAULT_SYMMETRIC", "METRIC_KEYS", "NOCS_CATEGORIES",
    "EvalResult", "EvalSettings", "FrameRecord", "PredictionFormatError", "PredictionSet",
    "UntrustedPickleError", "average_precision", "box_corners", "box_iou", "chamfer_table",
    "compute_metrics", "oriented_box_iou", "pair_ious", "pose_errors", "read_predictions",
    "read_result_pickles", "render_chamfer_markdown", "render_report", "resolve_settings",
    "synthetic_predictions", "validate_record", "voc_ap", "write_predictions", "plot_ap_curves",
]


def plot_ap_curves(*args, **kwargs):
    """Lazy wrapper of :func:`drpose.eval.plots.plot_ap_curves` (imports matplotlib on use)."""
    from drpose.eval.plots import plot_ap_curves as _plot

    return _plot(*args, **kwargs)
