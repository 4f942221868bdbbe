"""Greedy prediction/ground-truth matching of the NOCS protocol, for all thresholds at once.

The protocol matches per image and per class. Predictions are visited by descending
detector score; each one walks the ground truths (GTs) in its own preference order and
takes the first *unmatched* one that is *feasible* at the threshold:

- IoU matching: preference = descending IoU (IoU stored as float32, as published);
  feasible = IoU > threshold (strict). The published loop stops at the first unmatched
  GT whose IoU is not above the threshold, which is the same thing because the walk is
  in descending IoU.
- Pose matching: preference = ascending (degree error + cm error); feasible =
  degree <= d and cm <= s (both inclusive).

Ties in the preference are broken as reversing a stable ascending sort (IoU: higher GT
index first) or as a stable ascending sort (pose: lower GT index first).

The walk is sequential over predictions but independent across images, classes and
thresholds, so it is run as one array program: problems (image, class) are bucketed by
their number of GTs, and step k handles the k-th prediction of every problem in the
bucket for every threshold at once, keeping a (problem, threshold, GT) "taken" mask.
The cost is O(sum over problems of K * G * T) elementwise work in numpy, with a Python
loop only over K (the largest number of same-class predictions in one image).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Problems:
    """Matching problems over flat prediction/GT arrays grouped by problem.

    Predictions of problem b are rows pred_start[b] .. pred_start[b] + n_pred[b] of the
    caller's (already ordered) prediction arrays; GTs likewise. Candidate pairs of problem
    b are laid out row-major at pair_start[b] + i * n_gt[b] + j.
    """

    n_pred: np.ndarray  # (B,)
    n_gt: np.ndarray  # (B,)
    pred_start: np.ndarray  # (B,)
    gt_start: np.ndarray  # (B,)
    pair_start: np.ndarray  # (B,)
    pair_pred: np.ndarray  # (P,) row into the prediction arrays
    pair_gt: np.ndarray  # (P,) row into the GT arrays
    pair_col: np.ndarray  # (P,) j, the GT's index inside its problem
    num_pred: int
    num_gt: int

    @property
    def num_pairs(self) -> int:
        return len(self.pair_pred)


def build_problems(pred_key: np.ndarray, gt_key: np.ndarray) -> Problems:
    """Group sorted keys (e.g. frame * C + class) into problems and enumerate their pairs.

    pred_key: (Np,) int, non-decreasing; gt_key: (Ng,) int, non-decreasing.
    """
    pred_key = np.asarray(pred_key, np.int64)
    gt_key = np.asarray(gt_key, np.int64)
    if np.any(np.diff(pred_key) < 0) or np.any(np.diff(gt_key) < 0):
        raise ValueError("build_problems: keys must be sorted (non-decreasing)")
    keys = np.union1d(pred_key, gt_key)
    ps = np.searchsorted(pred_key, keys, "left")
    n_pred = np.searchsorted(pred_key, keys, "right") - ps
    gs = np.searchsorted(gt_key, keys, "left")
    n_gt = np.searchsorted(gt_key, keys, "right") - gs
    npairs = n_pred * n_gt
    pair_start = np.concatenate([[0], np.cumsum(npairs)[:-1]]).astype(np.int64)
    total = int(npairs.sum())
    b = np.repeat(np.arange(len(keys)), npairs)
    q = np.arange(total) - pair_start[b]
    g = n_gt[b]  # > 0 for every enumerated pair
    i, j = q // g, q % g
    return Problems(n_pred=n_pred, n_gt=n_gt, pred_start=ps, gt_start=gs, pair_start=pair_start,
                    pair_pred=ps[b] + i, pair_gt=gs[b] + j, pair_col=j, num_pred=len(pred_key),
                    num_gt=len(gt_key))


def preference_rank(problems: Problems, key: np.ndarray, ties_high_index_first: bool) -> np.ndarray:
    """Rank (0 = first choice) of each pair's GT in its prediction's walk order.

    key: (P,) ascending preference key (use -IoU for descending IoU). Ties go to the
    higher GT index when ties_high_index_first, else to the lower. Returns (P,) int64.
    """
    P = problems.num_pairs
    col = problems.pair_col
    tie = -col if ties_high_index_first else col
    order = np.lexsort((tie, np.asarray(key), problems.pair_pred))
    block_start = np.arange(P) - col  # a prediction's pairs are contiguous and sort as a block
    rank = np.empty(P, np.int64)
    rank[order] = np.arange(P) - block_start[order]
    return rank


def greedy_match(problems: Problems, rank: np.ndarray, feasible: Callable[[np.ndarray], np.ndarray],
                 n_thresholds: int, max_elements: int = 1 << 22) -> tuple[np.ndarray, np.ndarray]:
    """Run the greedy walk for every problem and threshold.

    rank: (P,) from :func:`preference_rank`; feasible(pair_idx (A, G)) -> (A, G, T) bool.
    Returns pred_match (num_pred, T) int16 — the matched GT's index inside its problem or
    -1 — and gt_matched (num_gt, T) bool.
    """
    T = int(n_thresholds)
    pred_match = np.full((problems.num_pred, T), -1, np.int16)
    gt_matched = np.zeros((problems.num_gt, T), bool)
    n_pred, n_gt = problems.n_pred, problems.n_gt
    both = (n_pred > 0) & (n_gt > 0)
    if n_gt.max(initial=0) > np.iinfo(np.int16).max:
        raise ValueError("greedy_match: more than 32767 GTs of one class in one frame")
    for g in np.unique(n_gt[both]):
        g = int(g)
        cols = np.arange(g)
        bucket = np.flatnonzero(both & (n_gt == g))
        bucket = bucket[np.argsort(-n_pred[bucket], kind="stable")]  # active problems form a prefix
        per = max(1, max_elements // (T * g))
        for c0 in range(0, len(bucket), per):
            cb = bucket[c0:c0 + per]
            npb = n_pred[cb]
            taken = np.zeros((len(cb), T, g), bool)
            for k in range(int(npb[0])):
                A = int(np.count_nonzero(npb > k))
                pidx = problems.pair_start[cb[:A], None] + k * g + cols  # (A, g)
                cand = np.swapaxes(feasible(pidx), 1, 2) & ~taken[:A]  # (A, T, g)
                keyv = np.where(cand, rank[pidx].astype(np.int16)[:, None, :], np.int16(g))
                j = keyv.argmin(axis=-1)  # (A, T)
                hit = cand.any(axis=-1)
                view = taken[:A]
                jj = j[..., None]
                np.put_along_axis(view, jj, np.take_along_axis(view, jj, -1) | hit[..., None], -1)
                pred_match[problems.pred_start[cb[:A]] + k] = np.where(hit, j, -1)
            rows = (problems.gt_start[cb][:, None] + cols).reshape(-1)
            gt_matched[rows] = np.swapaxes(taken, 1, 2).reshape(-1, T)
    return pred_match, gt_matched


def iou_matching(problems: Problems, iou: np.ndarray, thresholds: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """IoU matching at every threshold. iou: (P,) per pair; thresholds: (T,).

    IoU is rounded to float32 first (the published evaluator stores it so) and compared
    against float64 thresholds with a strict '>'.
    """
    iou32 = np.asarray(iou).astype(np.float32).astype(np.float64)
    thr = np.asarray(thresholds, np.float64)
    rank = preference_rank(problems, -iou32, ties_high_index_first=True)
    return greedy_match(problems, rank, lambda p: iou32[p][..., None] > thr, len(thr))


def pose_matching(problems: Problems, deg: np.ndarray, cm: np.ndarray, deg_thresholds: np.ndarray,
                  cm_thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose matching at threshold pairs (deg_thresholds[t], cm_thresholds[t]), t = 0..T-1.

    deg, cm: (P,) per pair errors (inf = never feasible); thresholds: (T,) each, inclusive.
    """
    deg = np.asarray(deg, np.float64)
    cm = np.asarray(cm, np.float64)
    dthr = np.asarray(deg_thresholds, np.float64)
    sthr = np.asarray(cm_thresholds, np.float64)
    if dthr.shape != sthr.shape or dthr.ndim != 1:
        raise ValueError("pose_matching: deg_thresholds and cm_thresholds must be 1-D of equal length")
    rank = preference_rank(problems, deg + cm, ties_high_index_first=False)
    return greedy_match(problems, rank,
                        lambda p: (deg[p][..., None] <= dthr) & (cm[p][..., None] <= sthr), len(dthr))
