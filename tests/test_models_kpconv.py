"""KPConv kernel, layer, blocks, KPFCN encoder and the multi-scale neighbourhoods."""

from __future__ import annotations

import math

import pytest
import torch

from drpose.geometry import grid_subsample, radius_neighbors
from drpose.models.kpconv import (KPFCN, InfluenceCache, KPConv, ResnetBottleneckBlock, instance_norm, kernel_influence,
                                  kernel_points)
from drpose.models.neighborhood import (
    Pyramid,
    build_pyramid,
    carry_to_layer,
    compact_pyramid,
    concat_pyramids,
    layer_grids,
    layer_radii,
    nearest_raw_index,
)


def _cloud(n: int, seed: int, scale: float = 1.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g) - 0.5) * scale


def _pyramid(points, lengths, num_layers=3, base_radius=0.05, base_grid=0.04, h=16, upsample_from=1):
    return build_pyramid(
        points,
        lengths,
        radii=layer_radii(base_radius, num_layers),
        grids=layer_grids(base_grid, num_layers),
        max_neighbors=h,
        upsample_from=upsample_from,
    )


# ---------------------------------------------------------------- kernel points


def test_kernel_points_centre_shell_and_spread():
    kp = kernel_points(15)
    assert kp.shape == (15, 3) and kp.dtype == torch.float64
    assert torch.equal(kp[0], torch.zeros(3, dtype=torch.float64))
    # float64 points rescaled to radius 0.66: the norm's error is ~1e-16
    assert torch.allclose(kp[1:].norm(dim=1), torch.full((14,), 0.66, dtype=torch.float64), atol=1e-9)
    # Spread: 14 points on the unit sphere reach the Thomson-problem energy 69.3064.
    u = kp[1:] / 0.66
    d = torch.cdist(u, u) + torch.eye(14, dtype=torch.float64) * 1e9
    assert (1.0 / d).sum() / 2 == pytest.approx(69.3064, abs=1e-3)
    assert d.min() > 0.85  # no two shell points close together
    assert u.mean(0).norm() < 1e-6  # balanced
    assert torch.equal(kernel_points(15), kp)  # deterministic


def test_kernel_points_bad_input():
    with pytest.raises(ValueError, match="num_points"):
        kernel_points(0)
    with pytest.raises(ValueError, match="shell_radius"):
        kernel_points(15, shell_radius=1.5)


# ---------------------------------------------------------------- instance norm


def test_instance_norm_per_cloud_and_stacked():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 4, generator=g) * 3 + 2
    lengths = torch.tensor([20, 30])
    clouds = torch.repeat_interleave(torch.arange(2), lengths)
    y = instance_norm(x, lengths, "cloud")
    for c in range(2):
        yc = y[clouds == c]
        assert torch.allclose(yc.mean(0), torch.zeros(4), atol=1e-5)
        assert torch.allclose(yc.var(0, unbiased=False), torch.ones(4), atol=1e-3)
    # A cloud's result does not depend on the other cloud, nor on how its lengths are given.
    assert torch.allclose(y[:20], instance_norm(x[:20], [20], "cloud"), atol=1e-6)
    assert torch.equal(instance_norm(x, [20, 0, 30], "cloud"), y)  # an empty cloud is allowed
    ref = torch.nn.functional.instance_norm(x.T[None]).squeeze(0).T
    assert torch.allclose(instance_norm(x, lengths, "stacked"), ref, atol=1e-5)
    # the reference layer per cloud (torch's InstanceNorm1d), gradients included
    xr = x.clone().requires_grad_(True)
    xs = x.clone().requires_grad_(True)
    (instance_norm(xr, lengths, "cloud") * torch.arange(4.0)).sum().backward()
    per = [torch.nn.functional.instance_norm(s.T[None]).squeeze(0).T for s in xs.split([20, 30])]
    (torch.cat(per) * torch.arange(4.0)).sum().backward()
    assert torch.allclose(xr.grad, xs.grad, atol=1e-5)
    with pytest.raises(ValueError, match="norm mode"):
        instance_norm(x, lengths, "batch")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sum"):
        instance_norm(x, [20, 20], "cloud")


# ---------------------------------------------------------------- KPConv layer


def _naive_kpconv(conv: KPConv, q, s, nb, x):
    """Per-query loop of the KPConv formula."""
    out = torch.zeros(q.shape[0], conv.out_dim, dtype=torch.float64)
    kp, w = conv.kernel_points.double(), conv.weights.double()
    for i in range(q.shape[0]):
        real = [j for j in nb[i].tolist() if j < s.shape[0]]
        acc = torch.zeros(conv.out_dim, dtype=torch.float64)
        for j in real:
            rel = (s[j] - q[i]).double()
            infl = (1 - (rel - kp).norm(dim=1) / conv.extent).clamp(min=0)  # (K,)
            acc += torch.einsum("k,c,kco->o", infl, x[j].double(), w)
        out[i] = acc / max(len(real), 1)
    return out


def test_kpconv_matches_formula_and_handles_shadow():
    torch.manual_seed(0)
    s = _cloud(80, 1, 0.3)
    q = torch.cat([s[:10], torch.tensor([[5.0, 5.0, 5.0]])])  # last query has no neighbour
    nb = radius_neighbors(q, s, torch.tensor([11]), torch.tensor([80]), 0.1, 12)
    assert (nb[-1] == 80).all()
    conv = KPConv(4, 6, 0.1)
    x = torch.randn(80, 4)
    y = conv(q, s, nb, x)
    assert y.shape == (11, 6)
    assert torch.allclose(y.double(), _naive_kpconv(conv, q, s, nb, x), atol=1e-5)
    assert torch.equal(y[-1], torch.zeros(6))
    with pytest.raises(ValueError, match="x must be"):
        conv(q, s, nb, torch.randn(79, 4))


def test_influence_cache_shares_one_layer_and_checks_the_kernel():
    torch.manual_seed(0)
    s = _cloud(90, 5, 0.3)
    n = torch.tensor([90])
    nb = radius_neighbors(s, s, n, n, 0.1, 12)
    a, b = KPConv(4, 6, 0.1), KPConv(4, 6, 0.1)
    x = torch.randn(90, 4)
    cache = InfluenceCache()
    ya, yb = a(s, s, nb, x, cache), b(s, s, nb, x, cache)
    assert torch.equal(ya, a(s, s, nb, x)) and torch.equal(yb, b(s, s, nb, x))
    assert len(cache._entries) == 1  # the second convolution reused the first one's influences
    with torch.no_grad():
        b.kernel_points.mul_(0.5)  # a checkpoint whose blocks carry another kernel
    assert torch.equal(b(s, s, nb, x, cache), b(s, s, nb, x)) and len(cache._entries) == 2
    infl, count = kernel_influence(s, s, nb, a.kernel_points, a.extent)
    assert infl.shape == (90, 15, 12) and count.shape == (90, 1) and bool((infl >= 0).all())
    assert torch.equal(count[:, 0], (nb < 90).sum(1).clamp(min=1))


def test_cloud_norm_gradient_closed_form():
    x = torch.randn(45, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: instance_norm(t, [10, 0, 20, 15], "cloud"), (x,))


def test_kpconv_permutation_and_translation():
    torch.manual_seed(0)
    p = _cloud(120, 2, 0.4)
    x = torch.randn(120, 3)
    conv = KPConv(3, 5, 0.08)
    n = torch.tensor([120])

    def run(pts, feats):
        return conv(pts, pts, radius_neighbors(pts, pts, n, n, 0.08, 20), feats)

    y = run(p, x)
    perm = torch.randperm(120, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(run(p[perm], x[perm]), y[perm], atol=1e-5)
    shift = torch.tensor([1.25, -3.5, 0.75])
    assert torch.allclose(run(p + shift, x), y, atol=1e-4)


def test_strided_block_translation_invariant():
    torch.manual_seed(0)
    p = _cloud(300, 4)
    lengths = torch.tensor([300])
    block = ResnetBottleneckBlock(8, 16, 0, 0.05, strided=True, slope=0.1, norm="cloud")
    x = torch.randn(300, 8)
    shift = torch.tensor([0.04 * 7, -0.04 * 3, 0.04 * 11])  # whole voxels: same partition
    a = block(x, _pyramid(p, lengths))
    b = block(x, _pyramid(p + shift, lengths))
    assert a.shape == b.shape
    assert torch.allclose(a, b, atol=1e-4)


# ---------------------------------------------------------------- pyramid


def test_pyramid_layers_and_indices():
    pts = torch.cat([_cloud(200, 5), _cloud(150, 6, 0.5)])
    lengths = torch.tensor([200, 150])
    pyr = _pyramid(pts, lengths)
    assert pyr.num_layers == 3 and pyr.num_clouds == 2
    for L in range(3):
        n = pyr.points[L].shape[0]
        assert int(pyr.lengths[L].sum()) == n
        assert pyr.neighbors[L].shape == (n, 16)
        # Neighbours stay inside the query's cloud; shadow = n.
        nb = pyr.neighbors[L]
        real = nb < n
        assert (pyr.clouds[L][nb.clamp(max=n - 1)][real] == pyr.clouds[L][:, None].expand_as(nb)[real]).all()
        assert (nb[:, 0] == torch.arange(n)).all()  # self is nearest
    for L in range(2):
        sub, sub_len = grid_subsample(pyr.points[L], pyr.lengths[L], pyr.grids[L])
        assert torch.equal(sub, pyr.points[L + 1]) and torch.equal(sub_len, pyr.lengths[L + 1])
        assert (pyr.pools[L][:, 0] < pyr.points[L].shape[0]).all()  # never empty
    assert pyr.upsamples[0] is None and pyr.upsamples[1].shape == (pyr.points[1].shape[0], 1)
    assert (pyr.upsamples[1] < pyr.points[2].shape[0]).all()
    raw = nearest_raw_index(pyr, 2)
    d = (pyr.points[0][raw] - pyr.points[2]).norm(dim=1)
    assert (d < pyr.radii[0] + pyr.radii[1]).all()


def _assert_same_pyramid(a: Pyramid, b: Pyramid) -> None:
    for name in ("points", "lengths", "clouds", "neighbors", "pools", "upsamples"):
        for L, (x, y) in enumerate(zip(getattr(a, name), getattr(b, name), strict=True)):
            assert (x is None) == (y is None), (name, L)
            if x is not None:
                assert x.dtype == y.dtype and torch.equal(x, y), (name, L)


def test_concat_pyramids_equals_the_stacked_build():
    # clouds of other sizes, scales and offsets: dense ones (the shrunk first search pass) and sparse ones
    clouds = [_cloud(900, 11, 0.3), _cloud(60, 12), _cloud(400, 13, 0.8) + 5.0, _cloud(700, 14, 0.2) - 3.0]
    lengths = [c.shape[0] for c in clouds]
    stacked = _pyramid(torch.cat(clouds), torch.tensor(lengths))
    alone = [_pyramid(c, torch.tensor([c.shape[0]])) for c in clouds]
    _assert_same_pyramid(concat_pyramids(alone), stacked)
    # parts of several clouds, kept compact (int16 indices): the same, indices back to int64
    parts = [compact_pyramid(_pyramid(torch.cat(clouds[:2]), torch.tensor(lengths[:2]))),
             compact_pyramid(alone[2]), alone[3]]
    assert parts[0].neighbors[0].dtype == torch.int16
    _assert_same_pyramid(concat_pyramids(parts), stacked)
    _assert_same_pyramid(concat_pyramids([alone[1]]), alone[1])
    with pytest.raises(ValueError, match="at least one"):
        concat_pyramids([])
    with pytest.raises(ValueError, match="pyramid 1 has other"):
        concat_pyramids([alone[0], _pyramid(clouds[1], torch.tensor([60]), upsample_from=0)])
    with pytest.raises(ValueError, match="pyramid 1 has other"):
        concat_pyramids([alone[0], _pyramid(clouds[1], torch.tensor([60]), base_radius=0.06)])


def test_pyramid_rejects_bad_input():
    pts = _cloud(50, 7)
    with pytest.raises(ValueError, match="sqrt"):
        build_pyramid(pts, torch.tensor([50]), radii=[0.01, 0.02], grids=[0.04], max_neighbors=8)
    with pytest.raises(ValueError, match="at least one point"):
        build_pyramid(pts, torch.tensor([50, 0]), radii=[0.05, 0.1], grids=[0.04], max_neighbors=8)
    with pytest.raises(ValueError, match="lengths"):
        build_pyramid(pts, torch.tensor([40]), radii=[0.05, 0.1], grids=[0.04], max_neighbors=8)


def _hand_barycentres(points, values, voxel):
    """Voxel means of (points, values) for one cloud, keyed by the voxel."""
    origin = torch.floor(points.min(0).values / voxel) * voxel
    keys = torch.floor((points - origin) / voxel).long()
    groups: dict[tuple, list[int]] = {}
    for i, k in enumerate(map(tuple, keys.tolist())):
        groups.setdefault(k, []).append(i)
    return {k: (points[i].mean(0), values[i].mean(0)) for k, i in groups.items()}


def test_carry_to_layer_equals_nested_barycentres():
    pts = torch.cat([_cloud(300, 8), _cloud(120, 9, 0.6)])
    vals = torch.randn(420, 5, generator=torch.Generator().manual_seed(1))
    lengths = torch.tensor([300, 120])
    pyr = _pyramid(pts, lengths)
    assert torch.equal(carry_to_layer(pyr, vals, 0), vals)
    got1, got2 = carry_to_layer(pyr, vals, 1), carry_to_layer(pyr, vals, 2)
    assert got1.shape == (pyr.points[1].shape[0], 5)
    # By hand, cloud by cloud: layer 1 = voxel means, layer 2 = voxel means of layer 1.
    off0, off1 = 0, 0
    for c, n0 in enumerate(lengths.tolist()):
        n1 = int(pyr.lengths[1][c])
        h1 = _hand_barycentres(pts[off0 : off0 + n0], vals[off0 : off0 + n0], 0.04)
        assert len(h1) == n1
        bp = torch.stack([p for p, _ in h1.values()])
        bv = torch.stack([v for _, v in h1.values()])
        # Match hand voxels to the pyramid's layer-1 points by position.
        match = torch.cdist(pyr.points[1][off1 : off1 + n1], bp).argmin(1)
        assert torch.allclose(pyr.points[1][off1 : off1 + n1], bp[match], atol=1e-6)
        assert torch.allclose(got1[off1 : off1 + n1], bv[match], atol=1e-5)
        off0, off1 = off0 + n0, off1 + n1
    h2 = _hand_barycentres(pyr.points[1][: int(pyr.lengths[1][0])], got1[: int(pyr.lengths[1][0])], 0.08)
    n2 = int(pyr.lengths[2][0])
    bp = torch.stack([p for p, _ in h2.values()])
    bv = torch.stack([v for _, v in h2.values()])
    match = torch.cdist(pyr.points[2][:n2], bp).argmin(1)
    assert torch.allclose(got2[:n2], bv[match], atol=1e-5)
    with pytest.raises(ValueError, match="values"):
        carry_to_layer(pyr, vals[:10], 1)


# ---------------------------------------------------------------- KPFCN


def _encoder(norm="cloud"):
    torch.manual_seed(0)
    return KPFCN(first_dim=16, out_dim=24, radii=layer_radii(0.05, 3), coarse_layer=1, norm=norm)


def test_kpfcn_shapes_and_permutation_invariance():
    net = _encoder()
    pts = torch.cat([_cloud(250, 10), _cloud(180, 11, 0.8)])
    lengths = torch.tensor([250, 180])
    pyr = _pyramid(pts, lengths)
    y = net(torch.ones(430, 1), pyr)
    assert y.shape == (pyr.points[1].shape[0], 24)
    assert torch.isfinite(y).all()
    # Permuting the points inside each cloud leaves the coarse points (voxel-ordered) and
    # their features unchanged.
    g = torch.Generator().manual_seed(4)
    perm = torch.cat([torch.randperm(250, generator=g), 250 + torch.randperm(180, generator=g)])
    pyr_p = _pyramid(pts[perm], lengths)
    assert torch.allclose(pyr_p.points[1], pyr.points[1], atol=1e-6)
    assert torch.allclose(net(torch.ones(430, 1), pyr_p), y, atol=1e-4)


def test_kpfcn_per_cloud_norm_is_batch_independent():
    a, b = _cloud(200, 12), _cloud(220, 13, 0.7)
    for norm, same in (("cloud", True), ("stacked", False)):
        net = _encoder(norm)
        both = net(torch.ones(420, 1), _pyramid(torch.cat([a, b]), torch.tensor([200, 220])))
        alone = net(torch.ones(200, 1), _pyramid(a, torch.tensor([200])))
        assert torch.allclose(both[: alone.shape[0]], alone, atol=1e-4) == same


def test_kpfcn_rejects_bad_config():
    with pytest.raises(ValueError, match="coarse_layer"):
        KPFCN(first_dim=16, out_dim=8, radii=[0.05, 0.1], coarse_layer=2)
    with pytest.raises(ValueError, match="multiple of 8"):
        KPFCN(first_dim=12, out_dim=8, radii=[0.05, 0.1], coarse_layer=1)
    assert math.isclose(layer_radii(0.0125, 4)[-1], 0.1) and layer_grids(0.01, 4) == [0.01, 0.02, 0.04]
