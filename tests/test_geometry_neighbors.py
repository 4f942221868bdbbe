"""kNN, ball query, three-NN interpolation and radius neighbours against brute force."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from drpose.geometry import ball_query, knn, radius_neighbors, three_nn_interpolate
from drpose.geometry import neighbors as nb_mod


def brute_d2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    b=st.integers(1, 3),
    m=st.integers(1, 33),
    n=st.integers(1, 33),
    d=st.sampled_from([2, 3, 7]),
    kfrac=st.floats(0.0, 1.0),
)
def test_knn_matches_brute_force(seed, b, m, n, d, kfrac):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(b, m, d))
    r = rng.normal(size=(b, n, d))
    k = max(1, int(round(kfrac * n)))
    d2, idx = knn(torch.from_numpy(q), torch.from_numpy(r), k)
    assert d2.shape == idx.shape == (b, m, k)
    for i in range(b):
        full = brute_d2(q[i], r[i])
        order = np.argsort(full, axis=1, kind="stable")[:, :k]
        np.testing.assert_array_equal(idx[i].numpy(), order)
        np.testing.assert_allclose(d2[i].numpy(), np.take_along_axis(full, order, 1), rtol=1e-12, atol=1e-14)


def test_knn_self_first_and_chunked(monkeypatch):
    # A tiny chunk forces the multi-chunk path; float32, odd N.
    monkeypatch.setattr(nb_mod, "_CHUNK_ELEMS", 40)
    g = torch.Generator().manual_seed(3)
    p = torch.rand(2, 33, 3, generator=g)
    d2, idx = knn(p, p, 8)
    assert torch.equal(idx[..., 0], torch.arange(33).expand(2, 33))
    assert torch.all(d2[..., 0] == 0)
    assert torch.all(d2[..., 1:] >= d2[..., :-1])
    monkeypatch.undo()
    d2b, idxb = knn(p, p, 8)
    assert torch.equal(idx, idxb) and torch.equal(d2, d2b)


def test_knn_gradient_and_errors():
    q = torch.rand(1, 5, 3, dtype=torch.float64, requires_grad=True)
    r = torch.rand(1, 9, 3, dtype=torch.float64, requires_grad=True)
    d2, idx = knn(q, r, 2)
    d2.sum().backward()
    nbr = r.detach()[0][idx[0]]
    expected = 2 * (q.detach()[0][:, None] - nbr).sum(1)
    torch.testing.assert_close(q.grad[0], expected)
    assert r.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        knn(q, r, 10)
    with pytest.raises(ValueError):
        knn(q, r[..., :2], 1)


def brute_ball(c: np.ndarray, p: np.ndarray, r: float, ns: int) -> np.ndarray:
    out = np.zeros((c.shape[0], ns), dtype=np.int64)
    for j, cj in enumerate(c):
        hits = [k for k in range(p.shape[0]) if float(((p[k] - cj) ** 2).sum()) < r * r]
        if hits:
            row = hits[:ns] + [hits[0]] * max(0, ns - len(hits))
            out[j] = row
    return out


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    b=st.integers(1, 2),
    m=st.integers(1, 12),
    n=st.integers(1, 33),
    radius=st.floats(0.05, 1.5),
    ns=st.integers(1, 40),
)
def test_ball_query_matches_brute_force(seed, b, m, n, radius, ns):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, size=(b, m, 3))
    p = rng.uniform(-1, 1, size=(b, n, 3))
    got = ball_query(torch.from_numpy(c), torch.from_numpy(p), radius, ns)
    assert got.shape == (b, m, ns) and got.dtype == torch.long
    for i in range(b):
        np.testing.assert_array_equal(got[i].numpy(), brute_ball(c[i], p[i], radius, ns))


def test_ball_query_no_hit_is_zero():
    c = torch.tensor([[[10.0, 0, 0], [0.0, 0, 0]]])
    p = torch.tensor([[[0.5, 0, 0], [0.0, 0, 0], [0.05, 0, 0]]])
    got = ball_query(c, p, 0.1, 4)
    assert got[0, 0].tolist() == [0, 0, 0, 0]
    assert got[0, 1].tolist() == [1, 2, 1, 1]


def test_three_nn_interpolate_values_and_grad():
    g = torch.Generator().manual_seed(0)
    known = torch.rand(2, 10, 3, generator=g, dtype=torch.float64)
    unknown = torch.rand(2, 33, 3, generator=g, dtype=torch.float64)
    feats = torch.rand(2, 4, 10, generator=g, dtype=torch.float64, requires_grad=True)
    out = three_nn_interpolate(unknown, known, feats)
    assert out.shape == (2, 4, 33)
    for b in range(2):
        d = np.sqrt(brute_d2(unknown[b].numpy(), known[b].numpy()))
        nn = np.argsort(d, 1, kind="stable")[:, :3]  # ties in a fixed order on every SIMD kernel
        w = 1.0 / (np.take_along_axis(d, nn, 1) + 1e-8)
        w /= w.sum(1, keepdims=True)
        f = feats[b].detach().numpy()
        ref = (f[:, nn] * w[None]).sum(-1)
        np.testing.assert_allclose(out[b].detach().numpy(), ref, rtol=1e-12)
    # A query on a known point copies that point's feature (weight ~1).
    same = three_nn_interpolate(known[:, :3], known, feats)
    torch.testing.assert_close(same, feats[:, :, :3], atol=1e-7, rtol=0)
    out.sum().backward()
    assert feats.grad is not None and feats.grad.shape == feats.shape
    with pytest.raises(ValueError):
        three_nn_interpolate(unknown, known[:, :2], feats[..., :2])


def brute_radius(q, s, ql, sl, r, k):
    out = np.full((q.shape[0], k), s.shape[0], dtype=np.int64)
    qo = so = 0
    for nq, ns in zip(ql, sl):
        for j in range(nq):
            d2 = ((s[so : so + ns] - q[qo + j]) ** 2).sum(-1)
            cand = [i for i in np.argsort(d2, kind="stable") if d2[i] < r * r][:k]
            out[qo + j, : len(cand)] = np.asarray(cand, dtype=np.int64) + so
        qo += nq
        so += ns
    return out


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    ql=st.lists(st.integers(0, 20), min_size=1, max_size=4),
    sfac=st.floats(0.3, 3.0),
    r=st.floats(0.1, 1.0),
    k=st.integers(1, 30),
)
def test_radius_neighbors_matches_brute_force(seed, ql, sfac, r, k):
    rng = np.random.default_rng(seed)
    sl = [max(0, int(n * sfac)) for n in ql]
    q = rng.uniform(-1, 1, size=(sum(ql), 3))
    s = rng.uniform(-1, 1, size=(sum(sl), 3))
    got = radius_neighbors(
        torch.from_numpy(q), torch.from_numpy(s), torch.tensor(ql), torch.tensor(sl), r, k
    )
    assert got.shape == (sum(ql), k)
    np.testing.assert_array_equal(got.numpy(), brute_radius(q, s, ql, sl, r, k))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("jitter", [0.0, 0.01])
def test_radius_neighbors_dense_ties_match_stable_brute_force(jitter, dtype):
    # Lattice points (exact float32 distances, many equal ones at the k-th neighbour) in dense
    # clouds, so the shrunk first pass runs, beside a sparse cloud that skips it.
    g = torch.Generator().manual_seed(0)
    lattice = torch.stack(torch.meshgrid(torch.arange(12.0), torch.arange(12.0), torch.arange(3.0),
                                         indexing="ij"), -1).reshape(-1, 3)
    dense = lattice[torch.randperm(lattice.shape[0], generator=g)]
    dense = dense + jitter * torch.randn(dense.shape, generator=g)
    sparse = lattice[::9] * 3.0
    pts = torch.cat([dense, sparse, dense[:200] + 0.5]).to(dtype)
    lengths = [dense.shape[0], sparse.shape[0], 200]
    got = radius_neighbors(pts, pts, torch.tensor(lengths), torch.tensor(lengths), 2.5, 8)
    np.testing.assert_array_equal(got.numpy(), brute_radius(pts.numpy(), pts.numpy(), lengths, lengths, 2.5, 8))
    # supports of another size than the queries (a pooling search)
    sub = torch.cat([dense[::3], sparse[:0], dense[:200][::3] + 0.5]).to(dtype)
    sub_lengths = [dense[::3].shape[0], 0, dense[:200][::3].shape[0]]
    got = radius_neighbors(sub, pts, torch.tensor(sub_lengths), torch.tensor(lengths), 2.0, 12)
    np.testing.assert_array_equal(got.numpy(), brute_radius(sub.numpy(), pts.numpy(), sub_lengths, lengths, 2.0, 12))


def test_radius_neighbors_per_cloud_and_trim():
    # Two clouds at the same place: queries must not see the other cloud's supports.
    pts = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.0, 0, 0], [0.2, 0, 0]])
    idx = radius_neighbors(pts, pts, torch.tensor([2, 2]), torch.tensor([2, 2]), 0.15, 5)
    assert idx.tolist() == [[0, 1, 4, 4, 4], [1, 0, 4, 4, 4], [2, 4, 4, 4, 4], [3, 4, 4, 4, 4]]
    trimmed = radius_neighbors(pts, pts, torch.tensor([2, 2]), torch.tensor([2, 2]), 0.15, 5, trim=True)
    assert trimmed.tolist() == [row[:2] for row in idx.tolist()]
    with pytest.raises(ValueError):
        radius_neighbors(pts, pts, torch.tensor([2, 1]), torch.tensor([2, 2]), 0.15, 5)
    with pytest.raises(ValueError):
        radius_neighbors(pts, pts, torch.tensor([4]), torch.tensor([2, 2]), 0.15, 5)
