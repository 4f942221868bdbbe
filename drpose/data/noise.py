"""Depth-sensor noise model: z-dependent Gaussian, dropout at depth edges, elliptical holes.

One owner for the model: the generator (``datagen.noise``, config ``noise``; docs/datagen.md)
renders noisy shards with it, and the training datasets (:mod:`drpose.data.segmentation`)
augment clean depth with it. The axial noise grows with the square of the depth, as measured
for structured-light sensors (Nguyen, Izadi, Lovell, "Modeling Kinect Sensor Noise for Improved
3D Reconstruction and Tracking", 3DIMPVT 2012); such sensors also lose depth at object
boundaries and in small blobs, which the dropout and the holes imitate.

The random draws and their order are part of the contract: rendered shards are byte-identical
for a given seed, so changing what is drawn (or when) changes every noisy dataset.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DepthNoise", "depth_edges", "add_depth_noise"]


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of :func:`add_depth_noise` (defaults equal ``datagen.config.NoiseConfig``'s).

    sigma = sigma_base + sigma_quadratic * z^2 (metres, z in metres) is the std of the Gaussian
    added to every pixel with depth; a pixel next to a depth edge loses its depth with
    probability ``edge_dropout``; ``holes`` ellipses with semi-axes drawn uniformly from
    ``hole_radius`` (pixels) are cut out of the frame.
    """

    sigma_base: float = 0.001
    sigma_quadratic: float = 0.0019
    edge_dropout: float = 0.3
    holes: int = 3
    hole_radius: tuple[float, float] = (3.0, 12.0)

    def __post_init__(self) -> None:
        for name in ("sigma_base", "sigma_quadratic"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"DepthNoise.{name} must be finite and >= 0, got {v}")
        if not 0.0 <= self.edge_dropout <= 1.0:
            raise ValueError(f"DepthNoise.edge_dropout must be in [0, 1], got {self.edge_dropout}")
        if int(self.holes) != self.holes or self.holes < 0:
            raise ValueError(f"DepthNoise.holes must be an integer >= 0, got {self.holes}")
        r = tuple(self.hole_radius)
        if len(r) != 2 or not (0 < r[0] <= r[1] < math.inf):
            raise ValueError(f"DepthNoise.hole_radius must be (min, max) pixels with 0 < min <= max, got {r}")
        object.__setattr__(self, "hole_radius", (float(r[0]), float(r[1])))
        object.__setattr__(self, "holes", int(self.holes))


def depth_edges(depth: np.ndarray, jump: float = 0.02) -> np.ndarray:
    """(H,W) bool: pixels with depth next to a discontinuity larger than ``jump`` metres or to missing depth.

    Args:
        depth: (H,W) metres, 0 = no depth.
    """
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


def add_depth_noise(depth: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of ``depth`` (H,W) metres as (H,W) float32. Zero stays zero; negative results become 0.

    Draws, in this order: one normal per pixel with depth (row-major), one uniform per pixel
    (edge dropout), then per hole its centre (u, v) and its two semi-axes.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H,W), got shape {depth.shape}")
    d = depth.astype(np.float64)  # a copy
    valid = d > 0
    dv = d[valid]
    d[valid] = dv + rng.normal(size=dv.size) * (noise.sigma_base + noise.sigma_quadratic * dv**2)
    drop = depth_edges(depth) & (rng.uniform(size=d.shape) < noise.edge_dropout)
    d[drop] = 0.0
    H, W = d.shape
    for _ in range(noise.holes):
        cu, cv = rng.uniform(0, W), rng.uniform(0, H)
        ru, rv = rng.uniform(*noise.hole_radius, size=2)
        # Only the ellipse's bounding box (plus a pixel) can be inside: |u - cu| <= ru there.
        u0, u1 = max(int(cu - ru) - 1, 0), min(int(cu + ru) + 2, W)
        v0, v1 = max(int(cv - rv) - 1, 0), min(int(cv + rv) + 2, H)
        if u0 >= u1 or v0 >= v1:
            continue
        uu = np.arange(u0, u1)[None, :]
        vv = np.arange(v0, v1)[:, None]
        d[v0:v1, u0:u1][((uu - cu) / ru) ** 2 + ((vv - cv) / rv) ** 2 <= 1.0] = 0.0
    d[d < 0] = 0.0
    return d.astype(np.float32)
