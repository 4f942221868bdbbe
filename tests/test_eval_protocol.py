"""Whole-protocol cases computed by hand: perfect predictions, empty sets, NaN poses,
symmetry and the mug-handle rule, per-convention pose gating, classes without GT."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drpose.eval.predictions import FrameRecord, PredictionSet, synthetic_predictions
from drpose.eval.protocol import METRIC_KEYS, compute_metrics, resolve_settings


def rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def box(t=(0, 0, 1.0), R=np.eye(3), s=0.2):
    RT = np.eye(4)
    RT[:3, :3] = s * R
    RT[:3, 3] = t
    return RT


def frame(fid, gcls, grt, gsz, pcls, prt, psz, scores, hv=None):
    gcls = np.asarray(gcls, int)
    return FrameRecord(fid, gcls, np.asarray(grt, float).reshape(-1, 4, 4), np.asarray(gsz, float).reshape(-1, 3),
                       np.ones(len(gcls), bool) if hv is None else np.asarray(hv, bool), np.asarray(pcls, int),
                       np.asarray(prt, float).reshape(-1, 4, 4), np.asarray(psz, float).reshape(-1, 3),
                       np.asarray(scores, float))


def metrics(frames, **kw):
    return compute_metrics(PredictionSet.from_records(frames), **kw).to_dict()


def test_perfect_predictions_score_100_everywhere():
    recs = synthetic_predictions(60, seed=3, detect_prob=1.0, false_positives=0.0, rot_noise_deg=0.0,
                                 trans_noise_cm=0.0, scale_noise=0.0)
    for r in recs:  # predictions = ground truth exactly
        r.pred_class_ids, r.pred_RTs, r.pred_scales = r.gt_class_ids.copy(), r.gt_RTs.copy(), r.gt_scales.copy()
        r.pred_scores = np.linspace(0.9, 0.5, len(r.gt_class_ids))
    m = metrics(recs)
    for conv in ("legacy", "correct"):
        for k in METRIC_KEYS:
            assert m["mean"][conv][k] == pytest.approx(100.0), (conv, k)
            for c in m["categories"]:
                assert m["per_class"][c][conv][k] == pytest.approx(100.0), (conv, c, k)


def test_empty_predictions_and_empty_frames_are_defined():
    g = box()
    sz = [0.5, 0.6, 0.5]
    frames = [frame(0, [1], [g], [sz], [], [], [], []), frame(1, [], [], [], [], [], [], [])]
    m = metrics(frames, categories=["a", "b"])
    for conv in ("legacy", "correct"):
        assert m["per_class"]["a"][conv] == {k: 0.0 for k in METRIC_KEYS}
        assert m["per_class"]["b"][conv] == {k: None for k in METRIC_KEYS}  # no GT: undefined
        assert m["mean"][conv] == {k: 0.0 for k in METRIC_KEYS}  # mean over classes with GT
    # nothing at all: every number undefined, no crash
    m0 = metrics([frame(0, [], [], [], [], [], [], [])])
    assert all(v is None for conv in ("legacy", "correct") for v in m0["mean"][conv].values())
    assert metrics([])["num_frames"] == 0


def test_frames_without_gt_and_predictions_change_nothing():
    recs = synthetic_predictions(30, seed=4)
    base = metrics(recs)
    padded = list(recs) + [frame(f"empty{i}", [], [], [], [], [], [], []) for i in range(5)]
    assert metrics(padded)["mean"] == base["mean"]


def test_class_without_gt_is_excluded_from_mean():
    g = box()
    sz = [0.5, 0.6, 0.5]
    # class 'a': one perfect detection; class 'b': no GT but a (false) prediction
    frames = [frame(0, [1], [g], [sz], [1, 2], [g, box((0.3, 0, 1))], [sz, sz], [0.9, 0.8])]
    m = metrics(frames, categories=["a", "b"], symmetric=[])
    for conv in ("legacy", "correct"):
        assert m["per_class"]["b"][conv]["3D50"] is None
        assert m["mean"][conv]["3D50"] == pytest.approx(100.0)


def test_nan_pose_is_a_detection_that_matches_nothing():
    g = box()
    sz = [0.5, 0.6, 0.5]
    nan = np.full((4, 4), np.nan)
    frames = [frame(0, [1], [g], [sz], [1, 1], [nan, g], [sz, sz], [0.9, 0.5])]
    m = metrics(frames, categories=["a"])
    for conv in ("legacy", "correct"):
        # ranked: NaN (FP), exact (TP) -> AP = 1/2
        assert m["per_class"]["a"][conv]["3D50"] == pytest.approx(50.0)
        # pose AP only among IoU matches: the NaN prediction never got there
        assert m["per_class"]["a"][conv]["5deg2cm"] == pytest.approx(100.0)
    # NaN size likewise
    frames = [frame(0, [1], [g], [sz], [1], [g], [[np.nan, 1, 1]], [0.9])]
    assert metrics(frames, categories=["a"])["mean"]["correct"]["3D25"] == 0.0


def test_y_rotated_symmetric_object_scores_but_asymmetric_does_not():
    sz = [0.3, 0.8, 0.5]
    g = box()
    p = box(R=rot_y(90))  # rotated 90 degrees about the symmetry axis
    frames = [frame(0, [1, 2], [g, box((0.5, 0, 1))], [sz, sz], [1, 2], [p, box((0.5, 0, 1), rot_y(90))],
                    [sz, sz], [0.9, 0.9])]
    m = metrics(frames, categories=["bottle", "camera"])
    assert m["symmetric"] == ["bottle"]
    for conv in ("legacy", "correct"):
        assert m["per_class"]["bottle"][conv]["3D75"] == pytest.approx(100.0)
        assert m["per_class"]["bottle"][conv]["5deg2cm"] == pytest.approx(100.0)
        assert m["per_class"]["camera"][conv]["10deg5cm"] == 0.0  # 90 degree error
    # declaring camera symmetric too makes it score
    m2 = metrics(frames, categories=["bottle", "camera"], symmetric=["bottle", "camera"])
    assert m2["per_class"]["camera"]["correct"]["10deg5cm"] == pytest.approx(100.0)


@pytest.mark.parametrize("handle_visible,rule,expected", [(True, None, 0.0), (False, None, 100.0),
                                                          (False, [], 0.0)])
def test_mug_handle_rule(handle_visible, rule, expected):
    sz = [0.6, 0.5, 0.4]
    g = box()
    p = box(R=rot_y(90))
    frames = [frame(0, [1], [g], [sz], [1], [p], [sz], [0.9], hv=[handle_visible])]
    m = metrics(frames, categories=["mug"], handle_symmetric=rule)
    assert m["handle_symmetric"] == (["mug"] if rule is None else [])
    assert m["per_class"]["mug"]["correct"]["10deg5cm"] == pytest.approx(expected)


def test_mug_rule_only_when_mug_listed_and_names_validated():
    assert resolve_settings(["bottle", "camera"]).handle_symmetric == ()
    assert resolve_settings(["bottle", "camera"]).symmetric == ("bottle",)
    assert resolve_settings().symmetric == ("bottle", "bowl", "can")
    assert resolve_settings().handle_symmetric == ("mug",)
    with pytest.raises(ValueError, match="symmetric"):
        resolve_settings(["bottle"], symmetric=["bowl"])
    with pytest.raises(ValueError, match="conventions"):
        resolve_settings(iou_conventions=("legacy", "wrong"))
    with pytest.raises(ValueError, match="duplicate"):
        resolve_settings(["a", "a"])


def test_each_convention_gates_pose_with_its_own_matches():
    sz = [0.2, 0.3, 0.2]
    A, B = box((0, 0, 1.0), s=1.0), box((1.0, 0, 1.0), s=1.0)
    B_far = box((1.18, 0, 1.0), s=1.0)  # 18 cm off: legacy IoU 0.62, correct IoU 0.05
    frames = [frame(0, [1], [A], [sz], [1], [A], [sz], [0.5]),
              frame(1, [1], [B], [sz], [1], [B_far], [sz], [0.9])]
    m = metrics(frames, categories=["a"], symmetric=[])
    # legacy: both matched at IoU 0.1; pose pool (2 GT) ranks B_far (miss) before A (hit):
    # precision 1/2 at recall 1/2 -> AP 1/4
    assert m["per_class"]["a"]["legacy"]["10deg5cm"] == pytest.approx(25.0)
    assert m["per_class"]["a"]["legacy"]["3D25"] == pytest.approx(100.0)
    # correct: only A matched at IoU 0.1, pose pool = {A} (1 GT): AP 1; 3D25 (2 GT) ranks the
    # miss first: 1/4
    assert m["per_class"]["a"]["correct"]["10deg5cm"] == pytest.approx(100.0)
    assert m["per_class"]["a"]["correct"]["3D25"] == pytest.approx(25.0)
    assert m["counts"]["a"] == {"gt": 2, "pred": 2, "gt_matched_iou0.1_legacy": 2, "gt_matched_iou0.1_correct": 1}


def test_oriented_convention_and_full_grid():
    recs = synthetic_predictions(6, seed=8)
    res = compute_metrics(PredictionSet.from_records(recs), iou_conventions=("correct", "oriented"),
                          full_pose_grid=True)
    d = res.to_dict()
    assert set(d["mean"]) == {"correct", "oriented"}
    assert np.isfinite(res.conventions["oriented"].pose_ap[res.has_gt]).all()
    assert len(d["pose_ap_grid"]["correct"]["mug"]) == 62 and len(d["pose_ap_grid"]["correct"]["mug"][0]) == 22
    # the curves reuse grid cells: AP vs degrees at 100 cm is the last grid column
    np.testing.assert_allclose(res.curves("correct")["degree"], res.conventions["correct"].pose_ap[:, :-1, -1])


def test_out_of_range_class_id_names_the_frame():
    g = box()
    frames = [frame("f7", [3], [g], [[0.5, 0.5, 0.5]], [], [], [], [])]
    with pytest.raises(ValueError, match=r"f7.*gt_class_ids.*1\.\.2"):
        compute_metrics(PredictionSet.from_records(frames), categories=["a", "b"])
