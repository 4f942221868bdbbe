"""Stage ``evaluate``: run the trained estimator over a split and score it (NOCS protocol).

Reads the run directory (``runs/<name>/``): ``prior/priors.pt``, the network checkpoints
(:meth:`drpose.estimator.PoseEstimator.from_run`) and ``data/<evaluate.split>/``.
Writes into the stage folder:

* ``predictions.jsonl`` -- one line per frame (docs/evaluation.md): ``gt_*`` from the shard,
  ``pred_*`` from the estimator. Instances the estimator flags (too few points, RANSAC
  failure) are written with NaN poses: drpose.eval keeps them as detections that match
  nothing.
* ``metrics.json``, ``report.md``, ``ap_curves_*.png`` (:func:`pipelines.scoring.run_evaluate`).
  ``metrics.json`` gains ``chamfer`` (the deformation table), ``oracle`` (the headline
  means of the oracle variant) and ``estimator`` (status counts, stage timings).
* ``vis/`` (``evaluate.vis_worst`` > 0, default 8) -- the failure cases (:mod:`drpose.eval.failures`,
  docs/evaluation.md): ``worst_<category>.png`` (the N instances of largest rotation error, as the
  metrics compute it, GT box green, predicted red, the mask used yellow, the errors printed),
  ``errors.png`` (error histograms per category) and ``failures.json`` (the drawn instances and
  the missed ones: not detected, too few points, RANSAC failure); report.md links them and
  ``metrics.json`` → ``vis`` holds the counts. The GT-mask evaluation writes ``gt_masks/vis/``.
* ``chamfer.json`` -- Chamfer distance x 1e-3 per category between each deformed prior and
  its instance's complete GT model points (SPD's squared-L2 CD,
  :func:`drpose.geometry.chamfer_distance`, ``models/<key>/points`` of the shard).
* ``predictions_oracle.jsonl`` and ``oracle/{metrics.json,report.md}`` -- the oracle:
  ground-truth masks and per-pixel GT NOCS through the same point extraction and RANSAC-
  Umeyama (:meth:`~drpose.estimator.PoseEstimator.estimate_from_nocs`) with the GT sizes.
  It isolates the pose fitting: it should score ~100 everywhere; less means the fitting
  or the data is wrong.

Masks (``evaluate.masks``):

* ``predicted`` (default): the run's segmenter (``segment/model.pt``,
  :meth:`~drpose.estimator.PoseEstimator.detect`) gives each frame's masks, categories and
  scores; the pose metrics match them to GT as the NOCS protocol does. Beside them the split
  is also evaluated with GT masks into ``gt_masks/`` (``metrics.json`` key ``gt_masks``, a
  side-by-side table at the end of ``report.md``). The detections are written as a COCO results
  file, ``detections.json`` (RLE masks), with the split's GT as ``gt_instances.json``; the
  ``segmentation`` block of ``metrics.json`` (COCO mask AP, AP50, AP75, per category) is
  pycocotools' score of exactly these two files. On the CPU with two or more threads the GT-mask
  pass runs in a process of its own with half of them, beside the detected-mask pass
  (:func:`side_pass_threads`; docs/pipeline.md, "Threads").
* ``gt``: one detection per annotated instance, its GT mask and class, score 1.
* a folder of detections: per frame ``<folder>/<frame_index:06d>.npz`` (``frame_index`` =
  the frame's id in the split, as in ``predictions.jsonl``) holding ``masks`` ((N, H, W)
  bool, or an (H, W) integer map with 0 = background and k = detection k), ``class_ids``
  ((N,) int, 1-based into the run's categories) and optionally ``scores`` ((N,) float,
  default 1). A frame without detections needs a file with N = 0; a missing file is an
  error naming it. The Chamfer table then pairs each detection with the same-class GT
  instance of highest mask IoU (>= 0.5, greedy by score); unpaired detections are left out.
* a COCO results ``.json`` file (Mask R-CNN, YOLO-seg, SAM, ...; :mod:`drpose.eval.detections`,
  docs/inference.md): ``image_id`` = the frame's ``frame_index`` (or ``file_name``
  ``<frame_index:06d>.png``), ``category_id`` 1-based into the run's categories or
  ``category_name``, ``score`` in [0, 1], ``segmentation`` RLE or polygons; frames without
  an entry have no detections. The stage's own ``detections.json`` reads back this way.

Under torch.distributed only rank 0 evaluates (the other ranks return at once).
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from drpose.data import FrameDataset
from drpose.estimator import STATUSES, InstanceResult, PoseEstimator
from drpose.eval.predictions import write_predictions
from drpose.eval.protocol import METRIC_KEYS
from drpose.eval.report import chamfer_table
from drpose.geometry import chamfer_distance
from drpose.utils.io import write_json_atomic, write_text_atomic
from drpose.eval.coco import DetFrame
from drpose.eval.detections import decode_detections, read_coco_detections
from drpose.eval.mask_errors import format_mask_errors
from pipelines.config import PipelineConfig
from pipelines.processes import console_tail, console_to, die_with_parent
from pipelines.scoring import category_lut, frame_ground_truth, run_evaluate, score_masks
from pipelines.runner import StageContext
from pipelines.stages import StageError, data_dir

__all__ = ["run", "DetectionError", "load_detections", "evaluate_split", "gt_mask_dir"]

MIN_MASK_IOU = 0.5
GT_MASKS = "gt_masks"  # sub-folder of the GT-mask evaluation beside a detected-mask one
CONSOLE = "console.txt"  # gt_masks/console.txt: the GT-mask pass's output when it runs in a process of its own


def gt_mask_dir(eval_dir: Path) -> Path:
    """The folder of an evaluate output that holds its GT-mask evaluation: ``gt_masks/`` beside a
    detected-mask evaluation, else ``eval_dir`` itself."""
    sub = Path(eval_dir) / GT_MASKS
    return sub if (sub / "metrics.json").is_file() else Path(eval_dir)


class DetectionError(ValueError):
    """A detections file is missing or malformed; the message names the file."""


def _coco_detections(path: Path, ds: FrameDataset, categories: list[str]) -> list:
    """Detections of a COCO results file per item of ``ds`` (:mod:`drpose.eval.detections`): an
    entry's ``image_id`` is the frame's ``frame_index`` (as in ``detections.json``), a ``file_name``
    stem its zero-padded index (``000012``); an entry of no frame of the split is an error."""
    coco = read_coco_detections(path, categories)
    ids: list[int] = []
    for sh in ds.index.shards:  # the frame indices alone, without decoding any frame
        with h5py.File(sh.path, "r") as f:
            ids += ([int(v) for v in f["frame_index"][...]] if "frame_index" in f
                    else list(range(sh.first_frame, sh.first_frame + sh.num_frames)))
    return coco.by_frame([f"{v:06d}" for v in ids], ids, frames_label=f"the split {ds.root}")


def load_detections(path: Path, shape: tuple[int, int], num_categories: int) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """Read one frame's detections ``.npz`` -> masks (N, H, W) bool, class_ids (N,), scores (N,)."""
    if not path.is_file():
        raise DetectionError(f"{path}: detections file missing (one .npz per frame is required)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any unreadable file is reported the same way
        raise DetectionError(f"{path}: cannot read detections ({type(e).__name__}: {e})") from None
    for key in ("masks", "class_ids"):
        if key not in data:
            raise DetectionError(f"{path}: missing array '{key}' (have {sorted(data)})")
    ids = np.asarray(data["class_ids"]).reshape(-1)
    n = ids.size
    if n and (not np.issubdtype(ids.dtype, np.integer) or ids.min() < 1 or ids.max() > num_categories):
        raise DetectionError(f"{path}: 'class_ids' must be integers in 1..{num_categories}, got {ids.tolist()}")
    scores = np.asarray(data.get("scores", np.ones(n)), np.float64).reshape(-1)
    if scores.shape != (n,) or not np.isfinite(scores).all():
        raise DetectionError(f"{path}: 'scores' must be {n} finite numbers, got shape {scores.shape}")
    m = np.asarray(data["masks"])
    if m.ndim == 2 and np.issubdtype(m.dtype, np.integer):
        if m.shape != shape or m.min(initial=0) < 0 or m.max(initial=0) > n:
            raise DetectionError(f"{path}: instance map must be {shape} with values 0..{n}, "
                                 f"got {m.shape} values {m.min(initial=0)}..{m.max(initial=0)}")
        m = m[None] == np.arange(1, n + 1)[:, None, None]
    elif m.ndim == 3 and m.shape == (n, *shape) and (m.dtype == bool or np.issubdtype(m.dtype, np.integer)):
        m = m.astype(bool)
    else:
        raise DetectionError(f"{path}: 'masks' must be ({n}, {shape[0]}, {shape[1]}) bool or an {shape} "
                             f"integer map, got {m.dtype} {m.shape}")
    return m.reshape(n, *shape), ids.astype(np.int64), scores


def _match_masks(det: np.ndarray, det_ids: np.ndarray, det_scores: np.ndarray, gt: np.ndarray,
                 gt_ids: np.ndarray) -> dict[int, int]:
    """Greedy (by score) same-class pairing at mask IoU >= 0.5: detection -> GT index."""
    if not len(det) or not len(gt):
        return {}
    d = det.reshape(len(det), -1).astype(np.float32)
    g = gt.reshape(len(gt), -1).astype(np.float32)
    inter = d @ g.T
    union = d.sum(1)[:, None] + g.sum(1)[None] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    iou[det_ids[:, None] != gt_ids[None]] = 0.0
    pairs, used = {}, set()
    for i in np.argsort(-det_scores, kind="stable"):
        for j in np.argsort(-iou[i], kind="stable"):
            if iou[i, j] < MIN_MASK_IOU:
                break
            if j not in used:
                pairs[int(i)] = int(j)
                used.add(int(j))
                break
    return pairs


class _ModelPoints:
    """Complete GT model points (``models/<key>/points``) per (shard, key), read once."""

    def __init__(self, ds: FrameDataset):
        self.paths = {s.path.name: s.path for s in ds.index.shards}
        self.cache: dict[tuple[str, str], torch.Tensor] = {}

    def get(self, shard: str, key: str) -> torch.Tensor:
        k = (shard, key)
        if k not in self.cache:
            path = self.paths[shard]
            with h5py.File(path, "r") as f:
                if f"models/{key}/points" not in f:
                    raise ValueError(f"{path}: no 'models/{key}/points' for the chamfer table")
                self.cache[k] = torch.from_numpy(f[f"models/{key}/points"][...].astype(np.float32))
        return self.cache[k]


def _record(frame: int, gt: dict[str, np.ndarray], results: list[InstanceResult]) -> dict[str, Any]:
    return {
        "frame": int(frame),
        "gt_class_ids": gt["class_ids"].tolist(),
        "gt_RTs": gt["RTs"].tolist(),
        "gt_scales": gt["scales"].tolist(),
        "gt_handle_visibility": gt["handle"].astype(int).tolist(),
        "pred_class_ids": [r.category_id for r in results],
        "pred_RTs": [r.sRT.tolist() for r in results],
        "pred_scales": [r.size.tolist() for r in results],
        "pred_scores": [r.score for r in results],
    }


def evaluate_split(
    estimator: PoseEstimator,
    data_dir: Path,
    out_dir: Path,
    *,
    masks: str | Path = "gt",
    symmetric: list[str] | None = None,
    oracle: bool = True,
    plots: bool = True,
    vis_worst: int = 0,
    progress: bool = True,
    log: Any = None,
) -> dict[str, Any]:
    """Predict every frame of ``data_dir`` and evaluate (the body of :func:`run`).

    Returns the metrics.json dict (with ``chamfer``, ``oracle`` and ``estimator`` added).
    ``vis_worst`` > 0 also writes ``out_dir/vis/`` (the failure cases, :func:`_write_vis`) and
    adds ``vis`` to the dict.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cats = estimator.categories
    predicted = str(masks) == "predicted"
    ds = FrameDataset(data_dir, load_nocs=oracle, load_color=predicted)
    lut = category_lut(ds.categories, cats)  # dataset category id -> estimator category id
    det_dir = None if str(masks) in ("gt", "predicted") else Path(masks)  # .npz folder or COCO results file
    coco_frames = None
    if det_dir is not None and det_dir.is_file():
        coco_frames = _coco_detections(det_dir, ds, cats)
    elif det_dir is not None and not det_dir.is_dir():
        raise DetectionError(f"{det_dir}: evaluate.masks is neither 'gt', 'predicted', a folder of .npz detections "
                             "nor a COCO results .json file")
    models = _ModelPoints(ds)
    records, oracle_records = [], []
    cd_vals, cd_ids = [], []
    status = {s: 0 for s in STATUSES}
    stage_t: dict[str, float] = {}
    n_inst = 0
    coco_gt, coco_det = [], []
    gt_pred: list[list[int]] = []  # per frame: GT g -> index of the estimate made for it, -1 (failure vis)
    pred_status: list[str] = []
    vis_masks: dict[tuple[int, int], tuple[int, int, np.ndarray]] = {}  # detected masks used, cropped
    seg_seconds = 0.0
    try:
        for i in tqdm(range(len(ds)), desc="evaluate", unit="frame", disable=not progress, dynamic_ncols=True):
            fr = ds[i]
            inst = fr["instances"]
            unknown = sorted({int(c) for c in inst["category"].tolist()} - set(lut))
            if unknown:
                names = [ds.index.category_name(u) for u in unknown]
                raise ValueError(f"{data_dir}: frame {fr['frame_index']} has categories {names} that the run's "
                                 f"priors ({cats}) do not cover")
            gt_frame = frame_ground_truth(fr["frame_index"], fr, lut)  # every instance: all are in lut
            gt = {
                "class_ids": gt_frame.category_ids,
                "RTs": inst["sRT"].numpy(),
                "scales": inst["size"].numpy(),
                "handle": inst["handle_visible"].numpy(),
            }
            gt_masks = gt_frame.masks
            if predicted:
                t0 = time.perf_counter()
                det = estimator.detect(fr["color"].numpy(), fr["depth"])
                seg_seconds += time.perf_counter() - t0
                dm, did, dsc = det.masks, det.class_ids, det.scores
                coco_gt.append(gt_frame)
                coco_det.append(DetFrame(int(fr["frame_index"]), dm, did, dsc))
            elif det_dir is None:
                dm, did, dsc = gt_masks, gt["class_ids"], np.ones(len(gt["class_ids"]))
            elif coco_frames is not None:
                fd = decode_detections(coco_frames[i], tuple(fr["depth"].shape),
                                       frame=f"frame {fr['frame_index']} of {data_dir}")
                dm, did, dsc = fd.masks, fd.class_ids, fd.scores
            else:
                dm, did, dsc = load_detections(det_dir / f"{int(fr['frame_index']):06d}.npz",
                                               tuple(fr["depth"].shape), len(cats))
            pose_masks = estimator.pose_masks(dm, fr["depth"]) if predicted else dm  # the segmenter's: cleaned
            res = estimator.estimate(fr["depth"], pose_masks, did, dsc, fr["K"], seed=i) if len(did) else []
            if len(did):
                for k, v in estimator.last_timings.items():
                    stage_t[k] = stage_t.get(k, 0.0) + v
            n_inst += len(res)
            for r in res:
                status[r.status] += 1
            records.append(_record(fr["frame_index"], gt, res))
            pairs = ({j: j for j in range(len(res))} if det_dir is None and not predicted
                     else _match_masks(dm, did, dsc, gt_masks, gt["class_ids"]))
            for j, g in pairs.items():
                if res[j].deformed_prior is None:
                    continue
                pts = models.get(fr["shard"], inst["model"][g])
                cd = chamfer_distance(torch.from_numpy(res[j].deformed_prior)[None], pts[None], variant="l2")
                cd_vals.append(float(cd))
                cd_ids.append(int(gt["class_ids"][g]))
            pred_status += [r.status for r in res]
            gt_pred.append([-1] * len(gt["class_ids"]))
            for j, g in pairs.items():
                gt_pred[-1][g] = j
                if vis_worst > 0 and (predicted or det_dir is not None):
                    vis_masks[(i, g)] = _crop_mask(dm[j])
            if oracle:
                ores = estimator.estimate_from_nocs(fr["depth"], gt_masks, fr["nocs"], gt["class_ids"], None,
                                                    fr["K"], sizes=gt["scales"], seed=i) if len(gt_masks) else []
                oracle_records.append(_record(fr["frame_index"], gt, ores))
    finally:
        ds.close()

    table = chamfer_table(np.asarray(cd_vals), np.asarray(cd_ids, np.int64), cats)
    write_json_atomic(out_dir / "chamfer.json", table)
    oracle_mean = None
    if oracle:
        write_predictions(out_dir / "predictions_oracle.jsonl", oracle_records)
        om = run_evaluate(out_dir / "predictions_oracle.jsonl", out_dir / "oracle", cats, symmetric, plots=False)
        oracle_mean = {"mean": om["mean"], "metrics": "oracle/metrics.json"}
    write_predictions(out_dir / "predictions.jsonl", records)
    metrics = run_evaluate(out_dir / "predictions.jsonl", out_dir, cats, symmetric, plots=plots, chamfer=table)
    metrics["chamfer"] = table
    if predicted:
        metrics["segmentation"] = score_masks(coco_gt, coco_det, cats, out_dir)
    if oracle_mean is not None:
        metrics["oracle"] = oracle_mean
    metrics["estimator"] = {
        "masks": "predicted" if predicted else "gt" if det_dir is None else str(det_dir),
        "instances": n_inst,
        "status": status,
        "seconds_per_instance": {k: v / max(n_inst, 1) for k, v in stage_t.items()},
    }
    if predicted:
        metrics["estimator"]["segment_seconds_per_frame"] = seg_seconds / max(len(records), 1)
    if vis_worst > 0:
        metrics["vis"] = _write_vis(records, gt_pred, pred_status, vis_masks, data_dir, out_dir, cats, symmetric,
                                    vis_worst, progress)
    write_json_atomic(out_dir / "metrics.json", metrics)
    if log is not None:
        _log_evaluated(log, metrics)
    return metrics


def _log_evaluated(log: Any, metrics: dict[str, Any]) -> None:
    """The ``evaluated`` event of a pass, from its metrics.json dict."""
    est = metrics["estimator"]
    log("evaluated", frames=metrics["num_frames"], instances=est["instances"],
        **{f"status_{k}": v for k, v in est["status"].items()})


def _gt_pass_keys(symmetric: list[str], vis_worst: int) -> dict[str, Any]:
    """The :func:`evaluate_split` keywords of the GT-mask pass beside a detected-mask one (no
    oracle and no plots: the stage's own pass has them), wherever it runs."""
    return dict(masks="gt", symmetric=symmetric, oracle=False, plots=False, vis_worst=vis_worst)


def side_pass_threads(device: torch.device, threads: int) -> int:
    """Threads of the GT-mask pass when it runs in a process of its own beside the detected-mask
    pass: half of the stage's ``threads`` on the CPU (per-instance inference runs well under twice
    as fast with two threads; docs/pipeline.md, "Threads", has the times); 0 (one after the
    other, in this process) on an accelerator or with one thread."""
    return threads // 2 if device.type == "cpu" and threads >= 2 else 0


def _both_passes(ctx: StageContext, estimator: PoseEstimator, split_dir: Path, symmetric: list[str],
                 vis_worst: int, main_pass: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The GT-mask pass (into ``gt_masks/``) and the stage's own pass (``main_pass``: the
    :func:`evaluate_split` keywords of the detected-mask pass, into the stage folder):
    side by side when :func:`side_pass_threads` gives the first threads of its own, else one
    after the other. Returns their metrics dicts (GT masks first)."""
    out = ctx.stage_dir / GT_MASKS
    total = torch.get_num_threads()
    side = side_pass_threads(ctx.device, total)
    if not side:
        gm = evaluate_split(estimator, split_dir, out, **_gt_pass_keys(symmetric, vis_worst),
                            progress=main_pass["progress"], log=ctx.log)
        return gm, evaluate_split(estimator, split_dir, ctx.stage_dir, **main_pass)
    import multiprocessing as mp

    out.mkdir(parents=True, exist_ok=True)
    console = out / CONSOLE
    ev = ctx.cfg.evaluate
    proc = mp.get_context("spawn").Process(
        target=_gt_pass, name="drpose-evaluate-gt_masks",
        args=(str(ctx.run_dir), str(split_dir), str(out), ctx.cfg.seed, ev.size_quantile, symmetric, vis_worst,
              side, str(console)))
    proc.start()
    ctx.log("gt_masks_pass", threads=side, console=str(console))
    torch.set_num_threads(total - side)
    try:
        metrics = evaluate_split(estimator, split_dir, ctx.stage_dir, **main_pass)
        proc.join()
    finally:
        torch.set_num_threads(total)
        if proc.is_alive():  # the detected-mask pass failed or was interrupted
            proc.terminate()
            proc.join()
    if proc.exitcode != 0:
        raise StageError(f"evaluate's GT-mask pass failed (its process ended with exit code {proc.exitcode}); "
                         f"console: {console}; its last lines:\n{console_tail(console)}")
    gm = json.loads((out / "metrics.json").read_text())
    _log_evaluated(ctx.log, gm)
    return gm, metrics


def _gt_pass(run_dir: str, split_dir: str, out_dir: str, seed: int, size_quantile: float, symmetric: list[str],
             vis_worst: int, threads: int, console: str) -> None:
    """Body of the GT-mask pass's process (:func:`_both_passes`): the run's estimator, as the stage
    loads it, over ``split_dir`` with GT masks into ``out_dir``. Exit code 0 once its metrics.json
    is written, 1 after a traceback in ``console``."""
    import sys
    import traceback

    die_with_parent()
    console_to(console, f"evaluate: the GT-mask pass, {threads} thread{'s' if threads > 1 else ''}")
    torch.set_num_threads(threads)
    try:
        est = PoseEstimator.from_run(run_dir, device="cpu", seed=seed, size_quantile=size_quantile)
        evaluate_split(est, Path(split_dir), Path(out_dir), **_gt_pass_keys(symmetric, vis_worst), progress=False)
    except BaseException:
        traceback.print_exc()
        sys.stdout.flush()
        sys.exit(1)


def symmetric_categories(cfg: PipelineConfig, categories: list[str]) -> list[str]:
    """The categories scored as symmetric: ``evaluate.symmetric``, or by default those of
    ``categories`` with symmetry ``y`` in the data config."""
    if cfg.evaluate.symmetric is not None:
        return list(cfg.evaluate.symmetric)
    return [c.name for c in cfg.data.categories if c.symmetry == "y" and c.name in categories]


def run(ctx: StageContext, *, progress: bool = True) -> dict[str, Any]:
    """Runner body of ``evaluate``: see the module docstring. Returns the headline summary.

    Summary: ``frames``, ``instances``, ``status`` counts, ``legacy``/``correct`` mean
    metrics (percent, keys of :data:`drpose.eval.METRIC_KEYS`), ``oracle_correct`` and
    ``chamfer_mean`` (x 1e-3).
    """
    if not ctx.is_main:
        return {}
    cfg = ctx.cfg
    ev = cfg.evaluate
    split_dir = data_dir(ctx, ev.split)  # the stages' one check of the rendered split, before loading nets
    estimator = PoseEstimator.from_run(ctx.run_dir, device=ctx.device, seed=cfg.seed,
                                       size_quantile=ev.size_quantile)
    symmetric = symmetric_categories(cfg, estimator.categories)
    gt_block = None
    vis_worst = int(getattr(ev, "vis_worst", 8))  # evaluate.vis_worst: failure overlays per category, 0 = none
    main_pass = dict(masks=ev.masks, symmetric=symmetric, vis_worst=vis_worst, progress=progress, log=ctx.log)
    if str(ev.masks) == "predicted":
        if estimator.segmenter is None:
            raise StageError(f"{ctx.run_dir / 'segment' / 'model.pt'}: missing; evaluate.masks: predicted needs the "
                             "segment stage (or set evaluate.masks: gt)")
        gm, metrics = _both_passes(ctx, estimator, split_dir, symmetric, vis_worst, main_pass)
        gt_block = {"mean": gm["mean"], "metrics": f"{GT_MASKS}/metrics.json"}
        if "vis" in gm:
            gt_block["vis"] = f"{GT_MASKS}/{gm['vis']['dir']}"
    else:
        metrics = evaluate_split(estimator, split_dir, ctx.stage_dir, **main_pass)
    if gt_block is not None:
        metrics["gt_masks"] = gt_block
        # the deformation's quality is a property of the instances, not of the masks: the headline
        # table is the GT-mask one (every instance); the detected-mask pairs keep theirs beside it
        metrics["chamfer_detected"], metrics["chamfer"] = metrics["chamfer"], gm["chamfer"]
        write_json_atomic(ctx.stage_dir / "metrics.json", metrics)
        report = (ctx.stage_dir / "report.md").read_text()
        write_text_atomic(ctx.stage_dir / "report.md", report.rstrip("\n") + "\n\n" + masks_markdown(metrics) + "\n")
    summary: dict[str, Any] = {
        "frames": metrics["num_frames"],
        "instances": metrics["estimator"]["instances"],
        "status": metrics["estimator"]["status"],
    }
    for conv in metrics["iou_conventions"]:
        summary[conv] = {k: metrics["mean"][conv][k] for k in METRIC_KEYS}
    if "oracle" in metrics:
        summary["oracle_correct"] = {k: metrics["oracle"]["mean"]["correct"][k] for k in METRIC_KEYS}
    summary["chamfer_mean"] = metrics["chamfer"]["mean"]
    if gt_block is not None:
        summary["gt_masks"] = {conv: {k: gt_block["mean"][conv][k] for k in METRIC_KEYS}
                               for conv in metrics["iou_conventions"]}
        summary["mask_ap"] = {k: metrics["segmentation"][k] for k in ("AP", "AP50", "AP75")}
    return json.loads(json.dumps(summary))


def _crop_mask(mask: np.ndarray) -> tuple[int, int, np.ndarray]:
    """(H, W) bool -> (row, column, crop): the mask's bounding box, kept instead of the frame-sized mask."""
    ys, xs = np.nonzero(mask)
    if not len(ys):
        return 0, 0, np.zeros((0, 0), bool)
    return int(ys.min()), int(xs.min()), np.asarray(mask[ys.min():ys.max() + 1, xs.min():xs.max() + 1], bool)


def _write_vis(records: list[dict[str, Any]], gt_pred: list[list[int]], pred_status: list[str],
               vis_masks: dict[tuple[int, int], tuple[int, int, np.ndarray]], data_dir: Path, out_dir: Path,
               cats: list[str], symmetric: list[str] | None, n: int, progress: bool) -> dict[str, Any]:
    """``out_dir/vis/``: the ``n`` worst instances per category and the error histograms
    (:mod:`drpose.eval.failures`), a "Failure cases" section appended to ``report.md``.

    Reads back only the frames it draws (with colour). Overlays outline the mask the estimator
    used: a detection's (``vis_masks``, by (frame row, GT)) or else the GT instance's own.
    Returns the vis summary (``metrics.json`` → ``vis``).
    """
    from drpose.eval.failures import instance_errors, write_failure_vis
    from drpose.eval.predictions import PredictionSet
    from drpose.eval.protocol import resolve_settings
    from drpose.eval.report import failures_markdown

    settings = resolve_settings(cats, symmetric)  # the metrics' own symmetry rules (run_evaluate)
    preds = PredictionSet.from_records(records, source=str(out_dir / "predictions.jsonl"), num_categories=len(cats))
    errors = instance_errors(preds, gt_pred, settings, pred_status)
    ds = FrameDataset(data_dir, load_color=True)

    def load(i: int, gts: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        fr = ds[i]
        mask, index = fr["mask"].numpy(), fr["instances"]["index"].numpy()
        out = np.zeros((len(gts),) + mask.shape, bool)
        for k, g in enumerate(gts):
            if (i, g) in vis_masks:
                y, x, crop = vis_masks[(i, g)]
                out[k, y:y + crop.shape[0], x:x + crop.shape[1]] = crop
            else:
                out[k] = mask == index[g]
        return fr["color"].numpy(), fr["K"].numpy(), out

    try:
        vis = write_failure_vis(errors, preds, cats, out_dir / "vis", n, load, progress=progress)
    finally:
        ds.close()
    report = (out_dir / "report.md").read_text()
    write_text_atomic(out_dir / "report.md", report.rstrip("\n") + "\n\n" + failures_markdown(vis) + "\n")
    return vis


def masks_markdown(metrics: dict[str, Any]) -> str:
    """Pose accuracy with detected masks beside GT masks (both IoU conventions), and the mask AP."""
    fmt = lambda v: "–" if v is None else f"{v:.1f}"  # noqa: E731
    lines = ["## Detected masks vs ground-truth masks", "",
             "Pose metrics (%) with the run's own segmenter's masks, categories and scores (`detected`) and "
             "with the ground-truth masks at score 1 (`gt`, in `gt_masks/`).", "",
             "| masks | IoU convention | " + " | ".join(METRIC_KEYS) + " |",
             "|---|---|" + "---|" * len(METRIC_KEYS)]
    for label, mean in (("detected", metrics["mean"]), ("gt", metrics["gt_masks"]["mean"])):
        for conv in metrics["iou_conventions"]:
            lines.append(f"| {label} | {conv} | " + " | ".join(fmt(mean[conv][k]) for k in METRIC_KEYS) + " |")
    lines += ["", "The Chamfer table above pairs detections with GT instances (mask IoU >= 0.5); "
                  "`metrics.json` → `chamfer` is the GT-mask table of every instance (`gt_masks/report.md`)."]
    if metrics["gt_masks"].get("vis"):
        v = metrics["gt_masks"]["vis"]
        lines += ["", f"Failure cases with GT masks: [{v}/]({v}/) (linked from `{GT_MASKS}/report.md`)."]
    seg = metrics.get("segmentation")
    if seg:
        lines += ["", f"COCO mask AP (pycocotools, `{seg['files'][0]}` / `{seg['files'][1]}`): "
                      f"AP {fmt(seg['AP'])}, AP50 {fmt(seg['AP50'])}, AP75 {fmt(seg['AP75'])}.", "",
                  "| category | AP | AP50 | AP75 | GT | detections |", "|---|---|---|---|---|---|"]
        for name, c in seg["per_category"].items():
            lines.append(f"| {name} | {fmt(c['AP'])} | {fmt(c['AP50'])} | {fmt(c['AP75'])} | {c['gt']} | "
                         f"{c['detections']} |")
        if seg.get("errors"):
            lines += ["", format_mask_errors(seg["errors"])]
    return "\n".join(lines)
