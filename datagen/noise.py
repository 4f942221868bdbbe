"""Optional depth-sensor noise (off by default): z-dependent Gaussian, edge dropout, holes."""
from __future__ import annotations

import numpy as np

from datagen.config import NoiseConfig


def depth_edges(depth: np.ndarray, jump: float = 0.02) -> np.ndarray:
    """(H,W) bool: pixels next to a depth discontinuity larger than ``jump`` metres or to missing depth."""
    d = depth
    edge = np.zeros(d.shape, bool)
    for axis in (0, 1):
        diff = np.abs(np.diff(d, axis=axis))
        missing = np.diff((d > 0).astype(np.int8), axis=axis) != 0
        e = (diff > jump) | missing
        if axis == 0:
            edge[:-1] |= e
            edge[1:] |= e
        else:
            edge[:, :-1] |= e
            edge[:, 1:] |= e
    return edge & (d > 0)


def add_depth_noise(depth: np.ndarray, cfg: NoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of ``depth`` (H,W) metres. Zero stays zero; negative results become 0."""
    if not cfg.enabled:
        return depth
    d = depth.astype(np.float64).copy()
    valid = d > 0
    sigma = cfg.sigma_base + cfg.sigma_quadratic * d**2
    d[valid] += rng.normal(size=int(valid.sum())) * sigma[valid]
    edges = depth_edges(depth)
    drop = edges & (rng.uniform(size=d.shape) < cfg.edge_dropout)
    d[drop] = 0.0
    H, W = d.shape
    vv, uu = np.mgrid[0:H, 0:W]
    for _ in range(cfg.holes):
        cu, cv = rng.uniform(0, W), rng.uniform(0, H)
        ru, rv = rng.uniform(*cfg.hole_radius, size=2)
        d[((uu - cu) / ru) ** 2 + ((vv - cv) / rv) ** 2 <= 1.0] = 0.0
    d[d < 0] = 0.0
    return d.astype(np.float32)
