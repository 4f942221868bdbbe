"""FPS, gather and grid subsampling against naive references."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from drpose.geometry import farthest_point_sample, gather_points, grid_subsample


def naive_fps(pts: np.ndarray, n: int, skip: bool) -> list[int]:
    """Sequential transcription of the pointnet2 kernel (one cloud)."""
    num = pts.shape[0]
    temp = np.full(num, 1e10)
    out = [0]
    old = 0
    for _ in range(1, n):
        best, besti = -1.0, 0
        for k in range(num):
            if skip and float(pts[k] @ pts[k]) <= 1e-3:
                continue
            d = float(((pts[k] - pts[old]) ** 2).sum())
            temp[k] = min(d, temp[k])
            if temp[k] > best:
                best, besti = temp[k], k
        old = besti
        out.append(old)
    return out


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    b=st.integers(1, 3),
    num=st.integers(1, 40),
    frac=st.floats(0.05, 1.0),
    skip=st.booleans(),
)
def test_fps_matches_naive_loop(seed, b, num, frac, skip):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(b, num, 3))
    # Zero-padding rows (the case the skip rule exists for), keeping index 0 a real point.
    zero = rng.random((b, num)) < 0.3
    zero[:, 0] = False
    pts[zero] = 0.0
    n = max(1, int(frac * num))
    got = farthest_point_sample(torch.from_numpy(pts), n, skip_small_norm=skip)
    assert got.shape == (b, n) and got.dtype == torch.long
    for i in range(b):
        assert got[i].tolist() == naive_fps(pts[i], n, skip)
        if skip:
            n_valid = int((~zero[i]).sum())
            picked = got[i, : min(n, n_valid)]
            assert not zero[i][picked.numpy()].any(), "a small-norm point was picked"


def test_fps_spreads_and_is_distinct():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(1, 33, 3, generator=g)
    idx = farthest_point_sample(pts, 33)
    assert sorted(idx[0].tolist()) == list(range(33))  # a permutation when n == N
    assert farthest_point_sample(pts.float(), 7, start=5)[0, 0] == 5


def test_fps_rejects_bad_n():
    pts = torch.rand(2, 10, 3)
    with pytest.raises(ValueError):
        farthest_point_sample(pts, 11)
    with pytest.raises(ValueError):
        farthest_point_sample(pts, 0)
    with pytest.raises(ValueError):
        farthest_point_sample(pts[0], 3)


def test_gather_points_shapes_and_values():
    pts = torch.arange(2 * 5 * 4, dtype=torch.float32).view(2, 5, 4)
    idx = torch.tensor([[[0, 4], [1, 1], [2, 3]], [[4, 4], [0, 0], [3, 2]]])
    out = gather_points(pts, idx)
    assert out.shape == (2, 3, 2, 4)
    for b in range(2):
        assert torch.equal(out[b], pts[b][idx[b]])
    with pytest.raises(ValueError):
        gather_points(pts, torch.tensor([[5], [0]]))
    with pytest.raises(ValueError):
        gather_points(pts, torch.tensor([[-1], [0]]))


def test_gather_points_gradient():
    pts = torch.rand(1, 6, 3, dtype=torch.float64, requires_grad=True)
    out = gather_points(pts, torch.tensor([[0, 0, 5]]))
    out.sum().backward()
    assert pts.grad[0, 0].tolist() == [2.0, 2.0, 2.0]
    assert pts.grad[0, 5].tolist() == [1.0, 1.0, 1.0]
    assert pts.grad[0, 1:5].abs().sum() == 0


def naive_grid(pts: np.ndarray, dl: float) -> dict[tuple[int, int, int], np.ndarray]:
    origin = np.floor(pts.min(0) / dl) * dl
    cells: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in pts:
        key = tuple(int(c) for c in np.floor((p - origin) / dl))
        cells.setdefault(key, []).append(p)
    return {k: np.mean(v, axis=0) for k, v in cells.items()}


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    lengths=st.lists(st.integers(0, 60), min_size=1, max_size=4),
    dl=st.sampled_from([0.05, 0.1, 0.3]),
)
def test_grid_subsample_barycentres(seed, lengths, dl):
    rng = np.random.default_rng(seed)
    clouds = [rng.uniform(-0.5, 0.7, size=(n, 3)) for n in lengths]
    stacked = np.concatenate(clouds, 0) if sum(lengths) else np.zeros((0, 3))
    sub, sub_len = grid_subsample(torch.from_numpy(stacked), torch.tensor(lengths), dl)
    assert sub_len.tolist() == [len(naive_grid(c, dl)) if len(c) else 0 for c in clouds]
    off = 0
    for c, m in zip(clouds, sub_len.tolist()):
        got = sub[off : off + m].numpy()
        off += m
        if not len(c):
            continue
        ref = naive_grid(c, dl)
        origin = np.floor(c.min(0) / dl) * dl
        keys = [tuple(int(v) for v in np.floor((p - origin) / dl)) for p in got]
        # Each output is the barycentre of its own voxel, and each voxel appears once.
        assert len(set(keys)) == m
        for k, p in zip(keys, got):
            np.testing.assert_allclose(p, ref[k], atol=1e-12)
        # Deterministic KPConv linear order (x fastest).
        lin = [k[0] + 10**4 * (k[1] + 10**4 * k[2]) for k in keys]
        assert lin == sorted(lin)
    assert off == sub.shape[0]


def test_grid_subsample_hand_case_and_errors():
    pts = torch.tensor([[0.01, 0.01, 0.01], [0.03, 0.01, 0.01], [0.15, 0.0, 0.0], [5.0, 5.0, 5.0]])
    sub, n = grid_subsample(pts, torch.tensor([3, 1]), 0.1)
    assert n.tolist() == [2, 1]
    torch.testing.assert_close(sub, torch.tensor([[0.02, 0.01, 0.01], [0.15, 0.0, 0.0], [5.0, 5.0, 5.0]]))
    with pytest.raises(ValueError):
        grid_subsample(pts, torch.tensor([3, 2]), 0.1)
    with pytest.raises(ValueError):
        grid_subsample(pts, torch.tensor([4]), 0.0)


def test_grid_subsample_return_index_averages_values():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(40, 3, generator=g, dtype=torch.float64)
    lengths = torch.tensor([15, 0, 25])
    sub, n, idx = grid_subsample(pts, lengths, 0.3, return_index=True)
    assert idx.shape == (40,) and int(idx.max()) < sub.shape[0]
    counts = torch.bincount(idx, minlength=sub.shape[0]).double()
    torch.testing.assert_close(torch.zeros_like(sub).index_add_(0, idx, pts) / counts[:, None], sub)
    # Points of cloud b map into cloud b's block of outputs.
    bounds = torch.cumsum(n, 0)
    cloud_of_out = torch.bucketize(idx, bounds, right=True)
    assert cloud_of_out.tolist() == [0] * 15 + [2] * 25
