"""Training-time canonicalisation of rotationally symmetric instances (docs/pipeline.md, Datasets; SPD/SGPA).

For an object symmetric about its y axis the yaw is unobservable, so regressing its NOCS
would ask for an average over every yaw. The reference data loaders therefore replace each
such pose by an equivalent one with a fixed yaw, and move the NOCS coordinates with it. With
``M`` a rotation about y:

    x_cam = s R x + t = s (R M) (M^T x) + t      -> R' = R M,  x' = M^T x (rows: x @ M).

``M`` maximises ``R'[0,0]``: the object's x axis is turned as close to the camera's x axis as
the symmetry axis allows. SGPA's rule maximises ``R'[0,0] + R'[2,2]`` instead; for an upright
object seen from above, the weight of its yaw term is about 1 - cos(elevation), so with the
generator's tilt a small pose change swings the canonical yaw by several times as much
(docs/status.md, training targets). Both rules give poses the metric cannot tell apart.
"""
from __future__ import annotations

import numpy as np

__all__ = ["canonical_yaw_map"]


def canonical_yaw_map(R: np.ndarray) -> np.ndarray:
    """Rotation about y that fixes the yaw of a y-symmetric object's pose.

    Args:
        R: (3, 3) object -> camera rotation.

    Returns:
        (3, 3) M with ``(R @ M)[0, 0]`` maximal; apply ``R @ M`` to the rotation and ``x @ M``
        to (N, 3) object-frame rows (NOCS). The identity when the camera's x axis is the
        symmetry axis (|.| < 1e-9: every yaw is equally close).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must be (3, 3), got {R.shape}")
    # (R M)[0,0] = c R00 - s R02 for M = [[c,0,s],[0,1,0],[-s,0,c]]: maximal at (c, s) ∝ (R00, -R02).
    a, b = R[0, 0], -R[0, 2]
    r = float(np.hypot(a, b))
    if r < 1e-9:
        return np.eye(3)
    c, s = a / r, b / r
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
