"""Failure cases of an evaluation: per-instance errors, the worst instances per category, overlays.

What a user needs to see *why* a category scores low (docs/evaluation.md, "Failure cases"):

* :func:`instance_errors` -- for every GT instance the prediction made for it (the pairing is
  the caller's: the evaluate stage pairs a GT with the estimate from its own mask, or from the
  detection whose mask overlaps it at IoU >= 0.5) and its errors *as the metrics compute them*:
  :func:`drpose.eval.errors.pose_errors` with the protocol's symmetry rule (:func:`gt_symmetric`:
  the angle between y axes for symmetric categories and for mugs with a hidden handle), the 3D
  IoU (``correct`` convention, :func:`drpose.eval.iou.pair_ious`) and the size ratio.
  Instances without a usable prediction (not detected, too few points, RANSAC failure) are
  *missed*: counted and listed, never ranked as 180-degree errors.
* :func:`worst_instances` -- per category the N instances of largest rotation error.
* :func:`instance_tile`, :func:`write_failure_vis` -- the overlays (GT box green, predicted box
  red, the mask the estimator used yellow, the errors printed) tiled into one PNG per category,
  the error histograms (:func:`drpose.eval.plots.plot_error_histograms`) and ``failures.json``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from drpose.eval.errors import pose_errors, rotation_part
from drpose.eval.iou import pair_ious
from drpose.eval.predictions import PredictionSet
from drpose.eval.protocol import EvalSettings, gt_symmetric
from drpose.utils.io import atomic_path, write_json_atomic

__all__ = ["InstanceErrors", "gt_symmetric", "instance_errors", "worst_instances", "instance_tile",
           "write_failure_vis", "NOT_DETECTED"]

NOT_DETECTED = "not detected"
GT_COLOR, PRED_COLOR, MASK_COLOR = (0, 230, 0), (255, 40, 40), (255, 220, 0)
TILE = 256  # pixels per overlay tile (square)
COLS = 4  # tiles per row of a category page


@dataclass
class InstanceErrors:
    """Per GT instance of a :class:`PredictionSet`, in its GT order (N rows).

    frame: row into ``PredictionSet.frames``; gt: the GT's index in its frame; class_id:
    1-based; pred: flat index into the prediction arrays, -1 without one; symmetric: the
    protocol's y-symmetry; deg (degrees), cm, iou (3D IoU, correct convention), size_ratio
    (cube root of predicted / GT box volume, metric): NaN where missed; missed: no usable
    prediction; reason: '' or why it is missed (``NOT_DETECTED`` or the estimator's status).
    """

    frame: np.ndarray
    gt: np.ndarray
    class_id: np.ndarray
    pred: np.ndarray
    symmetric: np.ndarray
    deg: np.ndarray
    cm: np.ndarray
    iou: np.ndarray
    size_ratio: np.ndarray
    missed: np.ndarray
    reason: list[str]

    def __len__(self) -> int:
        return len(self.class_id)


def _box_volume(sRT: np.ndarray, size: np.ndarray) -> np.ndarray:
    """|det(sR)| * prod(size): (N, 4, 4), (N, 3) -> (N,) metric box volumes."""
    return np.abs(np.linalg.det(sRT[:, :3, :3])) * np.prod(size, axis=-1)


def instance_errors(preds: PredictionSet, gt_pred: Sequence[Sequence[int]], settings: EvalSettings,
                    pred_status: Sequence[str] | None = None) -> InstanceErrors:
    """Errors of the prediction made for each GT instance.

    gt_pred[f][g]: the index, among frame f's predictions, of the one made for GT g of frame
    f, or -1 (not detected); a prediction serves at most one GT and has the GT's class.
    pred_status: (Np,) the estimator's status per prediction, the reason a non-finite one is
    missed (default 'failed fit'). Raises ValueError naming the frame on a bad pairing.
    """
    P = preds
    if len(gt_pred) != len(P.frames):
        raise ValueError(f"gt_pred: {len(gt_pred)} frames, the predictions have {len(P.frames)}")
    gb = np.searchsorted(P.gt_frame, np.arange(len(P.frames) + 1))
    pb = np.searchsorted(P.pred_frame, np.arange(len(P.frames) + 1))
    pred = np.full(len(P.gt_class_ids), -1, np.int64)
    for f, row in enumerate(gt_pred):
        row = np.asarray(row, np.int64).reshape(-1)
        n, m = gb[f + 1] - gb[f], pb[f + 1] - pb[f]
        used = row[row >= 0]
        if len(row) != n or (row < -1).any() or (row >= m).any() or len(np.unique(used)) != len(used):
            raise ValueError(f"gt_pred: frame {P.frames[f]!r}: need {n} distinct indices in -1..{m - 1}, "
                             f"got {row.tolist()}")
        pred[gb[f]:gb[f + 1]] = np.where(row >= 0, row + pb[f], -1)
    has = pred >= 0
    bad = np.flatnonzero(has)[P.pred_class_ids[pred[has]] != P.gt_class_ids[has]]
    if len(bad):
        g = int(bad[0])
        raise ValueError(f"gt_pred: frame {P.frames[P.gt_frame[g]]!r}: GT {g - gb[P.gt_frame[g]]} is paired with a "
                         "prediction of another class")
    sym = gt_symmetric(P.gt_class_ids, P.gt_handle_visibility, settings)
    if pred_status is not None and len(pred_status) != len(P.pred_class_ids):
        raise ValueError(f"pred_status: {len(pred_status)} entries for {len(P.pred_class_ids)} predictions")
    if len(P.pred_class_ids):
        prt, psz = P.pred_RTs[np.maximum(pred, 0)], P.pred_scales[np.maximum(pred, 0)]
    else:  # nothing was predicted anywhere: every GT is missed
        prt, psz = np.full((len(pred), 4, 4), np.nan), np.full((len(pred), 3), np.nan)
    usable = has & np.isfinite(prt).all(axis=(1, 2)) & np.isfinite(psz).all(axis=1)
    nan = np.full(len(pred), np.nan)
    deg, cm, iou, ratio = nan.copy(), nan.copy(), nan.copy(), nan.copy()
    u = np.flatnonzero(usable)
    if len(u):
        deg[u], cm[u] = pose_errors(prt[u], P.gt_RTs[u], sym[u])
        iou[u] = pair_ious(prt[u], psz[u], P.gt_RTs[u], P.gt_scales[u], sym[u], ("correct",))["correct"]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio[u] = np.cbrt(_box_volume(prt[u], psz[u]) / _box_volume(P.gt_RTs[u], P.gt_scales[u]))
    reason = []
    for k in range(len(pred)):
        if usable[k]:
            reason.append("")
        elif not has[k]:
            reason.append(NOT_DETECTED)
        else:
            s = pred_status[pred[k]] if pred_status is not None else "ok"
            reason.append(s if s != "ok" else "failed fit")
    return InstanceErrors(frame=P.gt_frame.copy(), gt=np.arange(len(pred)) - gb[P.gt_frame],
                          class_id=P.gt_class_ids.copy(), pred=pred, symmetric=sym, deg=deg, cm=cm, iou=iou,
                          size_ratio=ratio, missed=~usable, reason=reason)


def worst_instances(deg: np.ndarray, missed: np.ndarray, class_id: np.ndarray, n: int) -> dict[int, np.ndarray]:
    """Per class id, the rows of the ``n`` largest rotation errors among instances not missed.

    deg, missed, class_id: (N,). Worst first; ties go to the lower row; an infinite error
    (a degenerate rotation block) is the worst. Returns {class id: (<= n,) int64} for every
    class present in ``class_id``.
    """
    deg = np.asarray(deg, np.float64)
    missed = np.asarray(missed, bool)
    class_id = np.asarray(class_id, np.int64)
    out = {}
    for c in np.unique(class_id):
        rows = np.flatnonzero((class_id == c) & ~missed)
        order = np.lexsort((rows, -deg[rows]))  # descending error, then ascending row
        out[int(c)] = rows[order][: max(int(n), 0)]
    return out


# ---------------------------------------------------------------------------------- drawing
def _pose(sRT: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
    """sRT (4, 4) -> (s, R (3, 3), t (3,)), or None when it cannot be drawn (non-finite, det <= 0)."""
    sRT = np.asarray(sRT, np.float64)
    if not np.isfinite(sRT).all():
        return None
    det = float(np.linalg.det(sRT[:3, :3]))
    if not det > 0:
        return None
    return float(np.cbrt(det)), rotation_part(sRT), sRT[:3, 3]


def _window(mask: np.ndarray, K: np.ndarray, gt_RT: np.ndarray, gt_size: np.ndarray,
            shape: tuple[int, int]) -> tuple[tuple[float, float], float]:
    """Square window (centre (u, v), side) around the mask and the projected GT box: the object
    stays in view however wrong the prediction is (a far-off predicted box leaves the tile)."""
    from drpose.viz import box_corners, project_points

    us, vs = [], []
    ys, xs = np.nonzero(mask)
    if len(xs):
        us += [xs.min(), xs.max()]
        vs += [ys.min(), ys.max()]
    cam = box_corners(gt_size) @ np.asarray(gt_RT)[:3, :3].T + np.asarray(gt_RT)[:3, 3]
    cam = cam[cam[:, 2] > 1e-3]
    if len(cam):
        uv = project_points(cam, K)
        uv = uv[np.isfinite(uv).all(axis=1)]
        us += [uv[:, 0].min(), uv[:, 0].max()] if len(uv) else []
        vs += [uv[:, 1].min(), uv[:, 1].max()] if len(uv) else []
    h, w = shape
    if not us:
        return ((w - 1) / 2.0, (h - 1) / 2.0), float(max(h, w))
    lo_u, hi_u = max(min(us), -w), min(max(us), 2 * w)  # a box corner near the camera plane projects far away
    lo_v, hi_v = max(min(vs), -h), min(max(vs), 2 * h)
    side = max(1.3 * max(hi_u - lo_u, hi_v - lo_v), 32.0)
    return ((lo_u + hi_u) / 2.0, (lo_v + hi_v) / 2.0), float(side)


def instance_tile(color: np.ndarray, K: np.ndarray, gt_RT: np.ndarray, gt_size: np.ndarray, pred_RT: np.ndarray,
                  pred_size: np.ndarray, mask: np.ndarray, lines: Sequence[str], size: int = TILE) -> np.ndarray:
    """One instance's overlay, zoomed on the object: (size, size, 3) uint8.

    color: (H, W, 3) uint8 frame; K: (3, 3); gt_RT, pred_RT: (4, 4) sRT; gt_size, pred_size: (3,)
    NOCS extents; mask: (H, W) bool, the mask the estimator used (outlined); lines: text printed
    top-left. The GT box is green, the predicted one red (left out if it cannot be drawn).
    """
    from drpose.viz import crop_intrinsics, crop_square, draw_pose, draw_text_lines, mask_outline

    centre, side = _window(mask, K, gt_RT, gt_size, color.shape[:2])
    tile = crop_square(color, centre, side, size)
    Kc = crop_intrinsics(K, centre, side, size)
    edge = mask_outline(crop_square(np.asarray(mask, bool), centre, side, size))
    edge[1:] |= edge[:-1]  # two pixels wide: one is lost in a thumbnail
    tile[edge] = MASK_COLOR
    for sRT, ext, col in ((gt_RT, gt_size, GT_COLOR), (pred_RT, pred_size, PRED_COLOR)):
        pose = _pose(sRT)
        if pose is not None and np.isfinite(ext).all():
            tile = draw_pose(tile, Kc, pose[0], pose[1], pose[2], ext, color=col, axes=False, width=2)
    return draw_text_lines(tile, lines)


def _tile_lines(E: InstanceErrors, r: int, frame_id: Any) -> list[str]:
    sym = " (y axis)" if E.symmetric[r] else ""
    return [f"frame {frame_id} GT {int(E.gt[r])}",
            f"rot {E.deg[r]:.1f} deg{sym}",
            f"trans {E.cm[r]:.2f} cm",
            f"IoU {E.iou[r]:.2f}  size x{E.size_ratio[r]:.2f}"]


def _file_stem(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _jsonable(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def write_failure_vis(errors: InstanceErrors, preds: PredictionSet, categories: Sequence[str], vis_dir: str | Path,
                      n: int, load: Callable[[int, Sequence[int]], tuple[np.ndarray, np.ndarray, np.ndarray]], *,
                      progress: bool = False) -> dict[str, Any]:
    """Write ``vis_dir/worst_<category>.png``, ``vis_dir/errors.png`` and ``vis_dir/failures.json``.

    errors: :func:`instance_errors` of ``preds``; n: instances per category page (>= 1);
    load(frame_row, gt_indices) -> (color (H, W, 3) uint8, K (3, 3), masks (len(gt_indices),
    H, W) bool, the masks the estimator used): called once per frame drawn, in frame order.
    Pages of categories left without a drawn instance are removed, so the folder matches the
    returned summary: {"dir", "worst", "errors_png", "failures_json", "per_class": {name:
    {"gt", "predicted", "missed", "median_deg", "median_cm", "page" (file or None), "drawn"}},
    "missed": total}.
    """
    from PIL import Image
    from tqdm import tqdm

    from drpose.eval.plots import plot_error_histograms
    from drpose.viz import caption, montage

    if int(n) < 1:
        raise ValueError(f"vis_worst: must be >= 1 to draw (0 disables the vis), got {n}")
    E = errors
    vis_dir = Path(vis_dir)
    vis_dir.mkdir(parents=True, exist_ok=True)
    worst = worst_instances(E.deg, E.missed, E.class_id, n)
    need: dict[int, list[int]] = {}
    for rows in worst.values():
        for r in rows:
            need.setdefault(int(E.frame[r]), []).append(int(r))
    tiles: dict[int, np.ndarray] = {}
    for f in tqdm(sorted(need), desc="failure overlays", unit="frame", disable=not progress, dynamic_ncols=True):
        rows = need[f]
        color, K, masks = load(f, [int(E.gt[r]) for r in rows])
        for r, m in zip(rows, masks):
            p = int(E.pred[r])
            tiles[r] = instance_tile(color, K, preds.gt_RTs[r], preds.gt_scales[r], preds.pred_RTs[p],
                                     preds.pred_scales[p], m, _tile_lines(E, r, preds.frames[f]))
    per_class: dict[str, Any] = {}
    written = set()
    for k, name in enumerate(categories, 1):
        rows = np.flatnonzero(E.class_id == k)
        if not len(rows):
            continue
        ok = rows[~E.missed[rows]]
        drawn = worst.get(k, np.zeros(0, np.int64))
        page = None
        if len(drawn):
            page = f"worst_{_file_stem(name)}.png"
            if page in written:  # two names with the same file stem ("power drill", "power_drill")
                page = f"worst_{_file_stem(name)}_{k}.png"
            sym = ("y-axis angle" if E.symmetric[ok].all() else "y-axis angle where symmetric"
                   if E.symmetric[ok].any() else "full rotation")
            head = [f"{name}: the {len(drawn)} worst of {len(ok)} predicted instances by rotation error ({sym}); "
                    f"{len(rows) - len(ok)} missed, not drawn",
                    "green: GT box   red: predicted box   yellow: mask used"]
            img = caption(montage([tiles[int(r)] for r in drawn], cols=min(COLS, len(drawn)), gap=4), head)
            with atomic_path(vis_dir / page, suffix=".png") as tmp:
                Image.fromarray(img).save(tmp, format="PNG")
            written.add(page)
        per_class[name] = {
            "gt": int(len(rows)), "predicted": int(len(ok)), "missed": int(len(rows) - len(ok)),
            "median_deg": _jsonable(np.median(E.deg[ok])) if len(ok) else None,
            "median_cm": _jsonable(np.median(E.cm[ok])) if len(ok) else None,
            "page": page,
            "drawn": [{"frame": preds.frames[int(E.frame[r])], "gt": int(E.gt[r]), "deg": _jsonable(E.deg[r]),
                       "cm": _jsonable(E.cm[r]), "iou": _jsonable(E.iou[r]), "size_ratio": _jsonable(E.size_ratio[r]),
                       "symmetric": bool(E.symmetric[r])} for r in drawn],
        }
    for old in vis_dir.glob("worst_*.png"):  # a page from an earlier evaluation into this folder
        if old.name not in written:
            old.unlink()
    hist = {name: {"deg": E.deg[(E.class_id == k) & ~E.missed], "cm": E.cm[(E.class_id == k) & ~E.missed],
                   "size": E.size_ratio[(E.class_id == k) & ~E.missed]}
            for k, name in enumerate(categories, 1) if name in per_class}
    plot_error_histograms(hist, {name: c["missed"] for name, c in per_class.items()}, vis_dir / "errors.png")
    missed_list = [{"frame": preds.frames[int(E.frame[r])], "gt": int(E.gt[r]),
                    "category": categories[int(E.class_id[r]) - 1], "reason": E.reason[r]}
                   for r in np.flatnonzero(E.missed)]
    write_json_atomic(vis_dir / "failures.json", {
        "format": "drpose-failures/1",
        "ranked_by": "rotation error (degrees) as in the metrics; symmetric GTs: angle between the y axes",
        "worst": {name: c["drawn"] for name, c in per_class.items()},
        "missed": missed_list,
    })
    return {"dir": vis_dir.name, "worst": int(n), "errors_png": "errors.png", "failures_json": "failures.json",
            "per_class": per_class, "missed": len(missed_list)}
