"""Rotation/translation errors: hand-computed angles, symmetry about y, scale invariance, NaN."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drpose.eval.errors import pose_errors


def rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def pose(R=np.eye(3), t=(0, 0, 1.0), s=1.0):
    RT = np.eye(4)
    RT[:3, :3] = s * R
    RT[:3, 3] = t
    return RT


def test_identity_and_known_rotation_translation():
    deg, cm = pose_errors(pose(), pose())
    assert deg == pytest.approx(0.0, abs=1e-6) and cm == 0.0
    deg, cm = pose_errors(pose(rot("x", 30), (0.03, 0, 1.0)), pose())
    # float64 arccos of a 3x3 trace away from 0 deg: error ~1e-13 deg; translations are exact-ish
    # differences of decimal inputs (~1e-15 cm)
    assert deg == pytest.approx(30.0, abs=1e-9)
    assert cm == pytest.approx(3.0, abs=1e-12)
    # 3-4-5 translation: 5 cm
    assert pose_errors(pose(t=(0.03, 0.04, 1.0)), pose())[1] == pytest.approx(5.0, abs=1e-12)


def test_scale_is_divided_out():
    g = pose(rot("z", 10), s=0.25)
    p = pose(rot("z", 10) @ rot("x", 7), s=0.31)
    assert pose_errors(p, g)[0] == pytest.approx(7.0, abs=1e-9)


def test_y_rotation_of_symmetric_object_is_zero_error():
    g = pose(rot("x", 20) @ rot("z", 15), s=0.2)
    p = pose(rot("x", 20) @ rot("z", 15) @ rot("y", 77), s=0.2)
    deg_sym, _ = pose_errors(p, g, symmetric=True)
    deg_full, _ = pose_errors(p, g, symmetric=False)
    assert deg_sym == pytest.approx(0.0, abs=1e-5)
    assert deg_full == pytest.approx(77.0, abs=1e-9)
    # a tilt of the symmetry axis still counts when symmetric
    assert pose_errors(pose(rot("x", 12)), pose(), symmetric=True)[0] == pytest.approx(12.0, abs=1e-9)


def test_broadcast_and_nan_or_degenerate_give_inf():
    p = np.stack([pose(rot("y", 40)), np.full((4, 4), np.nan), np.diag([0.0, 0, 0, 1])])
    deg, cm = pose_errors(p, pose(), symmetric=np.array([True, False, False]))
    assert deg[0] == pytest.approx(0.0, abs=1e-6)
    assert np.isinf(deg[1]) and np.isinf(cm[1])
    assert np.isinf(deg[2])  # det 0: no rotation defined
