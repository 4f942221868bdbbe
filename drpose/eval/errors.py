"""Rotation (degrees) and translation (cm) errors between sRT poses, NOCS-protocol style.

R = M / cbrt(det M) for the 3x3 block M of each sRT; translation error = |t1 - t2| * 100.
For a y-symmetric ground truth (symmetric category, or mug with its handle hidden) the
angle is the one between the two y axes R1 e_y and R2 e_y; otherwise it is the geodesic
angle arccos((tr(R1 R2^T) - 1) / 2). The cosine is clipped to [-1, 1] (as SPD does).

Non-finite inputs or a degenerate 3x3 block (det 0) give +inf errors: a miss at every
threshold. (The published code would compare NaN against thresholds, which counts as a
match; that is a bug we do not reproduce — see docs/evaluation.md.)
"""
from __future__ import annotations

import numpy as np


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise dot product (..., 3) x (..., 3) -> (...), via matmul to round like a 1-D dot."""
    return np.matmul(u[..., None, :], v[..., :, None])[..., 0, 0]


def rotation_part(sRT: np.ndarray) -> np.ndarray:
    """Scale-free rotation block M / cbrt(det M): (..., 4, 4) -> (..., 3, 3)."""
    M = np.asarray(sRT, dtype=np.float64)[..., :3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        return M / np.cbrt(np.linalg.det(M))[..., None, None]


def pose_errors(pred_RT: np.ndarray, gt_RT: np.ndarray, symmetric: np.ndarray | bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation error (degrees) and translation error (cm), broadcast over pairs.

    pred_RT, gt_RT: (..., 4, 4); symmetric: bool or (...) bool, true where the ground truth
    is y-symmetric. Returns (deg (...), cm (...)) float64; +inf where undefined.
    """
    pred_RT = np.asarray(pred_RT, dtype=np.float64)
    gt_RT = np.asarray(gt_RT, dtype=np.float64)
    shape = np.broadcast_shapes(pred_RT.shape[:-2], gt_RT.shape[:-2], np.shape(symmetric))
    a = np.broadcast_to(pred_RT, shape + (4, 4))
    b = np.broadcast_to(gt_RT, shape + (4, 4))
    sym = np.broadcast_to(np.asarray(symmetric, bool), shape)
    finite = np.isfinite(a).all(axis=(-1, -2)) & np.isfinite(b).all(axis=(-1, -2))
    a = np.where(finite[..., None, None], a, np.eye(4))  # keep LAPACK away from NaN
    b = np.where(finite[..., None, None], b, np.eye(4))
    R1, R2 = rotation_part(a), rotation_part(b)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        y1, y2 = R1[..., :, 1], R2[..., :, 1]
        cos_sym = _dot(y1, y2) / (np.sqrt(_dot(y1, y1)) * np.sqrt(_dot(y2, y2)))
        cos_full = (np.trace(np.matmul(R1, np.swapaxes(R2, -1, -2)), axis1=-2, axis2=-1) - 1) / 2
        cos = np.where(sym, cos_sym, cos_full)
        deg = np.arccos(np.clip(cos, -1.0, 1.0)) * 180 / np.pi
        dt = a[..., :3, 3] - b[..., :3, 3]
        cm = np.sqrt(_dot(dt, dt)) * 100
    deg = np.where(finite & np.isfinite(deg), deg, np.inf)
    cm = np.where(finite & np.isfinite(cm), cm, np.inf)
    return deg, cm
