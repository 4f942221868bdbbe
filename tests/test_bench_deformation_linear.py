"""benchmarks/bench_deformation_linear.py: its pure parts on hand-made point sets."""
from __future__ import annotations

import numpy as np
import torch

from benchmarks.bench_deformation_linear import (chamfer_barycentre, features, fit_linear, nn_offsets,
                                                 partial_view)


def test_features_of_a_box():
    pts = np.array([[0, 0, 0], [2, 0, 0], [0, 4, 0], [2, 4, 6]], float)
    f = features(pts)
    assert f.shape == (10,)
    np.testing.assert_allclose(f[:3], [2, 4, 6])
    np.testing.assert_allclose(f[3:6], pts.mean(0) - [1, 2, 3])
    np.testing.assert_allclose(f[6:9], pts.std(0))
    assert f[9] == 1.0


def test_fit_linear_recovers_a_linear_map():
    rng = np.random.default_rng(0)
    x = np.c_[rng.normal(size=(50, 3)), np.ones(50)]
    w = rng.normal(size=(4, 6))
    np.testing.assert_allclose(fit_linear(x, x @ w, ridge=1e-9), w, atol=1e-6)


def test_barycentre_of_one_repeated_shape_is_that_shape():
    g = torch.Generator().manual_seed(1)
    s = torch.randn(64, 3, generator=g)
    p = chamfer_barycentre(torch.stack([s, s, s]), n=64, rounds=3)
    torch.testing.assert_close(p, s)
    torch.testing.assert_close(nn_offsets(p, s), torch.zeros_like(s))


def test_partial_view_keeps_the_asked_share_facing_up():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(1000, 3))
    part = partial_view(pts, np.random.default_rng(3), keep=0.55)
    assert abs(len(part) - 550) <= 1
