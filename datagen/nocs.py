"""Exact NOCS maps and per-instance ground truth from depth, mask and the known poses.

NOCS is computed analytically (x_nocs = R^T (x_cam - t) / s on back-projected depth),
never read back from an 8-bit colour render.
"""
from __future__ import annotations

import numpy as np
import torch

from drpose.geometry import backproject


def nocs_map(depth: np.ndarray, mask: np.ndarray, K: np.ndarray,
             poses: list[tuple[float, np.ndarray, np.ndarray]]) -> np.ndarray:
    """NOCS coordinates per pixel.

    depth: (H,W) float metres; mask: (H,W) uint8, k = poses[k-1]; K: (3,3);
    poses: list of (s, R (3,3), t (3,)) with x_cam = s R x_nocs + t.
    Returns (H,W,3) float32, 0 outside instances (and where depth is 0).
    """
    out = np.zeros(depth.shape + (3,), np.float32)
    sel = (mask > 0) & (mask <= len(poses)) & (depth > 0)
    if not poses or not sel.any():
        return out
    pts, pix = backproject(torch.from_numpy(depth.astype(np.float64)), torch.from_numpy(K.astype(np.float64)),
                           torch.from_numpy(sel))
    pts, pix = pts.numpy(), pix.numpy()
    k = mask[pix[:, 0], pix[:, 1]].astype(np.int64) - 1
    s = np.array([p[0] for p in poses], np.float64)
    R = np.stack([p[1] for p in poses]).astype(np.float64)
    t = np.stack([p[2] for p in poses]).astype(np.float64)
    # x_nocs = R^T (x - t) / s, per pixel with its own instance's pose.
    local = np.einsum("nji,nj->ni", R[k], pts - t[k]) / s[k, None]
    out[pix[:, 0], pix[:, 1]] = local
    return out


def visible_pixels(mask: np.ndarray, depth: np.ndarray, n: int) -> np.ndarray:
    """Count of pixels with mask == k and depth > 0 for k = 1..n. Returns (n,) int."""
    m = mask[depth > 0]
    return np.bincount(m.ravel(), minlength=n + 1)[1 : n + 1]


def handle_pixels(nocs: np.ndarray, sel: np.ndarray, body_radius: float, margin: float = 0.02) -> int:
    """Pixels of a mug's handle among ``sel`` (H,W) bool.

    A mug's body axis is the y axis with the handle toward +x, so handle points are the
    ones farther from the axis than the body radius, on the +x side.
    """
    p = nocs[sel]
    r = np.hypot(p[:, 0], p[:, 2])
    return int(np.count_nonzero((p[:, 0] > 0) & (r > body_radius + margin)))


def mug_body_radius(vertices: np.ndarray) -> float:
    """Body radius of a canonical mug (V,3): its half extent along z (the handle lies along +x)."""
    return float(np.max(np.abs(vertices[:, 2])))
