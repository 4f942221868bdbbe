"""Similarity transforms x' = s R x + t as 4x4 matrices, and rotation helpers.

All functions take arbitrary leading batch dims ``...`` and follow input device/dtype.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "similarity_matrix",
    "decompose_similarity",
    "apply_similarity",
    "rotation_about_y",
    "rotation_to_y",
    "quaternion_to_matrix",
    "random_rotation",
    "rotation_angle_deg",
]


def similarity_matrix(scale: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """Compose [[s R, t], [0, 1]].

    Args:
        scale: (...) ; R: (..., 3, 3); t: (..., 3).

    Returns:
        (..., 4, 4).
    """
    scale = torch.as_tensor(scale, dtype=R.dtype, device=R.device)
    if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
        raise ValueError(f"R must be (..., 3, 3) and t (..., 3), got {tuple(R.shape)}, {tuple(t.shape)}")
    lead = torch.broadcast_shapes(scale.shape, R.shape[:-2], t.shape[:-1])
    sR = (scale[..., None, None] * R).expand(*lead, 3, 3)
    top = torch.cat([sR, t[..., :, None].to(R.dtype).expand(*lead, 3, 1)], dim=-1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=R.dtype, device=R.device).expand(*lead, 1, 4)
    return torch.cat([top, bottom], dim=-2)


def decompose_similarity(T: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Split a similarity matrix into (scale, R, t), scale = cbrt(det(T[:3, :3])).

    Args:
        T: (..., 4, 4) with det(T[:3, :3]) > 0.

    Returns:
        scale (...), R (..., 3, 3) = T[:3, :3] / scale, t (..., 3).

    Raises:
        ValueError: if any upper-left block has a non-positive determinant (a reflection
            or singular matrix is not a similarity).
    """
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must be (..., 4, 4), got {tuple(T.shape)}")
    A = T[..., :3, :3]
    det = torch.linalg.det(A)
    if not bool((det > 0).all()):
        raise ValueError("T[:3, :3] must have a positive determinant to be a similarity")
    scale = det.pow(1.0 / 3.0)
    return scale, A / scale[..., None, None], T[..., :3, 3]


def apply_similarity(T: Tensor, pts: Tensor) -> Tensor:
    """Transform points by 4x4 matrices.

    Args:
        T: (..., 4, 4); pts: (..., N, 3) (leading dims broadcast).

    Returns:
        (..., N, 3) = pts @ T[:3, :3]^T + T[:3, 3].
    """
    if T.shape[-2:] != (4, 4) or pts.shape[-1] != 3:
        raise ValueError(
            f"T must be (..., 4, 4) and pts (..., N, 3), got {tuple(T.shape)}, {tuple(pts.shape)}"
        )
    return pts @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def rotation_about_y(theta: Tensor) -> Tensor:
    """Rotation by ``theta`` radians about +y (right-handed).

    Args:
        theta: (...) angles.

    Returns:
        (..., 3, 3) = [[c, 0, s], [0, 1, 0], [-s, 0, c]].
    """
    theta = torch.as_tensor(theta)
    if not theta.is_floating_point():
        theta = theta.to(torch.get_default_dtype())
    c, s = theta.cos(), theta.sin()
    o, z = torch.ones_like(theta), torch.zeros_like(theta)
    rows = [torch.stack([c, z, s], -1), torch.stack([z, o, z], -1), torch.stack([-s, z, c], -1)]
    return torch.stack(rows, -2)


def rotation_to_y(u: Tensor) -> Tensor:
    """The smallest rotation taking the direction ``u`` to +y (Rodrigues' formula about u x y).

    Args:
        u: (..., 3) non-zero directions (normalised here).

    Returns:
        (..., 3, 3) Q with Q u/|u| = +y; for u along -y, the half turn about +x.
    """
    if u.shape[-1] != 3:
        raise ValueError(f"u must be (..., 3), got {tuple(u.shape)}")
    u = u / u.norm(dim=-1, keepdim=True)
    x, y, z = u.unbind(-1)
    c = y  # cos of the angle to +y
    zero = torch.zeros_like(c)
    # v = u x (0, 1, 0) = (-z, 0, x); K = [v]_x
    K = torch.stack([torch.stack([zero, -x, zero], -1),
                     torch.stack([x, zero, z], -1),
                     torch.stack([zero, -z, zero], -1)], -2)
    eye = torch.eye(3, dtype=u.dtype, device=u.device).expand(K.shape)
    Q = eye + K + K @ K / (1 + c).clamp(min=1e-12)[..., None, None]
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=u.dtype, device=u.device)).expand(K.shape)
    return torch.where((c < -1 + 1e-9)[..., None, None], flip, Q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions (w, x, y, z); normalised here.

    Args:
        q: (..., 4), non-zero.

    Returns:
        (..., 3, 3).
    """
    if q.shape[-1] != 4:
        raise ValueError(f"q must be (..., 4), got {tuple(q.shape)}")
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    m = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(m, -1).view(*q.shape[:-1], 3, 3)


def random_rotation(
    n: int,
    generator: torch.Generator | None = None,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Rotations uniform on SO(3) (normalised 4D Gaussian quaternions).

    Args:
        n: number of rotations.
        generator: torch.Generator; samples are drawn on its device, in float64.
        dtype, device: of the output (device defaults to the generator's).

    Returns:
        (n, 3, 3).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    gdev = generator.device if generator is not None else torch.device("cpu")
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64, device=gdev)
    # A near-zero quaternion has probability ~0; guard anyway rather than divide by 0.
    unit = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=q.dtype, device=gdev)
    q = torch.where(q.norm(dim=-1, keepdim=True) > 1e-12, q, unit)
    return quaternion_to_matrix(q).to(dtype=dtype, device=device if device is not None else gdev)


def rotation_angle_deg(R1: Tensor, R2: Tensor) -> Tensor:
    """Geodesic angle between rotations, in degrees in [0, 180].

    Args:
        R1, R2: (..., 3, 3) (broadcast).

    Returns:
        (...) angle of R1 R2^T, via atan2(|axis part|, trace part), which stays accurate
        near 0 and 180 degrees (unlike arccos of the trace).
    """
    if R1.shape[-2:] != (3, 3) or R2.shape[-2:] != (3, 3):
        raise ValueError(f"R1, R2 must be (..., 3, 3), got {tuple(R1.shape)}, {tuple(R2.shape)}")
    M = R1 @ R2.transpose(-1, -2)
    cos2 = M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0  # 2 cos(angle)
    v = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    sin2 = v.norm(dim=-1)  # 2 sin(angle)
    return torch.atan2(sin2, cos2) * (180.0 / math.pi)
