"""Pinhole back-projection and projection (OpenCV camera frame: x right, y down, z forward).

Pixel (u, v) = (column, row) has its centre at integer coordinates, as in NOCS/SPD:
x = (u - cx) z / fx, y = (v - cy) z / fy.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["backproject", "backproject_image", "project"]


def _intrinsics(K: Tensor, like: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Validate K (3, 3); returns fx, fy, cx, cy, skew in ``like``'s dtype/device."""
    K = torch.as_tensor(K)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {tuple(K.shape)}")
    K = K.to(dtype=like.dtype, device=like.device)
    if not bool(torch.isfinite(K).all()):
        raise ValueError("K contains NaN or inf")
    if not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0):
        raise ValueError(f"K must have positive focal lengths, got fx={float(K[0, 0])}, fy={float(K[1, 1])}")
    if float(K[1, 0]) != 0 or float(K[2, 0]) != 0 or float(K[2, 1]) != 0 or float(K[2, 2]) != 1:
        raise ValueError(f"K must be upper triangular with K[2, 2] = 1, got {K.tolist()}")
    return K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]


def _check_depth(depth: Tensor) -> None:
    if not isinstance(depth, Tensor):
        raise TypeError(f"depth must be a torch.Tensor, got {type(depth).__name__}")
    if depth.dim() != 2:
        raise ValueError(f"depth must be (H, W), got {tuple(depth.shape)}")
    if not depth.is_floating_point():
        raise ValueError(
            f"depth must be a float tensor in metres, got {depth.dtype} "
            "(multiply raw depth by the dataset's depth_unit first)"
        )


def _unproject(u: Tensor, v: Tensor, z: Tensor, K: tuple[Tensor, ...]) -> Tensor:
    fx, fy, cx, cy, skew = K
    yn = (v - cy) / fy
    xn = (u - cx - skew * yn) / fx
    return torch.stack([xn * z, yn * z, z], dim=-1)


def backproject(depth: Tensor, K: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Back-project valid depth pixels to camera-frame points.

    Args:
        depth: (H, W) float depth in metres; pixels with depth <= 0 or non-finite are skipped.
        K: (3, 3) intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
        mask: (H, W) bool, optional extra selection.

    Returns:
        points: (N, 3) in depth's dtype/device, row-major pixel order.
        pix: (N, 2) long [v, u] = [row, column] of each point.
    """
    _check_depth(depth)
    valid = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        if mask.shape != depth.shape or mask.dtype != torch.bool:
            raise ValueError(
                f"mask must be a bool tensor of shape {tuple(depth.shape)}, "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
        valid = valid & mask.to(depth.device)
    k = _intrinsics(K, depth)
    pix = valid.nonzero()
    z = depth[pix[:, 0], pix[:, 1]]
    pts = _unproject(pix[:, 1].to(depth.dtype), pix[:, 0].to(depth.dtype), z, k)
    return pts, pix


def backproject_image(depth: Tensor, K: Tensor) -> Tensor:
    """Per-pixel camera-frame points.

    Args:
        depth: (H, W) float depth in metres (0 gives the point (0, 0, 0)).
        K: (3, 3) intrinsics.

    Returns:
        (H, W, 3).
    """
    _check_depth(depth)
    k = _intrinsics(K, depth)
    h, w = depth.shape
    v = torch.arange(h, dtype=depth.dtype, device=depth.device)[:, None].expand(h, w)
    u = torch.arange(w, dtype=depth.dtype, device=depth.device)[None, :].expand(h, w)
    return _unproject(u, v, depth, k)


def project(points: Tensor, K: Tensor) -> Tensor:
    """Project camera-frame points to continuous pixel coordinates.

    Args:
        points: (..., 3) with z > 0 (not checked: z = 0 gives inf, z < 0 a mirrored pixel).
        K: (3, 3) intrinsics.

    Returns:
        (..., 2) (u, v) = (column, row), pixel centres at integers.
    """
    if not isinstance(points, Tensor) or not points.is_floating_point() or points.shape[-1] != 3:
        raise ValueError(f"points must be a float tensor (..., 3), got {getattr(points, 'shape', None)}")
    fx, fy, cx, cy, skew = _intrinsics(K, points)
    x, y, z = points.unbind(-1)
    xn, yn = x / z, y / z
    return torch.stack([fx * xn + skew * yn + cx, fy * yn + cy], dim=-1)
