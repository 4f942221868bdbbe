"""The NOCS evaluation protocol over a whole prediction set (SPD's ``compute_mAP`` semantics).

Per IoU convention (``legacy`` = published numbers, ``correct`` = true axis-aligned bounds,
optional ``oriented`` = exact box IoU):

1. Per frame and class, predictions are ordered by descending score and greedily matched
   to GTs at each IoU threshold 0.00..1.00 (strict IoU > threshold).
2. Pose matching uses only the predictions and GTs matched at IoU > 0.1 *under that same
   convention*, re-matched greedily by (degree + cm) at each (degree, cm) threshold pair
   (degrees 0..60 plus 360, cm 0..10 step 0.5 plus 100; both inclusive).
3. AP per class pools all frames (VOC all-points); the mean is over classes that have GT.

Symmetry: a GT is y-symmetric if its class is in ``symmetric`` or (its class is in
``handle_symmetric`` and its handle is not visible). Symmetric pairs take the max IoU over
20 rotations of the prediction about its y axis and the angle between y axes.

A class with no GT in the whole set has AP NaN (null in JSON) and is left out of the mean;
a class with GT but no IoU>0.1 match has pose AP 0. Frames without GT and predictions do
not change anything. Predictions with NaN poses are detections that match nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from drpose.eval.ap import average_precision
from drpose.eval.errors import pose_errors
from drpose.eval.iou import CONVENTIONS, pair_ious
from drpose.eval.matching import build_problems, iou_matching, pose_matching
from drpose.eval.predictions import PredictionSet

NOCS_CATEGORIES = ("bottle", "bowl", "camera", "can", "laptop", "mug")
DEFAULT_SYMMETRIC = ("bottle", "bowl", "can")
DEFAULT_HANDLE_SYMMETRIC = ("mug",)
DEFAULT_CONVENTIONS = ("legacy", "correct")

# Threshold lists exactly as the published evaluate.py builds them.
IOU_THRESHOLDS = np.array([i / 100 for i in range(101)])
DEGREE_THRESHOLDS = np.array(list(range(0, 61)) + [360], dtype=np.float64)
SHIFT_THRESHOLDS = np.array([i / 2 for i in range(21)] + [100], dtype=np.float64)
IOU_POSE_THRESHOLD = 0.1

# Reported columns in the paper's order: (key, label, kind, thresholds).
METRICS = (
    ("3D25", "3D25", "iou", (0.25,)),
    ("3D50", "3D50", "iou", (0.50,)),
    ("3D75", "3D75", "iou", (0.75,)),
    ("5deg2cm", "5°2cm", "pose", (5, 2)),
    ("5deg5cm", "5°5cm", "pose", (5, 5)),
    ("10deg2cm", "10°2cm", "pose", (10, 2)),
    ("10deg5cm", "10°5cm", "pose", (10, 5)),
)
METRIC_KEYS = tuple(m[0] for m in METRICS)


def _index(values: np.ndarray, v: float) -> int:
    hit = np.flatnonzero(values == v)
    if len(hit) != 1:
        raise ValueError(f"threshold {v} not in the list")
    return int(hit[0])


@dataclass(frozen=True)
class EvalSettings:
    """Resolved category names and symmetry rules (validated by :func:`resolve_settings`)."""

    categories: tuple[str, ...] = NOCS_CATEGORIES
    symmetric: tuple[str, ...] = DEFAULT_SYMMETRIC
    handle_symmetric: tuple[str, ...] = DEFAULT_HANDLE_SYMMETRIC
    conventions: tuple[str, ...] = DEFAULT_CONVENTIONS
    full_pose_grid: bool = False


def resolve_settings(categories: Sequence[str] | None = None, symmetric: Sequence[str] | None = None,
                     handle_symmetric: Sequence[str] | None = None,
                     iou_conventions: Sequence[str] = DEFAULT_CONVENTIONS, full_pose_grid: bool = False
                     ) -> EvalSettings:
    """Fill defaults and validate names.

    Defaults: the six NOCS categories; symmetric = bottle/bowl/can and handle_symmetric =
    mug, each restricted to the categories present. Explicit names must be categories.
    """
    cats = tuple(NOCS_CATEGORIES if categories is None else categories)
    if not cats:
        raise ValueError("categories: empty list")
    if len(set(cats)) != len(cats):
        raise ValueError(f"categories: duplicate names in {list(cats)}")
    if any(not isinstance(c, str) or not c.strip() for c in cats):
        raise ValueError(f"categories: names must be non-empty strings, got {list(cats)}")

    def pick(names, default, what):
        if names is None:
            return tuple(c for c in default if c in cats)
        names = tuple(names)
        unknown = [n for n in names if n not in cats]
        if unknown:
            raise ValueError(f"{what}: {unknown} not in categories {list(cats)}")
        return tuple(c for c in cats if c in names)

    sym = pick(symmetric, DEFAULT_SYMMETRIC, "symmetric")
    hsym = pick(handle_symmetric, DEFAULT_HANDLE_SYMMETRIC, "handle_symmetric")
    convs = tuple(iou_conventions)
    bad = [c for c in convs if c not in CONVENTIONS]
    if bad or not convs or len(set(convs)) != len(convs):
        raise ValueError(f"iou conventions: got {list(convs)}; choose distinct names from {list(CONVENTIONS)}")
    return EvalSettings(cats, sym, hsym, convs, bool(full_pose_grid))


@dataclass
class ConventionResult:
    """AP arrays of one IoU convention, as fractions (NaN = undefined or not computed).

    iou_ap: (C, 101); pose_ap: (C, 62, 22) over DEGREE_THRESHOLDS x SHIFT_THRESHOLDS;
    n_pose_gt: (C,) GTs matched at IoU > 0.1 (the pose-AP recall denominator).
    """

    iou_ap: np.ndarray
    pose_ap: np.ndarray
    n_pose_gt: np.ndarray


@dataclass
class EvalResult:
    settings: EvalSettings
    n_frames: int
    n_gt: np.ndarray  # (C,)
    n_pred: np.ndarray  # (C,)
    pose_computed: np.ndarray  # (62, 22) bool
    conventions: dict[str, ConventionResult] = field(default_factory=dict)

    @property
    def has_gt(self) -> np.ndarray:
        return self.n_gt > 0

    def class_metrics(self, convention: str) -> np.ndarray:
        """(C, 7) fractions in METRICS order (NaN for classes without GT)."""
        r = self.conventions[convention]
        cols = []
        for _, _, kind, th in METRICS:
            if kind == "iou":
                cols.append(r.iou_ap[:, _index(IOU_THRESHOLDS, th[0])])
            else:
                cols.append(r.pose_ap[:, _index(DEGREE_THRESHOLDS, th[0]), _index(SHIFT_THRESHOLDS, th[1])])
        return np.stack(cols, axis=1)

    def _mean(self, a: np.ndarray) -> np.ndarray:
        """Mean over classes with GT along axis 0 (NaN if no class has GT)."""
        if not self.has_gt.any():
            return np.full(a.shape[1:], np.nan)
        return a[self.has_gt].mean(axis=0)

    def mean_metrics(self, convention: str) -> np.ndarray:
        """(7,) fractions: mean over classes with GT."""
        return self._mean(self.class_metrics(convention))

    def curves(self, convention: str) -> dict[str, np.ndarray]:
        """AP curves like the published plots, per class (C, n) and mean (n,), fractions.

        iou: AP vs IoU thresholds; degree: AP vs 0..60 degrees at 100 cm; shift: AP vs
        0..10 cm at 360 degrees.
        """
        r = self.conventions[convention]
        deg = r.pose_ap[:, :-1, -1]
        sh = r.pose_ap[:, -1, :-1]
        return {"iou": r.iou_ap, "iou_mean": self._mean(r.iou_ap), "degree": deg, "degree_mean": self._mean(deg),
                "shift": sh, "shift_mean": self._mean(sh)}

    def to_dict(self, include_grid: bool | None = None) -> dict[str, Any]:
        """The metrics.json object (AP in percent, NaN as null)."""
        s = self.settings
        pct = lambda a: [None if not np.isfinite(v) else float(100.0 * v) for v in np.ravel(a)]  # noqa: E731
        out: dict[str, Any] = {
            "format": "drpose-metrics/1",
            "categories": list(s.categories),
            "symmetric": list(s.symmetric),
            "handle_symmetric": list(s.handle_symmetric),
            "iou_conventions": list(s.conventions),
            "num_frames": int(self.n_frames),
            "mean": {}, "per_class": {c: {} for c in s.categories},
        }
        for conv in s.conventions:
            out["mean"][conv] = dict(zip(METRIC_KEYS, pct(self.mean_metrics(conv))))
            cm = self.class_metrics(conv)
            for i, c in enumerate(s.categories):
                out["per_class"][c][conv] = dict(zip(METRIC_KEYS, pct(cm[i])))
        out["counts"] = {c: {"gt": int(self.n_gt[i]), "pred": int(self.n_pred[i]),
                             **{f"gt_matched_iou0.1_{conv}": int(self.conventions[conv].n_pose_gt[i])
                                for conv in s.conventions}}
                         for i, c in enumerate(s.categories)}
        curves: dict[str, Any] = {"iou_thresholds": [float(v) for v in IOU_THRESHOLDS],
                                  "degree_thresholds": [float(v) for v in DEGREE_THRESHOLDS[:-1]],
                                  "degree_curve_at_cm": float(SHIFT_THRESHOLDS[-1]),
                                  "shift_thresholds": [float(v) for v in SHIFT_THRESHOLDS[:-1]],
                                  "shift_curve_at_deg": float(DEGREE_THRESHOLDS[-1])}
        for conv in s.conventions:
            cv = self.curves(conv)
            curves[conv] = {
                name: {**{c: pct(cv[name][i]) for i, c in enumerate(s.categories)}, "mean": pct(cv[name + "_mean"])}
                for name in ("iou", "degree", "shift")}
        out["curves"] = curves
        if include_grid if include_grid is not None else s.full_pose_grid:
            grid = lambda a: [pct(row) for row in a]  # noqa: E731  (62 rows of 22, NaN -> null)
            out["pose_ap_grid"] = {
                "degree_thresholds": [float(v) for v in DEGREE_THRESHOLDS],
                "shift_thresholds": [float(v) for v in SHIFT_THRESHOLDS],
                **{conv: {c: grid(self.conventions[conv].pose_ap[i]) for i, c in enumerate(s.categories)}
                   for conv in s.conventions}}
        out["protocol"] = {
            "iou_pose_threshold": IOU_POSE_THRESHOLD,
            "matching": "per frame and class, greedy by descending score; IoU > thr (strict); "
                        "pose among IoU>0.1 matches of the same convention, degree <= d and cm <= s",
            "ap": "VOC all-points; mean over classes with GT (classes without GT: null, excluded)",
            "legacy": "published NOCS/SPD evaluator: bounds taken across x/y/z per corner (axis-0 quirk)",
            "correct": "true per-axis bounds of the transformed corners (camera-frame axis-aligned)",
            "oriented": "exact IoU of the oriented boxes",
        }
        return out


def _pose_threshold_pairs(full: bool) -> np.ndarray:
    """Boolean (62, 22) mask of (degree, cm) pairs to evaluate."""
    mask = np.zeros((len(DEGREE_THRESHOLDS), len(SHIFT_THRESHOLDS)), bool)
    if full:
        mask[:] = True
        return mask
    mask[:, -1] = True  # AP vs degrees (at 100 cm)
    mask[-1, :] = True  # AP vs cm (at 360 degrees)
    for _, _, kind, th in METRICS:
        if kind == "pose":
            mask[_index(DEGREE_THRESHOLDS, th[0]), _index(SHIFT_THRESHOLDS, th[1])] = True
    return mask


def gt_symmetric(class_ids: np.ndarray, handle_visible: np.ndarray, settings: EvalSettings) -> np.ndarray:
    """The protocol's y-symmetry of each GT (module docstring): its category is in
    ``settings.symmetric``, or in ``settings.handle_symmetric`` with the handle hidden.

    class_ids: (N,) 1-based; handle_visible: (N,) bool. Returns (N,) bool.
    """
    cats = settings.categories
    sym = np.array([c in settings.symmetric for c in cats], bool)
    hsym = np.array([c in settings.handle_symmetric for c in cats], bool)
    c = np.asarray(class_ids, np.int64) - 1
    return sym[c] | (hsym[c] & ~np.asarray(handle_visible, bool))


def compute_metrics(predictions: PredictionSet, categories: Sequence[str] | None = None,
                    symmetric: Sequence[str] | None = None, handle_symmetric: Sequence[str] | None = None,
                    iou_conventions: Sequence[str] = DEFAULT_CONVENTIONS, full_pose_grid: bool = False,
                    settings: EvalSettings | None = None) -> EvalResult:
    """Evaluate a prediction set under the NOCS protocol for each IoU convention."""
    st = settings or resolve_settings(categories, symmetric, handle_symmetric, iou_conventions, full_pose_grid)
    P = predictions
    C = len(st.categories)
    P.check_categories(C)

    # Canonical order: frame, class, then score high->low (ties: later original index first,
    # i.e. a reversed stable sort, as the published per-class argsort()[::-1]).
    ng, npred = len(P.gt_class_ids), len(P.pred_class_ids)
    go = np.lexsort((np.arange(ng), P.gt_class_ids, P.gt_frame))
    po = np.lexsort((-np.arange(npred), -P.pred_scores, P.pred_class_ids, P.pred_frame))
    g_cls, g_RT, g_sz = P.gt_class_ids[go] - 1, P.gt_RTs[go], P.gt_scales[go]
    g_sym = gt_symmetric(P.gt_class_ids[go], P.gt_handle_visibility[go], st)
    p_cls, p_RT, p_sz, p_score = P.pred_class_ids[po] - 1, P.pred_RTs[po], P.pred_scales[po], P.pred_scores[po]
    g_key = P.gt_frame[go] * C + g_cls
    p_key = P.pred_frame[po] * C + p_cls

    n_gt = np.bincount(g_cls, minlength=C)[:C] if ng else np.zeros(C, np.int64)
    n_pred = np.bincount(p_cls, minlength=C)[:C] if npred else np.zeros(C, np.int64)
    mask = _pose_threshold_pairs(st.full_pose_grid)
    di, si = np.nonzero(mask)
    t01 = _index(IOU_THRESHOLDS, IOU_POSE_THRESHOLD)

    prob = build_problems(p_key, g_key)
    ious = pair_ious(p_RT[prob.pair_pred], p_sz[prob.pair_pred], g_RT[prob.pair_gt], g_sz[prob.pair_gt],
                     g_sym[prob.pair_gt], st.conventions)
    res = EvalResult(st, len(P), n_gt, n_pred, mask)
    for conv in st.conventions:
        pm, gm = iou_matching(prob, ious[conv], IOU_THRESHOLDS)
        iou_ap = np.full((C, len(IOU_THRESHOLDS)), np.nan)
        for c in range(C):
            rows = p_cls == c
            iou_ap[c] = average_precision(pm[rows] >= 0, p_score[rows], int(n_gt[c]))

        # Pose stage on the IoU > 0.1 matches of this convention.
        sp = np.flatnonzero(pm[:, t01] >= 0)
        sg = np.flatnonzero(gm[:, t01])
        sprob = build_problems(p_key[sp], g_key[sg])
        pp, pg = sp[sprob.pair_pred], sg[sprob.pair_gt]
        deg, cm = pose_errors(p_RT[pp], g_RT[pg], g_sym[pg])
        ppm, _ = pose_matching(sprob, deg, cm, DEGREE_THRESHOLDS[di], SHIFT_THRESHOLDS[si])
        n_pose_gt = np.bincount(g_cls[sg], minlength=C)[:C] if len(sg) else np.zeros(C, np.int64)
        pose_ap = np.full((C, len(DEGREE_THRESHOLDS), len(SHIFT_THRESHOLDS)), np.nan)
        for c in range(C):
            if n_gt[c] == 0:
                continue
            rows = p_cls[sp] == c
            if n_pose_gt[c] == 0:
                pose_ap[c, di, si] = 0.0
            else:
                pose_ap[c, di, si] = average_precision(ppm[rows] >= 0, p_score[sp][rows], int(n_pose_gt[c]))
        res.conventions[conv] = ConventionResult(iou_ap, pose_ap, n_pose_gt)
    return res
