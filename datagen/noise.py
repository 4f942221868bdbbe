"""Optional depth-sensor noise (off by default): the model of :mod:`drpose.data.noise` driven by the config."""
from __future__ import annotations

import numpy as np

from datagen.config import NoiseConfig
from drpose.data.noise import DepthNoise, depth_edges
from drpose.data.noise import add_depth_noise as _add_depth_noise

__all__ = ["depth_edges", "add_depth_noise", "noise_params"]


def noise_params(cfg: NoiseConfig) -> DepthNoise:
    """The :class:`~drpose.data.noise.DepthNoise` of a ``noise`` config section."""
    return DepthNoise(sigma_base=cfg.sigma_base, sigma_quadratic=cfg.sigma_quadratic,
                      edge_dropout=cfg.edge_dropout, holes=cfg.holes, hole_radius=tuple(cfg.hole_radius))


def add_depth_noise(depth: np.ndarray, cfg: NoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of ``depth`` (H,W) metres, or ``depth`` itself when ``cfg.enabled`` is false."""
    if not cfg.enabled:
        return depth
    return _add_depth_noise(depth, noise_params(cfg), rng)
