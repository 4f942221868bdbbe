"""3D IoU: hand-computed values for both conventions, symmetry, exact oriented IoU, properties."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drpose.eval.iou import box_corners, box_iou, oriented_box_iou, pair_ious

SIZE = np.array([0.2, 0.3, 0.2])


def pose(t=(0.0, 0.0, 1.0), R=None, s=1.0):
    RT = np.eye(4)
    RT[:3, :3] = s * (np.eye(3) if R is None else R)
    RT[:3, 3] = t
    return RT


def rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def legacy_by_hand(RT1, RT2, s1, s2):
    """The published formula spelled out: bounds across x/y/z per corner (axis 0 of 3x8)."""
    b1, b2 = box_corners(RT1, s1).T, box_corners(RT2, s2).T  # 3x8
    mx1, mn1, mx2, mn2 = b1.max(0), b1.min(0), b2.max(0), b2.min(0)
    ov = np.minimum(mx1, mx2) - np.maximum(mn1, mn2)
    inter = 0.0 if ov.min() < 0 else np.prod(ov)
    return inter / (np.prod(mx1 - mn1) + np.prod(mx2 - mn2) - inter)


def test_worked_example_shift_2cm_at_1m():
    # docs/evaluation.md: identical 0.2x0.3x0.2 boxes at 1 m, one shifted 2 cm along x.
    a, b = pose((0, 0, 1.0)), pose((0.02, 0, 1.0))
    correct = box_iou(a, SIZE, b, SIZE, "correct")
    legacy = box_iou(a, SIZE, b, SIZE, "legacy")
    # IoUs are float64 products/ratios of a few box extents (no reductions over many terms): the
    # error is a few ulps of values <= 1, so 1e-12 / 1e-9 hold whatever kernel computes them.
    assert correct == pytest.approx(0.18 * 0.3 * 0.2 / (2 * 0.012 - 0.18 * 0.3 * 0.2), abs=1e-12)  # 9/11
    assert correct == pytest.approx(0.8182, abs=1e-4)
    assert legacy == pytest.approx(0.9208, abs=1e-4)
    assert legacy == pytest.approx(legacy_by_hand(a, b, SIZE, SIZE), abs=1e-12)


def test_worked_example_scaled_box_and_origin_dependence():
    a, b = pose((0, 0, 1.0)), pose((0, 0, 1.0), s=0.8)
    assert box_iou(a, SIZE, b, SIZE, "correct") == pytest.approx(0.512, abs=1e-9)  # 0.8^3
    assert box_iou(a, SIZE, b, SIZE, "legacy") == pytest.approx(0.7272, abs=1e-4)
    # Legacy is not translation invariant: the same 2 cm shift at the camera origin gives 0.58,
    # *below* the true value, so "legacy >= correct" does not hold in general.
    lo = box_iou(pose((0, 0, 0)), SIZE, pose((0.02, 0, 0)), SIZE, "legacy")
    assert lo == pytest.approx(0.5814, abs=1e-4)
    assert lo < box_iou(pose((0, 0, 0)), SIZE, pose((0.02, 0, 0)), SIZE, "correct")


def test_identical_and_disjoint_boxes():
    a = pose((0.1, -0.05, 0.8), rot("x", 30))
    far = pose((2.0, 0, 0.8))
    for conv in ("legacy", "correct", "oriented"):
        assert box_iou(a, SIZE, a, SIZE, conv) == pytest.approx(1.0, abs=1e-9)
    assert box_iou(a, SIZE, far, SIZE, "correct") == 0.0
    assert box_iou(a, SIZE, far, SIZE, "oriented") == 0.0
    # the quirk even gives disjoint boxes 1.9 m apart a (tiny) positive legacy IoU
    assert 0 < box_iou(a, SIZE, far, SIZE, "legacy") < 1e-3


def test_symmetric_max_over_y_rotations():
    # A tall non-square box rotated 90 degrees about its own y axis: as an asymmetric object
    # the overlap drops; as a y-symmetric one the 20 rotations include 90 (i = 5) exactly.
    size = np.array([0.1, 0.3, 0.2])
    gt = pose((0, 0, 1.0))
    pred = pose((0, 0, 1.0), rot("y", 90))
    for conv in ("legacy", "correct"):
        assert box_iou(pred, size, gt, size, conv, symmetric=False) < 0.75
        assert box_iou(pred, size, gt, size, conv, symmetric=True) == pytest.approx(1.0, abs=1e-9)
    # rotation is applied to the prediction: a symmetric match is never worse than asymmetric
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = pose(rng.normal(scale=0.02, size=3) + [0, 0, 1], rot("y", rng.uniform(0, 360)))
        assert box_iou(p, size, gt, size, "correct", True) >= box_iou(p, size, gt, size, "correct", False) - 1e-12


def test_oriented_exact_values():
    a = pose((0, 0, 1.0))
    # axis-aligned boxes: the exact IoU equals the 'correct' one
    b = pose((0.02, 0.01, 1.0))
    assert oriented_box_iou(a, SIZE, b, SIZE) == pytest.approx(box_iou(a, SIZE, b, SIZE, "correct"), abs=1e-9)
    # a cube and itself rotated 45 degrees about z: square overlap 2(sqrt2 - 1), IoU = 1/sqrt2
    cube = np.array([0.2, 0.2, 0.2])
    r = oriented_box_iou(a, cube, pose((0, 0, 1.0), rot("z", 45)), cube)
    assert r == pytest.approx(1 / math.sqrt(2), abs=1e-9)
    # the 'correct' IoU uses the rotated box's axis-aligned hull instead (area 2 * 0.04)
    c = box_iou(a, cube, pose((0, 0, 1.0), rot("z", 45)), cube, "correct")
    assert c == pytest.approx(0.5, abs=1e-9)


def test_nan_prediction_gives_zero():
    bad = np.full((4, 4), np.nan)
    gt = pose()
    for conv in ("legacy", "correct", "oriented"):
        assert box_iou(bad, SIZE, gt, SIZE, conv) == 0.0
        assert box_iou(gt, np.array([np.nan, 1, 1]), gt, SIZE, conv, symmetric=True) == 0.0


def test_pair_ious_matches_box_iou_in_batches():
    rng = np.random.default_rng(3)
    n = 300
    RT1 = np.stack([pose(rng.normal(scale=0.05, size=3) + [0, 0, 1], rot("y", rng.uniform(0, 90))) for _ in range(n)])
    RT2 = np.stack([pose(rng.normal(scale=0.05, size=3) + [0, 0, 1], rot("x", rng.uniform(0, 90))) for _ in range(n)])
    s1, s2 = rng.uniform(0.1, 0.3, (n, 3)), rng.uniform(0.1, 0.3, (n, 3))
    sym = rng.random(n) < 0.5
    out = pair_ious(RT1, s1, RT2, s2, sym, ("legacy", "correct"), chunk=64)  # many small chunks
    for k in range(0, n, 37):
        for conv in ("legacy", "correct"):
            assert out[conv][k] == box_iou(RT1[k], s1[k], RT2[k], s2[k], conv, bool(sym[k]))
    assert (out["correct"] >= 0).all() and (out["correct"] <= 1 + 1e-12).all()


finite = st.floats(-0.1, 0.1, allow_nan=False)
ext = st.floats(0.05, 0.4, allow_nan=False)
ang = st.floats(0, 360, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(t=st.tuples(finite, finite, finite), s1=st.tuples(ext, ext, ext), s2=st.tuples(ext, ext, ext),
       a1=ang, a2=ang)
def test_iou_properties(t, s1, s2, a1, a2):
    A = pose((0, 0, 1.0), rot("x", a1))
    B = pose(np.add(t, (0, 0, 1.0)), rot("z", a2))
    s1, s2 = np.array(s1), np.array(s2)
    for conv in ("legacy", "correct"):
        ab, ba = box_iou(A, s1, B, s2, conv), box_iou(B, s2, A, s1, conv)
        assert ab == pytest.approx(ba, abs=1e-12)  # symmetric in its (non-symmetric-object) arguments
        assert 0.0 <= ab
    c = box_iou(A, s1, B, s2, "correct")
    assert c <= 1.0 + 1e-12
    o = oriented_box_iou(A, s1, B, s2)
    assert 0.0 <= o <= 1.0 + 1e-9
    assert o == pytest.approx(oriented_box_iou(B, s2, A, s1), abs=1e-7)
