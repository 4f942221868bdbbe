"""VOC all-points average precision, as the NOCS/SPD evaluator computes it.

Predictions of one class are pooled over all images and ranked by descending score.
precision_k = TP_k / k, recall_k = TP_k / n_gt (recall rounded to float32, as published).
Both are padded (precision with 0 at both ends, recall with 0 and 1), precision is made
non-increasing from the right, and AP = sum over recall steps of delta-recall * precision.

A class without any ground truth has no defined AP: NaN here (the published code gives 0
when there are also no predictions and NaN otherwise); callers exclude NaN from means.
"""
from __future__ import annotations

import numpy as np


def score_order(scores: np.ndarray) -> np.ndarray:
    """Indices ranking scores high to low; ties: later entries first (reversed stable sort)."""
    return np.argsort(np.asarray(scores), kind="stable")[::-1]


def voc_ap(tp_ranked: np.ndarray, n_gt: int) -> np.ndarray:
    """AP from true-positive flags already ranked by score.

    tp_ranked: (N, ...) bool, one column per threshold; n_gt: number of ground truths.
    Returns (...) float64 in [0, 1]; NaN if n_gt == 0.
    """
    tp = np.asarray(tp_ranked, bool)
    tail = tp.shape[1:]
    if n_gt <= 0:
        return np.full(tail, np.nan)
    N = tp.shape[0]
    if N == 0:
        return np.zeros(tail)
    cum = np.cumsum(tp, axis=0, dtype=np.int64)
    ranks = np.arange(1, N + 1, dtype=np.int64).reshape((N,) + (1,) * len(tail))
    prec = cum / ranks
    rec = (cum.astype(np.float32) / np.float32(n_gt)).astype(np.float64)
    pad = np.zeros((1,) + tail)
    prec = np.concatenate([pad, prec, pad], axis=0)
    rec = np.concatenate([pad, rec, pad + 1.0], axis=0)
    prec = np.maximum.accumulate(prec[::-1], axis=0)[::-1]
    drec = rec[1:] - rec[:-1]
    return np.sum(np.where(drec != 0, drec * prec[1:], 0.0), axis=0)


def average_precision(matched: np.ndarray, scores: np.ndarray, n_gt: int) -> np.ndarray:
    """AP of pooled predictions: matched (N, ...) bool (TP flags), scores (N,) -> (...)."""
    matched = np.asarray(matched, bool)
    if len(matched) != len(scores):
        raise ValueError(f"average_precision: {len(matched)} match rows but {len(scores)} scores")
    return voc_ap(matched[score_order(scores)], n_gt)
