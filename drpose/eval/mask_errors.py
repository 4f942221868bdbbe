"""Where a segmenter's mask AP goes: each GT instance's outcome and each unmatched detection's kind.

COCO AP says how much is lost, not why. This breakdown (docs/evaluation.md, "Mask errors") sorts
every non-crowd GT instance of a COCO ground truth by what the detections did with it, at one IoU
threshold ``t`` (0.5 by default, the AP50 one), testing in this order:

* ``found``       -- a detection of its category overlaps it at IoU >= t (it can count for AP at t);
* ``wrong_class`` -- a detection of another category does (the mask is right, the name is not);
* ``merged``      -- one detection holds >= t of its pixels and >= t of another GT instance's;
* ``poor_mask``   -- a detection overlaps it at IoU >= 0.1 (located; the mask too far off);
* ``missed``      -- nothing overlaps it at IoU >= 0.1.

Detections that overlap no GT instance at IoU >= t (false positives of every category at t) are
``inside_gt`` (>= half their pixels inside one GT instance: a fragment or a duplicate),
``spanning`` (>= half inside GT instances, but no one holds half) or ``background`` (distractors,
table, empty space). The share ``found`` bounds the recall every category's AP50 can reach; the
unmatched detections and their scores say what the ranking pays for.

Intersections come from pycocotools' RLE IoU and areas (I = IoU (A_d + A_g) / (1 + IoU)), so no
mask is decoded. All detections count (COCO AP keeps at most 100 per image and category).
"""
from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Mapping

import numpy as np

GT_OUTCOMES = ("found", "wrong_class", "merged", "poor_mask", "missed")
DET_KINDS = ("inside_gt", "spanning", "background")
LOCATED_IOU = 0.1
HIGH_SCORE = 0.5

__all__ = ["GT_OUTCOMES", "DET_KINDS", "overlaps", "gt_outcomes", "detection_kinds", "mask_errors",
           "format_mask_errors"]


def overlaps(iou: np.ndarray, det_area: np.ndarray, gt_area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shares of pixels from IoUs: iou (D, G), det_area (D,), gt_area (G,) ->
    (of_gt (D, G): |d & g| / |g|, of_det (D, G): |d & g| / |d|); 0 where an area is 0."""
    iou = np.asarray(iou, dtype=np.float64).reshape(len(det_area), len(gt_area))
    inter = iou * (det_area[:, None] + gt_area[None, :]) / (1.0 + iou)
    with np.errstate(divide="ignore", invalid="ignore"):
        of_gt = np.where(gt_area[None, :] > 0, inter / gt_area[None, :], 0.0)
        of_det = np.where(det_area[:, None] > 0, inter / det_area[:, None], 0.0)
    return of_gt, of_det


def gt_outcomes(iou: np.ndarray, of_gt: np.ndarray, det_cat: np.ndarray, gt_cat: np.ndarray,
                t: float = 0.5) -> tuple[list[str], list[int]]:
    """Outcome of each GT instance (module docstring): iou, of_gt (D, G), det_cat (D,), gt_cat (G,)
    -> (outcome per GT, the category id a ``wrong_class`` GT was given, else -1)."""
    D, G = len(det_cat), len(gt_cat)
    out, given = [], []
    for j in range(G):
        col = iou[:, j] if D else np.zeros(0)
        same = det_cat == gt_cat[j]
        given_j = -1
        if D and (col[same] >= t).any():
            k = "found"
        elif D and (col >= t).any():
            k, given_j = "wrong_class", int(det_cat[int(np.argmax(col))])
        elif D and G > 1 and any(((of_gt[:, j] >= t) & (np.delete(of_gt, j, axis=1) >= t).any(axis=1)).tolist()):
            k = "merged"
        elif D and (col >= LOCATED_IOU).any():
            k = "poor_mask"
        else:
            k = "missed"
        out.append(k)
        given.append(given_j)
    return out, given


def detection_kinds(iou: np.ndarray, of_det: np.ndarray, t: float = 0.5) -> list[str | None]:
    """Kind of each detection (module docstring): iou, of_det (D, G) -> None for a detection that
    overlaps some GT instance at IoU >= t, else ``inside_gt`` / ``spanning`` / ``background``."""
    kinds: list[str | None] = []
    for k in range(iou.shape[0]):
        if iou.shape[1] and iou[k].max() >= t:
            kinds.append(None)
        elif iou.shape[1] and of_det[k].max() >= 0.5:
            kinds.append("inside_gt")
        elif iou.shape[1] and of_det[k].sum() >= 0.5:
            kinds.append("spanning")
        else:
            kinds.append("background")
    return kinds


def _rle(seg: Any, size: tuple[int, int], what: str) -> dict:
    """A checked segmentation (RLE or polygons) as pycocotools' compressed RLE (counts bytes)."""
    from pycocotools import mask as mask_util

    from drpose.eval.coco import _check_rle

    if isinstance(seg, list):  # polygons (checked by _check_gt): one merged RLE
        return mask_util.merge(mask_util.frPyObjects(seg, *size))
    r = _check_rle(seg, what)
    return {"size": r["size"], "counts": r["counts"].encode("ascii")}


def _pct(n: int, total: int) -> float | None:
    return round(100.0 * n / total, 1) if total else None


def mask_errors(gt: Mapping | str | Path, results: list | str | Path, *, t: float = 0.5) -> dict[str, Any]:
    """The breakdown of the module docstring for a COCO ground truth and results (dicts or files,
    checked as :func:`drpose.eval.coco.mask_ap` checks them).

    Returns ``{"iou", "gt_instances", "gt": {outcome: {"n", "percent", "median_area"}},
    "per_category": {name: {outcome: n}}, "confusions": {"gt_name->given_name": n},
    "detections", "unmatched": {kind: {"n", "high_score", "median_score"}}}``; ``high_score``
    counts scores >= 0.5.
    """
    from pycocotools import mask as mask_util

    from drpose.eval.coco import _check_gt, _check_results, load_coco

    if not 0.0 < float(t) <= 1.0:
        raise ValueError(f"t: expected an IoU threshold in (0, 1], got {t!r}")
    gt_src = str(gt) if isinstance(gt, (str, Path)) else "gt"
    res_src = str(results) if isinstance(results, (str, Path)) else "results"
    gt_obj = _check_gt(load_coco(gt) if isinstance(gt, (str, Path)) else gt, gt_src)
    sizes = {int(im["id"]): (int(im["height"]), int(im["width"])) for im in gt_obj["images"]}
    names = {int(c["id"]): str(c["name"]) for c in gt_obj["categories"]}
    dets = _check_results(load_coco(results) if isinstance(results, (str, Path)) else results, res_src,
                          sizes, names)

    gts_by, dets_by = defaultdict(list), defaultdict(list)
    for a in gt_obj["annotations"]:
        if not a.get("iscrowd", 0):
            gts_by[int(a["image_id"])].append(a)
    for d in dets:
        dets_by[int(d["image_id"])].append(d)

    outcome_areas: dict[str, list[float]] = {k: [] for k in GT_OUTCOMES}
    per_category = {n: Counter() for n in names.values()}
    confusions: Counter = Counter()
    unmatched: dict[str, list[float]] = {k: [] for k in DET_KINDS}
    for image_id in sizes:
        G, Dt = gts_by.get(image_id, []), dets_by.get(image_id, [])
        g_rle = [_rle(a["segmentation"], sizes[image_id], f"{gt_src}: annotation {a['id']}") for a in G]
        d_rle = [{"size": d["segmentation"]["size"], "counts": d["segmentation"]["counts"].encode("ascii")}
                 for d in Dt]  # already checked and compressed by _check_results
        g_area = np.array([float(mask_util.area(r)) for r in g_rle], dtype=np.float64)
        d_area = np.array([float(mask_util.area(r)) for r in d_rle], dtype=np.float64)
        if G and Dt:
            iou = np.asarray(mask_util.iou(d_rle, g_rle, [0] * len(G)), dtype=np.float64).reshape(len(Dt), len(G))
        else:
            iou = np.zeros((len(Dt), len(G)))
        of_gt, of_det = overlaps(iou, d_area, g_area)
        det_cat = np.array([int(d["category_id"]) for d in Dt], dtype=np.int64)
        gt_cat = np.array([int(a["category_id"]) for a in G], dtype=np.int64)
        outs, given = gt_outcomes(iou, of_gt, det_cat, gt_cat, t)
        for j, (k, gk) in enumerate(zip(outs, given)):
            outcome_areas[k].append(g_area[j])
            per_category[names[int(gt_cat[j])]][k] += 1
            if k == "wrong_class":
                confusions[f"{names[int(gt_cat[j])]}->{names[gk]}"] += 1
        for d, kind in zip(Dt, detection_kinds(iou, of_det, t)):
            if kind is not None:
                unmatched[kind].append(float(d["score"]))

    n_gt = sum(len(v) for v in outcome_areas.values())
    return {
        "iou": float(t),
        "gt_instances": n_gt,
        "gt": {k: {"n": len(v), "percent": _pct(len(v), n_gt),
                   "median_area": float(np.median(v)) if v else None} for k, v in outcome_areas.items()},
        "per_category": {n: {k: int(c[k]) for k in GT_OUTCOMES} for n, c in per_category.items()},
        "confusions": dict(confusions.most_common()),
        "detections": len(dets),
        "unmatched": {k: {"n": len(v), "high_score": int(sum(s >= HIGH_SCORE for s in v)),
                          "median_score": float(np.median(v)) if v else None} for k, v in unmatched.items()},
    }


def format_mask_errors(errors: Mapping[str, Any], confusions: int = 3) -> str:
    """One markdown paragraph of a :func:`mask_errors` result: the GT outcomes in percent, the
    commonest ``confusions`` wrong names and the unmatched detections (how many score >= 0.5)."""
    n = errors["gt_instances"]
    if not n:
        return f"Mask errors at IoU {errors['iou']:g}: no GT instances."
    outcomes = ", ".join(f"{k.replace('_', ' ')} {errors['gt'][k]['percent']:.1f} %" for k in GT_OUTCOMES)
    text = f"Where the {n} GT instances went at mask IoU {errors['iou']:g} (`mask_errors`): {outcomes}"
    top = list(errors["confusions"].items())[:confusions]
    if top:
        text += " (commonest wrong names: " + ", ".join(f"{k.replace('->', ' as ')} {v}" for k, v in top) + ")"
    un = errors["unmatched"]
    total = sum(v["n"] for v in un.values())
    text += (f". Detections matching no GT instance: {total} of {errors['detections']}, "
             + ", ".join(f"{k.replace('_', ' ')} {v['n']} ({v['high_score']} scoring >= {HIGH_SCORE:g})"
                         for k, v in un.items()) + ".")
    return text
