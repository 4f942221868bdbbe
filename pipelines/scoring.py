"""Score predictions under the NOCS protocol (:mod:`drpose.eval`) and write metrics, report and plots.

Used by ``drpose-pipeline evaluate --predictions/--pickles`` and by the evaluate stage
(:mod:`pipelines.stages.evaluate`), which first predicts the split (docs/evaluation.md).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from drpose.eval.plots import plot_ap_curves
from drpose.eval.predictions import read_predictions, read_result_pickles
from drpose.eval.protocol import compute_metrics, resolve_settings
from drpose.eval.report import render_report
from drpose.utils.io import write_json_atomic, write_text_atomic


def run_evaluate(predictions: Path | None, out: Path, categories: list[str] | None = None,
                 symmetric: list[str] | None = None,
                 iou_conventions: Sequence[str] = ("legacy", "correct"), *,
                 handle_symmetric: list[str] | None = None, pickles: Path | None = None,
                 trust_pickles: bool = False, plots: bool = True, full_pose_grid: bool = False,
                 chamfer: dict | None = None) -> dict[str, Any]:
    """Evaluate ``predictions`` (predictions.jsonl) or a folder of result ``pickles``.

    Writes ``out/ap_curves_<convention>.png``, ``out/report.md`` and, last,
    ``out/metrics.json`` (each atomically, so a present metrics.json means a finished
    run). Returns the metrics dict. Raises ValueError (PredictionFormatError) on bad input
    and UntrustedPickleError when pickles are given without ``trust_pickles``.
    """
    if (predictions is None) == (pickles is None):
        raise ValueError("evaluate: give exactly one of a predictions file or a pickles folder")
    settings = resolve_settings(categories, symmetric, handle_symmetric, iou_conventions, full_pose_grid)
    n_cat = len(settings.categories)
    if pickles is not None:
        preds = read_result_pickles(Path(pickles), trust_pickles=trust_pickles, num_categories=n_cat)
    else:
        preds = read_predictions(Path(predictions), num_categories=n_cat)
    metrics = compute_metrics(preds, settings=settings).to_dict()
    metrics["source"] = preds.source
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if plots:
        metrics["plots"] = [p.name for p in plot_ap_curves(metrics, out)]
    write_text_atomic(out / "report.md", render_report(metrics, source=preds.source, chamfer=chamfer))
    write_json_atomic(out / "metrics.json", metrics)
    return metrics


def category_lut(dataset_categories: Sequence[dict], names: Sequence[str]) -> dict[int, int]:
    """Dataset category id -> 1-based run category id (by name), for the run's categories."""
    return {int(c["id"]): list(names).index(c["name"]) + 1 for c in dataset_categories if c["name"] in names}


def frame_ground_truth(image_id: int, fr: dict[str, Any], lut: Mapping[int, int]) -> Any:
    """The COCO ground truth (:class:`drpose.eval.coco.GtFrame`) of a :class:`drpose.data.FrameDataset`
    item: masks (N, H, W) and run category ids of its instances whose category is in ``lut``
    (distractors and other categories left out), in instance-table order."""
    import numpy as np

    from drpose.eval.coco import GtFrame

    inst = fr["instances"]
    keep = [j for j, c in enumerate(inst["category"].tolist()) if int(c) in lut]
    mask = fr["mask"].numpy()
    masks = mask[None] == inst["index"].numpy()[keep].astype(mask.dtype)[:, None, None]
    ids = np.array([lut[int(inst["category"][j])] for j in keep], np.int64)
    return GtFrame(image_id=int(image_id), height=mask.shape[0], width=mask.shape[1],
                   file_name=f"{fr['shard']}#{fr['shard_frame']}", masks=masks, category_ids=ids)


def score_masks(gt_frames: Sequence[Any], det_frames: Sequence[Any], names: list[str], out: Path,
                prefix: str = "") -> dict[str, Any]:
    """COCO mask AP of detections (docs/evaluation.md, "Mask AP").

    Writes ``out/<prefix>gt_instances.json`` (COCO instances) and ``out/<prefix>detections.json``
    (COCO results, RLE masks), then scores exactly those files with pycocotools
    (:func:`drpose.eval.coco.mask_ap`), so any COCO tool re-scoring them gets the same numbers.
    ``gt_frames`` / ``det_frames``: :class:`drpose.eval.coco.GtFrame` / ``DetFrame`` per image.
    Returns the mask AP dict with ``files`` (the two names) and ``errors``
    (:func:`drpose.eval.mask_errors.mask_errors` of the same files: where the misses went) added.
    """
    from drpose.eval.coco import coco_ground_truth, coco_results, load_coco, mask_ap, write_coco
    from drpose.eval.mask_errors import mask_errors

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    gt_path, det_path = out / f"{prefix}gt_instances.json", out / f"{prefix}detections.json"
    write_coco(gt_path, coco_ground_truth(gt_frames, names))
    write_coco(det_path, coco_results(det_frames))
    gt, results = load_coco(gt_path), load_coco(det_path)  # read once, scored twice
    return {**mask_ap(gt, results, names=names), "files": [gt_path.name, det_path.name],
            "errors": mask_errors(gt, results)}
