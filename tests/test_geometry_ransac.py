"""RANSAC + Umeyama: recovery with outliers, failure on noise, determinism, and equality
with a slow sequential transcription of the NOCS loop."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from drpose.geometry import (
    random_rotation,
    ransac_umeyama,
    ransac_umeyama_batch,
    rotation_angle_deg,
    umeyama,
    umeyama_is_degenerate,
)


def nocs_umeyama_np(src: np.ndarray, dst: np.ndarray):
    sc, dc = src - src.mean(0), dst - dst.mean(0)
    U, D, Vh = np.linalg.svd(dc.T @ sc / src.shape[0])
    if np.linalg.det(U) * np.linalg.det(Vh) < 0:
        D[-1] = -D[-1]
        U[:, -1] = -U[:, -1]
    R = U @ Vh
    var = src.var(0).sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        s = D.sum() / var
    return s, R, dst.mean(0) - s * R @ src.mean(0)


def sequential_ransac(src, dst, samples, max_iters=128, confidence=0.99, min_ratio=0.1):
    """The NOCS loop, one hypothesis at a time, on the same pre-drawn samples."""
    n = src.shape[0]
    tau = 2 * np.linalg.norm(src - src.mean(0), axis=1).max() / 10
    best_ratio, best_idx, best_i, last = 0.0, np.arange(n), -1, max_iters - 1
    for i in range(max_iters):
        hs, hd = src[samples[i]], dst[samples[i]]
        if np.unique(hs, axis=0).shape[0] == 1:
            ratio, idx = 0.0, np.zeros(0, dtype=np.int64)  # NOCS: NaN scale -> no inlier
        else:
            # One unbatched fit per hypothesis. torch's SVD, not numpy's: for collinear
            # samples the rotation is not unique and the two LAPACK calls may differ.
            s, R, t = (x.numpy() for x in umeyama(torch.from_numpy(hs), torch.from_numpy(hd)))
            res = np.linalg.norm(dst - (s * src @ R.T + t), axis=1)
            idx = np.where(res < s * tau)[0]
            ratio = idx.shape[0] / n
        if ratio > best_ratio:
            best_ratio, best_idx, best_i = ratio, idx, i
        if 1 - (1 - best_ratio**5) ** i > confidence:
            last = i
            break
    if best_ratio < min_ratio or np.unique(src[best_idx], axis=0).shape[0] == 1:
        return None, best_ratio, last + 1, best_i  # failure (NOCS: None, or NaN from 0/0)
    return nocs_umeyama_np(src[best_idx], dst[best_idx]), best_ratio, last + 1, best_i


def make_problem(seed, n=100, outlier_frac=0.3, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    R = random_rotation(1, g, dtype=dtype)[0]
    s = float(torch.rand((), generator=g, dtype=torch.float64) * 4.95 + 0.05)
    t = torch.randn(3, generator=g, dtype=dtype)
    src = torch.rand(n, 3, generator=g, dtype=dtype) - 0.5  # NOCS-like cube
    dst = s * src @ R.T + t
    n_out = int(outlier_frac * n)
    # Far outliers: shifted by at least one object size in target units.
    shift = torch.randn(n_out, 3, generator=g, dtype=dtype)
    shift = shift / shift.norm(dim=1, keepdim=True) * s * (1.0 + torch.rand(n_out, 1, generator=g, dtype=dtype))
    dst[:n_out] += shift
    return src, dst, s, R, t, n_out


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_ransac_recovers_pose_with_30pct_outliers(seed):
    src, dst, s, R, t, n_out = make_problem(seed)
    res = ransac_umeyama(src, dst, generator=torch.Generator().manual_seed(seed))
    assert res.success
    assert res.inliers.shape == (100,) and res.inliers.dtype == torch.bool
    assert not res.inliers[:n_out].any() and res.inliers[n_out:].all()
    assert res.inlier_ratio == pytest.approx(0.7)
    assert 1 <= res.iterations <= 128
    assert rotation_angle_deg(res.R, R).item() < 1e-6
    # noiseless float64 fit of 70 inliers: Umeyama's SVD recovers s to ~1e-14 relative on any kernel
    assert abs(res.scale.item() - s) < 1e-9 * s
    torch.testing.assert_close(res.t, t)
    M = res.matrix()
    assert M.shape == (4, 4)
    torch.testing.assert_close(M[:3, :3], s * R)


def test_ransac_pure_noise_fails_without_disguised_identity():
    g = torch.Generator().manual_seed(0)
    src = torch.rand(200, 3, generator=g) - 0.5
    dst = torch.rand(200, 3, generator=g) * 50
    res = ransac_umeyama(src, dst, generator=torch.Generator().manual_seed(0))
    assert not res.success
    assert res.inlier_ratio < 0.1
    assert res.iterations == 128
    assert torch.isnan(res.scale) and torch.isnan(res.R).all() and torch.isnan(res.t).all()


def test_ransac_deterministic_with_seeded_generator():
    src, dst, *_ = make_problem(7, n=80, outlier_frac=0.6, dtype=torch.float32)
    a = ransac_umeyama(src, dst, generator=torch.Generator().manual_seed(11))
    b = ransac_umeyama(src, dst, generator=torch.Generator().manual_seed(11))
    assert a.iterations == b.iterations and a.best_iteration == b.best_iteration
    assert torch.equal(a.inliers, b.inliers) and torch.equal(a.R, b.R) and torch.equal(a.t, b.t)
    # Default generator is seeded too.
    c, d = ransac_umeyama(src, dst), ransac_umeyama(src, dst)
    assert torch.equal(c.R, d.R) and c.iterations == d.iterations
    # The batch helper equals successive calls on one generator.
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    batch = ransac_umeyama_batch([(src, dst), (src[:50], dst[:50])], generator=g1)
    single = [ransac_umeyama(src, dst, generator=g2), ransac_umeyama(src[:50], dst[:50], generator=g2)]
    for x, y in zip(batch, single):
        assert x.iterations == y.iterations and torch.equal(x.inliers, y.inliers)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.sampled_from([6, 33, 120]),
    outlier_frac=st.sampled_from([0.3, 0.7, 0.9, 0.97]),
    noise=st.sampled_from([0.0, 0.02]),
)
def test_vectorised_ransac_equals_sequential(seed, n, outlier_frac, noise):
    src, dst, *_ = make_problem(seed, n=n, outlier_frac=outlier_frac)
    rng = np.random.default_rng(seed)
    dst = dst + torch.from_numpy(rng.normal(scale=noise, size=dst.shape))
    if n == 6:
        src[1] = src[0]  # duplicate points make degenerate 5-samples likely
        dst[1] = dst[0]
    res = ransac_umeyama(src, dst, generator=torch.Generator().manual_seed(seed))
    samples = torch.randint(n, (128, 5), generator=torch.Generator().manual_seed(seed)).numpy()
    ref, ratio, iters, best_i = sequential_ransac(src.numpy(), dst.numpy(), samples)
    assert res.iterations == iters
    assert res.best_iteration == best_i
    assert res.inlier_ratio == pytest.approx(ratio, abs=1e-12)
    assert res.success == (ref is not None)
    if ref is not None:
        s, R, t = ref
        # same inliers, same float64 Umeyama refit on both sides: agreement to ~1e-13
        np.testing.assert_allclose(res.scale.item(), s, rtol=1e-9)
        inl = src[res.inliers].numpy()
        # Same mapping of the refitted points in any case ...
        mapped = res.scale.item() * inl @ res.R.numpy().T + res.t.numpy()
        np.testing.assert_allclose(mapped, s * inl @ R.T + t, atol=1e-9)
        # ... and the same rotation where it is unique (inliers not collinear).
        sv = np.linalg.svd(inl - inl.mean(0), compute_uv=False)
        if len(sv) > 1 and sv[1] > 1e-6:
            np.testing.assert_allclose(res.R.numpy(), R, atol=1e-9)
            np.testing.assert_allclose(res.t.numpy(), t, atol=1e-9)


def test_early_stop_rule_iteration_count():
    # All inliers: ratio 1 from the first hypothesis, and the rule (exponent i, 0-based)
    # first fires at i = 1, so two hypotheses are evaluated.
    src, dst, *_ = make_problem(1, n=50, outlier_frac=0.0)
    res = ransac_umeyama(src, dst)
    assert res.iterations == 2 and res.best_iteration == 0 and res.inlier_ratio == 1.0
    # 60 % inliers: 1 - (1 - 0.6^5)^i > 0.99 first at i = ceil(log(0.01)/log(1 - 0.6^5)) = 57,
    # or at the best hypothesis' index if that comes later.
    i_stop = math.ceil(math.log(0.01) / math.log(1 - 0.6**5))
    assert 1 - (1 - 0.6**5) ** i_stop > 0.99 >= 1 - (1 - 0.6**5) ** (i_stop - 1)
    src, dst, *_ = make_problem(2, n=200, outlier_frac=0.4)
    res = ransac_umeyama(src, dst, generator=torch.Generator().manual_seed(0))
    assert res.inlier_ratio == 0.6
    assert res.iterations == max(i_stop, res.best_iteration) + 1


def test_ransac_input_errors():
    x = torch.rand(10, 3)
    with pytest.raises(ValueError):
        ransac_umeyama(x, x[:9])
    with pytest.raises(ValueError):
        ransac_umeyama(x[None], x[None])
    with pytest.raises(ValueError):
        ransac_umeyama(x, torch.full_like(x, float("nan")))
    with pytest.raises(ValueError):
        ransac_umeyama(x, x, confidence=1.0)


def test_umeyama_on_ransac_inliers_consistency():
    # The refit is plain Umeyama on the inlier subset.
    src, dst, *_ = make_problem(4, n=60, outlier_frac=0.3)
    res = ransac_umeyama(src, dst)
    s, R, t = umeyama(src[res.inliers], dst[res.inliers])
    assert torch.equal(res.scale, s) and torch.equal(res.R, R) and torch.equal(res.t, t)
    assert not bool(umeyama_is_degenerate(src[res.inliers]))
