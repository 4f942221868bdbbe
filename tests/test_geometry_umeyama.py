"""Umeyama: exact recovery, NOCS reference, weights, degeneracy, gradients."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from drpose.geometry import random_rotation, rotation_angle_deg, umeyama, umeyama_is_degenerate


def random_similarity(g, b, dtype=torch.float64):
    R = random_rotation(b, g, dtype=dtype)
    s = (torch.rand(b, generator=g, dtype=torch.float64) * 4.95 + 0.05).to(dtype)
    t = torch.randn(b, 3, generator=g, dtype=torch.float64).to(dtype)
    return s, R, t


def nocs_umeyama(src: np.ndarray, dst: np.ndarray):
    """Numpy transcription of the published NOCS algorithm (NOCS, Wang et al. 2019)."""
    sc, dc = src - src.mean(0), dst - dst.mean(0)
    cov = dc.T @ sc / src.shape[0]
    U, D, Vh = np.linalg.svd(cov)
    if np.linalg.det(U) * np.linalg.det(Vh) < 0:
        D[-1] = -D[-1]
        U[:, -1] = -U[:, -1]
    R = U @ Vh
    s = D.sum() / src.var(0).sum()
    t = dst.mean(0) - s * R @ src.mean(0)
    return s, R, t


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), b=st.integers(1, 4), n=st.sampled_from([3, 5, 33, 200]))
def test_umeyama_recovers_similarity(seed, b, n):
    g = torch.Generator().manual_seed(seed)
    s, R, t = random_similarity(g, b)
    src = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    dst = s[:, None, None] * src @ R.transpose(1, 2) + t[:, None]
    s2, R2, t2 = umeyama(src, dst)
    assert s2.shape == (b,) and R2.shape == (b, 3, 3) and t2.shape == (b, 3)
    assert rotation_angle_deg(R2, R).max() < 1e-3
    torch.testing.assert_close(s2, s, rtol=1e-9, atol=0)
    torch.testing.assert_close(t2, t, rtol=0, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_umeyama_matches_nocs_on_noisy_data(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(33, 3))
    dst = rng.normal(size=(33, 3))  # arbitrary: exercises the reflection fix half the time
    s, R, t = umeyama(torch.from_numpy(src), torch.from_numpy(dst))
    s_ref, R_ref, t_ref = nocs_umeyama(src, dst)
    assert s.shape == () and R.shape == (3, 3) and t.shape == (3,)
    np.testing.assert_allclose(s.item(), s_ref, rtol=1e-10)
    np.testing.assert_allclose(R.numpy(), R_ref, atol=1e-10)
    np.testing.assert_allclose(t.numpy(), t_ref, atol=1e-10)
    assert abs(np.linalg.det(R.numpy()) - 1) < 1e-10


def test_umeyama_weights():
    g = torch.Generator().manual_seed(5)
    s, R, t = random_similarity(g, 2)
    src = torch.randn(2, 40, 3, generator=g, dtype=torch.float64)
    dst = s[:, None, None] * src @ R.transpose(1, 2) + t[:, None]
    dst[:, 30:] += 5 * torch.randn(2, 10, 3, generator=g, dtype=torch.float64)  # corrupted
    w = torch.ones(2, 40, dtype=torch.float64)
    w[:, 30:] = 0
    s2, R2, t2 = umeyama(src, dst, w)
    assert rotation_angle_deg(R2, R).max() < 1e-6
    torch.testing.assert_close(s2, s)
    torch.testing.assert_close(t2, t)
    # Zero weights equal dropping the points; uniform weights equal no weights.
    s3, R3, t3 = umeyama(src[:, :30], dst[:, :30])
    torch.testing.assert_close((s2, R2, t2), (s3, R3, t3))
    wu = torch.full((2, 40), 3.0, dtype=torch.float64)
    torch.testing.assert_close(umeyama(src, dst, wu), umeyama(src, dst))
    with pytest.raises(ValueError):
        umeyama(src, dst, -w)
    with pytest.raises(ValueError):
        umeyama(src, dst, w[:, :5])


def test_umeyama_degenerate_is_finite_and_flagged():
    src = torch.ones(1, 5, 3)
    dst = torch.randn(1, 5, 3, generator=torch.Generator().manual_seed(0))
    s, R, t = umeyama(src, dst)
    assert torch.isfinite(s).all() and torch.isfinite(R).all() and torch.isfinite(t).all()
    assert umeyama_is_degenerate(src).tolist() == [True]
    good = torch.randn(2, 5, 3)
    assert umeyama_is_degenerate(good).tolist() == [False, False]
    assert bool(umeyama_is_degenerate(good[0], torch.tensor([1.0, 0, 0, 0, 0])))
    assert bool(umeyama_is_degenerate(good[0], torch.zeros(5)))
    # Collinear points are not degenerate for scale.
    line = torch.tensor([[0.0, 0, 0], [1, 1, 1], [2, 2, 2]])
    assert not bool(umeyama_is_degenerate(line))
    with pytest.raises(ValueError):
        umeyama(src, dst.new_full((1, 5, 3), float("nan")))
    with pytest.raises(ValueError):
        umeyama(src, dst[:, :4])


def test_umeyama_gradcheck():
    g = torch.Generator().manual_seed(2)
    src = torch.randn(2, 12, 3, generator=g, dtype=torch.float64, requires_grad=True)
    dst = torch.randn(2, 12, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.rand(2, 12, generator=g, dtype=torch.float64).add(0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: umeyama(a, b, c), (src, dst, w))
    assert torch.autograd.gradcheck(lambda a, b: umeyama(a, b), (src, dst))


def test_umeyama_float32_batch1():
    g = torch.Generator().manual_seed(9)
    s, R, t = random_similarity(g, 1, dtype=torch.float32)
    src = torch.randn(1, 33, 3, generator=g)
    dst = s[:, None, None] * src @ R.transpose(1, 2) + t[:, None]
    s2, R2, t2 = umeyama(src, dst)
    assert s2.dtype == torch.float32
    assert rotation_angle_deg(R2.double(), R.double()).max() < 0.01
    torch.testing.assert_close(s2, s, rtol=1e-4, atol=1e-5)
