"""Training-time canonicalisation of rotationally symmetric instances (docs/pipeline.md, Datasets; SPD/SGPA).

For an object symmetric about its y axis the yaw is unobservable, so regressing its NOCS
would ask for an average over every yaw. The reference data loaders therefore replace each
such pose by the equivalent one whose rotation is closest to "no yaw", and move the NOCS
coordinates with it. With ``M`` a rotation about y:

    x_cam = s R x + t = s (R M) (M^T x) + t      -> R' = R M,  x' = M^T x (rows: x @ M).

``M`` maximises ``R'[0,0] + R'[2,2]``, i.e. the yaw of R' is as close to 0 as possible.
"""
from __future__ import annotations

import numpy as np

__all__ = ["canonical_yaw_map"]


def canonical_yaw_map(R: np.ndarray) -> np.ndarray:
    """Rotation about y that removes the yaw of a y-symmetric object's pose.

    Args:
        R: (3, 3) object -> camera rotation.

    Returns:
        (3, 3) M with R @ M having maximal trace of its xz block; apply ``R @ M`` to the
        rotation and ``x @ M`` to (N, 3) object-frame rows (NOCS, model points). The
        identity when the xz block gives no direction (|.| < 1e-9).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must be (3, 3), got {R.shape}")
    # (R M)[0,0] + (R M)[2,2] = c (R00 + R22) + s (R20 - R02) for M = [[c,0,s],[0,1,0],[-s,0,c]].
    a, b = R[0, 0] + R[2, 2], R[2, 0] - R[0, 2]
    r = float(np.hypot(a, b))
    if r < 1e-9:
        return np.eye(3)
    c, s = a / r, b / r
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
