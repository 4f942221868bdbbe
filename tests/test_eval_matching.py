"""Vectorised matching and the whole protocol against a slow, literal reference.

The reference below restates the published evaluator's per-frame, per-class,
per-threshold loops (score sort, IoU walk with break/continue, pose walk, pooled AP) in
plain Python, one scalar at a time. The vectorised implementation must agree exactly.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from drpose.eval.matching import build_problems, iou_matching, pose_matching
from drpose.eval.predictions import FrameRecord, PredictionSet
from drpose.eval.protocol import DEGREE_THRESHOLDS, IOU_THRESHOLDS, SHIFT_THRESHOLDS, compute_metrics

# ----------------------------------------------------------------------------------------------
# Slow reference (scalar loops).

SIGNS = [(+1, +1, +1), (+1, +1, -1), (-1, +1, +1), (-1, +1, -1),
         (+1, -1, +1), (+1, -1, -1), (-1, -1, +1), (-1, -1, -1)]


def ref_corners(size, RT):
    pts = np.array([[sx * size[0] / 2, sy * size[1] / 2, sz * size[2] / 2] for sx, sy, sz in SIGNS]).T  # 3x8
    homo = np.vstack([pts, np.ones((1, 8))])
    new = RT @ homo
    return new[:3] / new[3]


def ref_asym_iou(RT1, RT2, s1, s2, axis):
    b1, b2 = ref_corners(s1, RT1), ref_corners(s2, RT2)
    mx1, mn1, mx2, mn2 = b1.max(axis), b1.min(axis), b2.max(axis), b2.min(axis)
    omin, omax = np.maximum(mn1, mn2), np.minimum(mx1, mx2)
    inter = 0.0 if np.min(omax - omin) < 0 else float(np.prod(omax - omin))
    union = float(np.prod(mx1 - mn1)) + float(np.prod(mx2 - mn2)) - inter
    return inter / union


def ref_iou(RT1, RT2, s1, s2, sym, axis):
    if not (np.isfinite(RT1).all() and np.isfinite(s1).all()):
        return 0.0
    if not sym:
        return ref_asym_iou(RT1, RT2, s1, s2, axis)
    best = 0.0
    for i in range(20):
        th = 2 * math.pi * i / 20.0
        Ry = np.array([[np.cos(th), 0, np.sin(th), 0], [0, 1, 0, 0], [-np.sin(th), 0, np.cos(th), 0], [0, 0, 0, 1]])
        best = max(best, ref_asym_iou(RT1 @ Ry, RT2, s1, s2, axis))
    return best


def ref_err(RT1, RT2, sym):
    if not np.isfinite(RT1).all():
        return math.inf, math.inf
    R1 = RT1[:3, :3] / np.cbrt(np.linalg.det(RT1[:3, :3]))
    R2 = RT2[:3, :3] / np.cbrt(np.linalg.det(RT2[:3, :3]))
    if sym:
        y1, y2 = R1 @ np.array([0, 1, 0]), R2 @ np.array([0, 1, 0])
        cos = y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2))
    else:
        cos = (np.trace(R1 @ R2.T) - 1) / 2
    return float(np.arccos(np.clip(cos, -1, 1)) * 180 / np.pi), float(np.linalg.norm(RT1[:3, 3] - RT2[:3, 3]) * 100)


def ref_iou_matches(ov, thresholds):
    """ov: (n_pred sorted by score, n_gt) float32. Published walk with break / continue."""
    npred, ngt = ov.shape
    pm = -np.ones((len(thresholds), npred), int)
    gm = -np.ones((len(thresholds), ngt), int)
    for s, thr in enumerate(thresholds):
        for i in range(npred):
            order = np.argsort(ov[i], kind="stable")[::-1]
            for j in order:
                if gm[s, j] > -1:
                    continue
                iou = float(ov[i, j])
                if iou < thr:
                    break
                if iou > thr:
                    gm[s, j] = i
                    pm[s, i] = j
                    break
    return pm, gm


def ref_pose_matches(err, dlist, slist):
    npred, ngt = err.shape[:2]
    pm = -np.ones((len(dlist), len(slist), npred), int)
    gm = -np.ones((len(dlist), len(slist), ngt), int)
    if npred == 0 or ngt == 0:
        return pm, gm
    for d, dt in enumerate(dlist):
        for s, st in enumerate(slist):
            for i in range(npred):
                order = np.argsort(err[i, :, 0] + err[i, :, 1], kind="stable")
                for j in order:
                    if gm[d, s, j] > -1:
                        continue
                    if err[i, j, 0] > dt or err[i, j, 1] > st:
                        continue
                    gm[d, s, j] = i
                    pm[d, s, i] = j
                    break
    return pm, gm


def ref_ap(match, scores, n_gt):
    if n_gt == 0:
        return math.nan
    order = np.argsort(scores, kind="stable")[::-1]
    m = np.asarray(match)[order]
    prec = np.cumsum(m > -1) / (np.arange(len(m)) + 1)
    rec = np.cumsum(m > -1).astype(np.float32) / n_gt
    prec = np.concatenate([[0], prec, [0]])
    rec = np.concatenate([[0], rec, [1]])
    for i in range(len(prec) - 2, -1, -1):
        prec[i] = max(prec[i], prec[i + 1])
    idx = np.where(rec[:-1] != rec[1:])[0] + 1
    return float(np.sum((rec[idx] - rec[idx - 1]) * prec[idx]))


def ref_protocol(frames, C, sym_cls, hsym_cls, axis, dlist, slist):
    T = len(IOU_THRESHOLDS)
    iou_pm = [np.zeros((T, 0)) for _ in range(C)]
    iou_sc = [np.zeros(0) for _ in range(C)]
    n_gt = [0] * C
    pose_pm = [np.zeros((len(dlist), len(slist), 0)) for _ in range(C)]
    pose_sc = [np.zeros(0) for _ in range(C)]
    n_pose_gt = [0] * C
    for fr in frames:
        for c in range(C):
            gsel = np.flatnonzero(fr.gt_class_ids == c + 1)
            psel = np.flatnonzero(fr.pred_class_ids == c + 1)
            if len(psel):
                psel = psel[np.argsort(fr.pred_scores[psel], kind="stable")[::-1]]
            sym = [bool(sym_cls[c] or (hsym_cls[c] and not fr.gt_handle_visibility[j])) for j in gsel]
            ov = np.zeros((len(psel), len(gsel)), np.float32)
            for a, i in enumerate(psel):
                for b, j in enumerate(gsel):
                    ov[a, b] = ref_iou(fr.pred_RTs[i], fr.gt_RTs[j], fr.pred_scales[i], fr.gt_scales[j], sym[b], axis)
            pm, gm = ref_iou_matches(ov, IOU_THRESHOLDS)
            iou_pm[c] = np.concatenate([iou_pm[c], pm], axis=1)
            iou_sc[c] = np.concatenate([iou_sc[c], fr.pred_scores[psel]])
            n_gt[c] += len(gsel)
            t01 = 10
            mp = psel[pm[t01] > -1]
            mgb = np.flatnonzero(gm[t01] > -1)
            err = np.zeros((len(mp), len(mgb), 2))
            for a, i in enumerate(mp):
                for b, jb in enumerate(mgb):
                    err[a, b] = ref_err(fr.pred_RTs[i], fr.gt_RTs[gsel[jb]], sym[jb])
            ppm, _ = ref_pose_matches(err, dlist, slist)
            pose_pm[c] = np.concatenate([pose_pm[c], ppm], axis=2)
            pose_sc[c] = np.concatenate([pose_sc[c], fr.pred_scores[mp]])
            n_pose_gt[c] += len(mgb)
    iou_ap = np.array([[ref_ap(iou_pm[c][t], iou_sc[c], n_gt[c]) for t in range(T)] for c in range(C)])
    pose_ap = np.full((C, len(dlist), len(slist)), np.nan)
    for c in range(C):
        if n_gt[c] == 0:
            continue
        for d in range(len(dlist)):
            for s in range(len(slist)):
                pose_ap[c, d, s] = ref_ap(pose_pm[c][d, s], pose_sc[c], n_pose_gt[c]) if n_pose_gt[c] else 0.0
    return iou_ap, pose_ap


# ----------------------------------------------------------------------------------------------
# Hard random frames: clustered same-class objects, duplicate detections, tied scores.

def random_frames(rng, n_frames, C=3, max_gt=4, max_pred=6, tie_scores=False, nan_prob=0.05):
    frames = []
    for f in range(n_frames):
        ng = int(rng.integers(0, max_gt + 1))
        npd = int(rng.integers(0, max_pred + 1))
        gcls = rng.integers(1, C + 1, size=ng)
        centre = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.05, 0.05, 3)
        def pose(n, jitter):
            RT = np.tile(np.eye(4), (n, 1, 1))
            for k in range(n):
                a = rng.uniform(-jitter, jitter, 3)
                th = np.linalg.norm(a)
                K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / max(th, 1e-12)
                R = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
                RT[k, :3, :3] = rng.uniform(0.15, 0.3) * R
                RT[k, :3, 3] = centre + rng.normal(scale=0.03, size=3)
            return RT
        grt = pose(ng, 0.6)
        gsz = rng.uniform(0.3, 0.8, size=(ng, 3))
        # predictions: perturbed copies of random GTs (several per GT possible) plus strays
        prt = pose(npd, 0.6)
        psz = rng.uniform(0.3, 0.8, size=(npd, 3))
        pcls = rng.integers(1, C + 1, size=npd)
        for k in range(npd):
            if ng and rng.random() < 0.7:
                j = int(rng.integers(ng))
                pcls[k] = gcls[j]
                prt[k] = grt[j].copy()
                prt[k, :3, 3] += rng.normal(scale=0.02, size=3)
                psz[k] = gsz[j] * (1 + 0.1 * rng.normal(size=3))
                if rng.random() < 0.5:
                    a = rng.normal(scale=0.1)
                    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
                    prt[k, :3, :3] = prt[k, :3, :3] @ Ry
            if rng.random() < 0.3:  # far-ish boxes: IoUs spread over (0, 0.3)
                prt[k, :3, 3] += rng.normal(scale=0.1, size=3)
            if rng.random() < nan_prob:
                prt[k] = np.nan
        scores = rng.random(npd)
        if tie_scores:
            scores = np.round(scores * 3) / 3
        frames.append(FrameRecord(f, gcls, grt, np.abs(gsz), rng.random(ng) < 0.5, pcls, prt, np.abs(psz), scores))
    return frames


@pytest.mark.parametrize("seed,ties", [(0, False), (1, True)])
def test_protocol_matches_slow_reference_iou_and_grid(seed, ties):
    rng = np.random.default_rng(seed)
    frames = random_frames(rng, 40, tie_scores=ties)
    ps = PredictionSet.from_records(frames)
    cats = ["a", "b", "c"]
    res = compute_metrics(ps, categories=cats, symmetric=["a"], handle_symmetric=["c"], full_pose_grid=True)
    # a coarse sub-grid keeps the reference quick; the vectorised one computed the full grid
    dsel, ssel = [0, 2, 5, 10, 20, 61], [0, 4, 10, 21]
    for conv, axis in (("legacy", 0), ("correct", 1)):
        iou_ref, pose_ref = ref_protocol(frames, 3, [True, False, False], [False, False, True], axis,
                                         DEGREE_THRESHOLDS[dsel], SHIFT_THRESHOLDS[ssel])
        got = res.conventions[conv]
        # APs are ratios of integer counts over thresholded float32 values (the same in both):
        # the two implementations differ only in summation order, a few ulps of values <= 1.
        np.testing.assert_allclose(got.iou_ap, iou_ref, rtol=0, atol=1e-12, equal_nan=True)
        np.testing.assert_allclose(got.pose_ap[:, dsel][:, :, ssel], pose_ref, rtol=0, atol=1e-12, equal_nan=True)
        assert np.isfinite(got.iou_ap).all()  # every class has GT here
        assert 0 < np.nanmean(got.iou_ap[:, 10]) < 1  # non-trivial case


def test_greedy_iou_matching_per_problem_equals_reference():
    rng = np.random.default_rng(5)
    for _ in range(30):
        npd, ngt = int(rng.integers(1, 7)), int(rng.integers(1, 6))
        ov = rng.choice([0.0, 0.1, 0.3, 0.5, 0.7, 0.9], size=(npd, ngt)).astype(np.float32)  # many ties
        prob = build_problems(np.zeros(npd, int), np.zeros(ngt, int))
        pm, gm = iou_matching(prob, ov.reshape(-1), IOU_THRESHOLDS)
        rpm, rgm = ref_iou_matches(ov, IOU_THRESHOLDS)
        np.testing.assert_array_equal(pm.T, rpm)
        np.testing.assert_array_equal(gm.T, rgm > -1)


def test_greedy_pose_matching_per_problem_equals_reference():
    rng = np.random.default_rng(6)
    dl, sl = np.array([0, 2, 5, 10, 360.0]), np.array([0, 1, 2, 5, 100.0])
    D, S = np.meshgrid(dl, sl, indexing="ij")
    for _ in range(30):
        npd, ngt = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        err = np.stack([rng.choice([0.0, 1, 3, 4, 8], size=(npd, ngt)),
                        rng.choice([0.0, 1, 2, 3], size=(npd, ngt))], -1)  # ties in deg + cm
        prob = build_problems(np.zeros(npd, int), np.zeros(ngt, int))
        pm, _ = pose_matching(prob, err[..., 0].reshape(-1), err[..., 1].reshape(-1), D.ravel(), S.ravel())
        rpm, _ = ref_pose_matches(err, dl, sl)
        np.testing.assert_array_equal(pm.T.reshape(len(dl), len(sl), npd), rpm)


def test_higher_score_takes_the_gt_even_with_lower_iou():
    # Two predictions, one GT. The higher-scored one (IoU 0.375) wins wherever it is
    # feasible; the other (IoU 0.75) gets the GT only where the first cannot. IoU values are
    # exact in float32, so '>' is strict exactly at 0.75.
    ov = np.array([[0.375], [0.75]], np.float32)  # rows already in score order
    prob = build_problems(np.zeros(2, int), np.zeros(1, int))
    pm, gm = iou_matching(prob, ov.reshape(-1), IOU_THRESHOLDS)
    assert (pm[0, :38] == 0).all() and (pm[1, :38] == -1).all()  # thresholds 0.00..0.37
    assert (pm[0, 38:] == -1).all() and (pm[1, 38:75] == 0).all()  # 0.38..0.74
    assert (pm[1, 75:] == -1).all()  # IoU 0.75 is not > 0.75
    assert gm[0, :75].all() and not gm[0, 75:].any()


def test_float32_iou_storage_as_published():
    # The published evaluator stores IoU as float32 and compares with float64 thresholds:
    # float32(0.4) = 0.4000000059... > 0.4, so an IoU of 0.4 still matches at threshold 0.40.
    prob = build_problems(np.zeros(1, int), np.zeros(1, int))
    pm, _ = iou_matching(prob, np.array([0.4]), IOU_THRESHOLDS)
    assert pm[0, 40] == 0 and pm[0, 41] == -1


def test_vectorised_iou_and_errors_equal_scalar_reference_per_pair():
    from drpose.eval.errors import pose_errors
    from drpose.eval.iou import pair_ious

    rng = np.random.default_rng(9)
    frames = random_frames(rng, 25, nan_prob=0.1)
    pairs = [(f.pred_RTs[i], f.pred_scales[i], f.gt_RTs[j], f.gt_scales[j])
             for f in frames for i in range(len(f.pred_class_ids)) for j in range(len(f.gt_class_ids))]
    A, SA, B, SB = (np.array(x) for x in zip(*pairs))
    sym = rng.random(len(A)) < 0.5
    out = pair_ious(A, SA, B, SB, sym)
    deg, cm = pose_errors(A, B, sym)
    for conv, axis in (("legacy", 0), ("correct", 1)):
        ref = np.array([ref_iou(A[k], B[k], SA[k], SB[k], sym[k], axis) for k in range(len(A))])
        # what matching sees (float32 storage) is identical; float64 agrees to rounding
        np.testing.assert_array_equal(out[conv].astype(np.float32), ref.astype(np.float32))
        np.testing.assert_allclose(out[conv], ref, rtol=0, atol=1e-13)  # same float64 formula, other order
    ref_e = np.array([ref_err(A[k], B[k], sym[k]) for k in range(len(A))])
    # arccos near 0 deg amplifies a trace's rounding (d arccos/dx ~ 1/sqrt(1-x)): 1e-9 deg covers it
    np.testing.assert_allclose(deg, ref_e[:, 0], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(cm, ref_e[:, 1], rtol=1e-12, atol=1e-12)
    assert np.isinf(deg).any() and (out["legacy"] == 0).any()  # NaN predictions were present
