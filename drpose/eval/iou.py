"""3D box IoU as used by the NOCS evaluation protocol.

A box is ``size`` (NOCS extents, (3,)) placed by a 4x4 ``sRT`` (x_cam = sR x + t).
Its 8 corners are transformed into the camera frame; the IoU is then taken between
*axis-aligned* boxes derived from those corners, under one of two conventions:

``legacy``
    The published evaluator (NOCS, SPD, SGPA, DR-Pose). It takes max/min of the 3x8
    corner array along axis 0, i.e. across x/y/z *per corner*, giving 8 "bounds"
    instead of 3, and multiplies 8 "extents". Published tables use it. It is not a
    volume overlap and not translation invariant (see docs/evaluation.md).
``correct``
    True per-axis bounds (min/max over the 8 corners per axis): the IoU of the
    camera-frame axis-aligned hulls of the two boxes.

``oriented_box_iou`` gives the exact IoU of the two oriented boxes (slow, optional).

Symmetric objects: the *prediction's* sRT is right-multiplied by 20 rotations about
its y axis (theta = 2*pi*i/20) and the maximum IoU is kept, as in the published code.

Invalid predictions (any non-finite value in sRT or size) get IoU 0: a miss.
"""
from __future__ import annotations

import math
from typing import Iterable

import numpy as np

CONVENTIONS = ("legacy", "correct", "oriented")
N_SYM_ROTATIONS = 20

# Corner sign pattern in the published evaluator's order; legacy IoU pairs corner k of
# one box with corner k of the other, so the order is part of the definition.
CORNER_SIGNS = np.array(
    [[+1, +1, +1], [+1, +1, -1], [-1, +1, +1], [-1, +1, -1],
     [+1, -1, +1], [+1, -1, -1], [-1, -1, +1], [-1, -1, -1]], dtype=np.float64)

# Box edges (corner index pairs) for the exact oriented IoU.
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                   if int(np.abs(CORNER_SIGNS[i] - CORNER_SIGNS[j]).sum()) == 2])


def y_rotations(n: int = N_SYM_ROTATIONS) -> np.ndarray:
    """4x4 rotations about y by 2*pi*i/n, i = 0..n-1 -> (n, 4, 4). Index 0 is exactly I."""
    out = np.zeros((n, 4, 4))
    for i in range(n):
        th = 2 * math.pi * i / float(n)
        c, s = np.cos(th), np.sin(th)
        out[i] = [[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]]
    return out


def box_corners(sRT: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Camera-frame corners of boxes: sRT (..., 4, 4), size (..., 3) -> (..., 8, 3)."""
    sRT = np.asarray(sRT, dtype=np.float64)
    local = 0.5 * np.asarray(size, dtype=np.float64)[..., None, :] * CORNER_SIGNS  # (..., 8, 3)
    homo = np.concatenate([local, np.ones(local.shape[:-1] + (1,))], axis=-1)  # (..., 8, 4)
    cam = np.matmul(homo, np.swapaxes(sRT, -1, -2))  # (..., 8, 4) = (sRT @ homo^T)^T
    return cam[..., :3] / cam[..., 3:4]


def _prod_last(a: np.ndarray) -> np.ndarray:
    """Left-to-right product over a short last axis (faster than a ufunc reduce there)."""
    out = a[..., 0].copy()
    for k in range(1, a.shape[-1]):
        out *= a[..., k]
    return out


def corner_bounds(corners: np.ndarray, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """(max, min) bounds of corner sets (..., 8, 3): legacy -> (..., 8) each, correct -> (..., 3)."""
    if convention == "legacy":  # the quirk: max/min across x/y/z of each corner
        x, y, z = corners[..., 0], corners[..., 1], corners[..., 2]
        return np.maximum(np.maximum(x, y), z), np.minimum(np.minimum(x, y), z)
    if convention == "correct":
        return corners.max(axis=-2), corners.min(axis=-2)
    raise ValueError(f"unknown IoU convention {convention!r} for bound-based IoU; use 'legacy' or 'correct'")


def iou_from_bounds(max1: np.ndarray, min1: np.ndarray, max2: np.ndarray, min2: np.ndarray) -> np.ndarray:
    """IoU of two bound sets (..., K) as the published code combines them -> (...).

    Intersection = prod(min(max) - max(min)), 0 if any factor is negative; union =
    prod(extent1) + prod(extent2) - intersection. Non-finite or empty unions give 0
    (the published code yields NaN there, which can never match either).
    """
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        ov = np.minimum(max1, max2) - np.maximum(min1, min2)
        inter = np.where((ov < 0).any(axis=-1), 0.0, _prod_last(ov))
        union = _prod_last(max1 - min1) + _prod_last(max2 - min2) - inter
        iou = inter / union
    return np.where(np.isfinite(iou) & (union > 0), iou, 0.0)


def _valid(sRT: np.ndarray, size: np.ndarray) -> np.ndarray:
    return np.isfinite(sRT).all(axis=(-1, -2)) & np.isfinite(size).all(axis=-1)


def _flat_pairs(sRT1, size1, sRT2, size2, symmetric):
    """Broadcast box pairs together and flatten: (P,4,4), (P,3), (P,4,4), (P,3), (P,) bool, shape."""
    sRT1, sRT2 = np.asarray(sRT1, np.float64), np.asarray(sRT2, np.float64)
    size1, size2 = np.asarray(size1, np.float64), np.asarray(size2, np.float64)
    shape = np.broadcast_shapes(sRT1.shape[:-2], sRT2.shape[:-2], size1.shape[:-1], size2.shape[:-1],
                                np.shape(symmetric))
    return (np.broadcast_to(sRT1, shape + (4, 4)).reshape(-1, 4, 4), np.broadcast_to(size1, shape + (3,)).reshape(-1, 3),
            np.broadcast_to(sRT2, shape + (4, 4)).reshape(-1, 4, 4), np.broadcast_to(size2, shape + (3,)).reshape(-1, 3),
            np.broadcast_to(np.asarray(symmetric, bool), shape).reshape(-1), shape)


def box_iou(sRT1: np.ndarray, size1: np.ndarray, sRT2: np.ndarray, size2: np.ndarray,
            convention: str = "legacy", symmetric: np.ndarray | bool = False,
            n_rotations: int = N_SYM_ROTATIONS) -> np.ndarray:
    """IoU between box 1 (the prediction) and box 2 (the ground truth), broadcast over pairs.

    sRT1, sRT2: (..., 4, 4); size1, size2: (..., 3); symmetric: bool or (...) bool — where
    true, box 1 is rotated about its own y axis by n_rotations steps and the max is kept.
    Returns (...) float64 in [0, 1] for 'correct' ('legacy' can exceed the true overlap).
    'oriented' dispatches to :func:`oriented_box_iou` (slow).
    """
    if convention == "oriented":
        return oriented_box_iou(sRT1, size1, sRT2, size2, symmetric=symmetric, n_rotations=n_rotations)
    sRT1, size1, sRT2, size2, sym, shape = _flat_pairs(sRT1, size1, sRT2, size2, symmetric)
    out = pair_ious(sRT1, size1, sRT2, size2, sym, (convention,), n_rotations=n_rotations)[convention]
    return out.reshape(shape)


def pair_ious(pred_RT: np.ndarray, pred_size: np.ndarray, gt_RT: np.ndarray, gt_size: np.ndarray,
              symmetric: np.ndarray, conventions: Iterable[str] = ("legacy", "correct"),
              n_rotations: int = N_SYM_ROTATIONS, chunk: int = 8192) -> dict[str, np.ndarray]:
    """IoU of flat pairs for several conventions at once (shared corner computation).

    pred_RT, gt_RT: (P, 4, 4); pred_size, gt_size: (P, 3); symmetric: (P,) bool.
    Returns {convention: (P,) float64}. Invalid (non-finite) predictions get 0.
    """
    conventions = tuple(conventions)
    P = len(pred_RT)
    out = {c: np.zeros(P) for c in conventions}
    if P == 0:
        return out
    symmetric = np.asarray(symmetric, bool).reshape(P)
    ok = _valid(pred_RT, pred_size) & _valid(gt_RT, gt_size)
    rots = y_rotations(n_rotations)
    bound_convs = [c for c in conventions if c != "oriented"]
    for sym_flag, rot in ((False, rots[:1]), (True, rots)):
        idx = np.flatnonzero(ok & (symmetric == sym_flag))
        step = max(1, chunk // len(rot))
        for s in range(0, len(idx), step):
            sel = idx[s:s + step]
            # Rotate the prediction's sRT (right-multiplied), as the published evaluator does.
            prt = np.matmul(pred_RT[sel][:, None], rot[None])  # (p, r, 4, 4)
            pc = box_corners(prt, pred_size[sel][:, None])  # (p, r, 8, 3)
            gc = box_corners(gt_RT[sel], gt_size[sel])[:, None]  # (p, 1, 8, 3)
            for c in bound_convs:
                mx1, mn1 = corner_bounds(pc, c)
                mx2, mn2 = corner_bounds(gc, c)
                out[c][sel] = np.maximum(0.0, iou_from_bounds(mx1, mn1, mx2, mn2).max(axis=1))
    if "oriented" in conventions:
        out["oriented"] = oriented_box_iou(pred_RT, pred_size, gt_RT, gt_size, symmetric=symmetric,
                                           n_rotations=n_rotations)
    return out


# ----------------------------------------------------------------------------------------------
# Exact oriented-box IoU (optional; not in the hot path).

def _box_frame(sRT: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Affine map of a box: (M (3,3), t (3,), half extents (3,), volume)."""
    M, t = sRT[:3, :3], sRT[:3, 3]
    half = 0.5 * np.abs(size)
    return M, t, half, abs(float(np.linalg.det(M))) * float(np.prod(2 * half))


def _clip_points(corners_a: np.ndarray, M_b: np.ndarray, t_b: np.ndarray, half_b: np.ndarray,
                 tol: float) -> np.ndarray:
    """Points of box A's polyhedron that bound A∩B: A's corners inside B and A's edges cut by B's faces.

    corners_a: (8, 3) camera frame; B given by its affine frame. Returns (k, 3) camera-frame points.
    """
    Minv = np.linalg.inv(M_b)
    u = (corners_a - t_b) @ Minv.T  # A's corners in B's box coordinates
    lim = half_b * (1 + tol) + tol
    inside = np.all(np.abs(u) <= lim, axis=1)
    pts = [corners_a[inside]]
    p, q = u[_EDGES[:, 0]], u[_EDGES[:, 1]]  # (12, 3)
    d = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        for sign in (-1.0, 1.0):
            lam = (sign * half_b[None] - p) / d  # (12, 3): edge parameter where u_k = ±h_k
            x = p[:, None, :] + lam[..., None] * d[:, None, :]  # (12, 3, 3)
            good = (lam >= -tol) & (lam <= 1 + tol) & np.all(np.abs(x) <= lim, axis=-1)
            good &= np.isfinite(lam)
            if good.any():
                pts.append(x[good] @ M_b.T + t_b)
    return np.concatenate(pts, axis=0)


def _oriented_iou_single(sRT1: np.ndarray, size1: np.ndarray, sRT2: np.ndarray, size2: np.ndarray,
                         tol: float = 1e-9) -> float:
    from scipy.spatial import ConvexHull
    from scipy.spatial import QhullError

    M1, t1, h1, v1 = _box_frame(sRT1, size1)
    M2, t2, h2, v2 = _box_frame(sRT2, size2)
    if not (v1 > 0 and v2 > 0):
        return 0.0
    c1 = (h1 * CORNER_SIGNS) @ M1.T + t1
    c2 = (h2 * CORNER_SIGNS) @ M2.T + t2
    # Every vertex of the intersection of two convex polyhedra is a vertex of one inside the
    # other or an edge of one crossing a face of the other.
    pts = np.concatenate([_clip_points(c1, M2, t2, h2, tol), _clip_points(c2, M1, t1, h1, tol)])
    if len(pts) < 4:
        return 0.0
    try:
        inter = float(ConvexHull(pts).volume)
    except QhullError:  # flat or degenerate intersection
        return 0.0
    inter = min(inter, v1, v2)
    return inter / (v1 + v2 - inter)


def oriented_box_iou(sRT1: np.ndarray, size1: np.ndarray, sRT2: np.ndarray, size2: np.ndarray,
                     symmetric: np.ndarray | bool = False, n_rotations: int = N_SYM_ROTATIONS) -> np.ndarray:
    """Exact IoU of oriented boxes (volume of the convex intersection), broadcast over pairs.

    Same arguments and symmetric handling as :func:`box_iou`. One scipy ConvexHull per pair
    and rotation: use for checks and small sets only.
    """
    a, sa, b, sb, sym, shape = _flat_pairs(sRT1, size1, sRT2, size2, symmetric)
    ok = _valid(a, sa) & _valid(b, sb)
    rots = y_rotations(n_rotations)
    out = np.zeros(len(a))
    for k in np.flatnonzero(ok):
        best = 0.0
        for rot in (rots if sym[k] else rots[:1]):
            best = max(best, _oriented_iou_single(a[k] @ rot, sa[k], b[k], sb[k]))
        out[k] = best
    return out.reshape(shape)
