"""VOC all-points AP against hand computation, alone and through the protocol."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drpose.eval.ap import average_precision, voc_ap
from drpose.eval.predictions import FrameRecord, PredictionSet
from drpose.eval.protocol import compute_metrics


def test_voc_ap_hand_computed():
    # 2 GT; ranked TP, FP, TP: precision 1, 1/2, 2/3; recall 1/2, 1/2, 1.
    # envelope: 1 at recall 1/2, 2/3 at recall 1 -> AP = 0.5 * 1 + 0.5 * 2/3
    assert voc_ap(np.array([True, False, True]), 2) == pytest.approx(0.5 + 1 / 3, abs=1e-7)
    # missed detection: one TP of two GT -> 0.5
    assert voc_ap(np.array([True]), 2) == pytest.approx(0.5)
    # a false positive ranked first halves the precision: FP, TP with 1 GT -> 0.5
    assert voc_ap(np.array([False, True]), 1) == pytest.approx(0.5)
    # false positive ranked last changes nothing
    assert voc_ap(np.array([True, False]), 1) == pytest.approx(1.0)
    # no predictions -> 0; no GT -> undefined (NaN)
    assert voc_ap(np.zeros(0, bool), 3) == 0.0
    assert math.isnan(voc_ap(np.array([False]), 0))


def test_voc_ap_columns_independent():
    tp = np.array([[True, False], [False, True], [True, True]])
    np.testing.assert_allclose(voc_ap(tp, 2), [voc_ap(tp[:, 0], 2), voc_ap(tp[:, 1], 2)])


def test_average_precision_sorts_by_score():
    # scores put the FP first
    assert average_precision(np.array([True, False]), np.array([0.2, 0.9]), 1) == pytest.approx(0.5)


def _box(t, s=0.2):
    RT = np.eye(4)
    RT[:3, :3] *= s
    RT[:3, 3] = t
    return RT


def test_missed_detection_and_false_positive_through_protocol():
    # one category 'box', 3 frames, 1 GT each, predictions exact copies (TP) except:
    # frame 1: GT missed; frame 2: extra far-away FP with the highest score.
    size = np.array([[0.5, 0.7, 0.5]])
    gts = [_box((0.1 * k, 0, 1.0)) for k in range(3)]
    frames = [
        FrameRecord(0, np.array([1]), gts[0][None], size, np.array([True]),
                    np.array([1]), gts[0][None], size, np.array([0.8])),
        FrameRecord(1, np.array([1]), gts[1][None], size, np.array([True]),
                    np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 3)), np.zeros(0)),
        FrameRecord(2, np.array([1]), gts[2][None], size, np.array([True]),
                    np.array([1, 1]), np.stack([gts[2], _box((5.0, 5.0, 9.0))]), np.concatenate([size, size]),
                    np.array([0.7, 0.95])),
    ]
    res = compute_metrics(PredictionSet.from_records(frames), categories=["box"], symmetric=[])
    # ranked: FP(0.95), TP(0.8), TP(0.7); 3 GT -> precision 0, 1/2, 2/3 at recall 0, 1/3, 2/3
    # envelope 2/3 for both steps -> AP = 2/3 * 2/3 = 4/9
    m = res.to_dict()
    for conv in ("legacy", "correct"):
        for key in ("3D25", "3D50", "3D75"):
            assert m["per_class"]["box"][conv][key] == pytest.approx(100 * 4 / 9, abs=1e-5), (conv, key)
        assert m["mean"][conv]["3D50"] == pytest.approx(100 * 4 / 9, abs=1e-5)
        # pose AP only sees the IoU>0.1 matches (2 preds, 2 GT, both exact): the miss and the
        # FP do not enter it ("pose only" mode of the published evaluator)
        for key in ("5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"):
            assert m["per_class"]["box"][conv][key] == pytest.approx(100.0), (conv, key)
        assert m["counts"]["box"][f"gt_matched_iou0.1_{conv}"] == 2
