"""Deformation network and its PointNet++ MSG encoder: shapes, gradients, invariances, overfit."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from drpose.geometry import chamfer_distance
from drpose.models import (
    DeformationConfig,
    DeformationNet,
    DeformationOutput,
    PointNet2Config,
    PointNet2MSG,
    deformation_loss,
    resample_points,
    shuffled_resample_indices,
)
from drpose.models.pointnet2 import sample_farthest
from drpose.utils.config import ConfigError
from netchecks import assert_gradients_reach, overfit
from pointsets import box_surface


pytestmark = pytest.mark.usefixtures("one_thread")




def sphere(n: int, r: float, g: torch.Generator) -> torch.Tensor:
    p = torch.randn(n, 3, generator=g)
    return p / p.norm(dim=1, keepdim=True) * r


def tiny_encoder(**kw) -> PointNet2Config:
    return PointNet2Config.preset("small", **kw)


# ----------------------------------------------------------------------------- configs


def test_presets_and_strictness():
    paper = DeformationConfig.preset("paper")
    assert paper == DeformationConfig()
    assert paper.feature_dim == 2176
    assert paper.instance_encoder.sa_npoints == (512, 256, 128, 64)
    assert paper.instance_encoder.sa_radii[0] == (0.01, 0.02) and paper.instance_encoder.sa_radii[-1][-1] == 0.16
    assert paper.instance_encoder.out_channels == 64 and paper.attention_heads == 4
    small = DeformationConfig.preset("small", num_categories=3, prior_encoder={"norm": "batch"},
                                     instance_encoder={"norm": "batch"})
    assert small.num_categories == 3 and small.prior_encoder.norm == "batch"
    assert small.prior_encoder.sa_npoints == (128, 64, 32, 16)  # nested override merged, not replaced
    # 4x fewer centres than the paper's, twice its radii (docs/networks.md)
    assert small.prior_encoder.sa_radii == tuple(tuple(2 * r for r in lv) for lv in paper.prior_encoder.sa_radii)
    with pytest.raises(ConfigError, match="unknown key"):
        DeformationConfig.preset("small", hidden=3)
    with pytest.raises(ConfigError, match="unknown preset"):
        DeformationConfig.preset("huge")
    with pytest.raises(ConfigError, match="sa_radii"):
        PointNet2Config.preset("small", sa_radii=((0.1,),))


# ----------------------------------------------------------------------------- PointNet++


def test_pointnet2_shapes_for_odd_sizes():
    enc = PointNet2MSG(tiny_encoder())
    for n in (3, 33, 200):
        out = enc(torch.randn(2, n, 3) * 0.1)
        assert out.shape == (2, 32, n)
        assert torch.isfinite(out).all()
    with pytest.raises(ValueError, match="at least 3 points"):
        enc(torch.randn(1, 2, 3))
    with pytest.raises(ValueError, match="NaN"):
        enc(torch.full((1, 10, 3), float("nan")))


@pytest.mark.parametrize("norm", ["group", "batch"])
def test_pointnet2_permutation_equivariant(norm):
    """Per-point features follow a permutation of the input when no neighbourhood is truncated.

    (With truncating balls the first ``nsample`` hits in index order are kept, as in the
    reference, so the selected neighbours -- hence the features -- depend on the order.)
    """
    g = torch.Generator().manual_seed(1)
    n = 40
    cfg = PointNet2Config(
        sa_npoints=(16, 8), sa_radii=((10.0, 5.0), (10.0,)), sa_nsamples=((n, n), (16,)),
        sa_mlps=(((8, 16), (8, 8)), ((32,),)), fp_mlps=((16,), (32,)), norm=norm,
    )
    enc = PointNet2MSG(cfg).eval()
    x = torch.randn(2, n, 3, generator=g) * 0.1
    perm = torch.randperm(n, generator=g)
    with torch.no_grad():
        a = enc(x)
        b = enc(x[:, perm])
    torch.testing.assert_close(b, a[:, :, perm], atol=1e-5, rtol=1e-4)


def test_fps_start_rules():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(3, 50, 3, generator=g)
    perm = torch.randperm(50, generator=g)
    a = sample_farthest(x, 10, start="farthest")
    b = sample_farthest(x[:, perm], 10, start="farthest")
    # Same centres (as coordinates) whatever the order of the input.
    torch.testing.assert_close(
        torch.gather(x, 1, a[..., None].expand(-1, -1, 3)),
        torch.gather(x[:, perm], 1, b[..., None].expand(-1, -1, 3)),
    )
    far = (x - x.mean(1, keepdim=True)).norm(dim=-1).argmax(1)
    assert torch.equal(a[:, 0], far)
    first = sample_farthest(x, 10, start="first")
    assert (first[:, 0] == 0).all() and first.unique(dim=1).shape[1] == 10
    assert sample_farthest(x, 80).shape == (3, 50)  # clamped to N


# ----------------------------------------------------------------------------- network


def small_net(**kw) -> DeformationNet:
    torch.manual_seed(0)
    return DeformationNet(DeformationConfig.preset("small", **kw))


def test_output_shapes_odd_sizes_single_instance():
    net = small_net()
    prior = torch.randn(1024, 3) * 0.2
    for n, b in ((33, 1), (1152, 1), (257, 2)):
        pts = torch.randn(b, n, 3) * 0.1 + torch.tensor([0.0, 0.0, 0.7])
        out = net(pts, prior, torch.full((b,), 5))
        assert isinstance(out, DeformationOutput)
        assert out.deltas.shape == out.deformed.shape == (b, 1024, 3)
        torch.testing.assert_close(out.deformed, prior.expand(b, -1, -1) + out.deltas)
    out = net(torch.randn(1, 64, 3), torch.randn(1, 37, 3), torch.tensor([0]))  # any Np
    assert out.deltas.shape == (1, 37, 3)


def test_bad_inputs_raise():
    net = small_net()
    pts, prior = torch.randn(2, 40, 3), torch.randn(2, 50, 3)
    with pytest.raises(ValueError, match="out of range"):
        net(pts, prior, torch.tensor([0, 6]))
    with pytest.raises(ValueError, match="category is required"):
        net(pts, prior)
    with pytest.raises(ValueError, match="batch"):
        net(pts, torch.randn(3, 50, 3), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        net(torch.randn(2, 40, 2), prior, torch.tensor([0, 1]))
    single = small_net(num_categories=1)
    assert single(pts, prior).deltas.shape == (2, 50, 3)


def test_initial_deformation_is_small():
    out = small_net()(torch.randn(2, 64, 3) * 0.1, torch.randn(2, 128, 3) * 0.2, torch.tensor([1, 2]))
    assert out.deltas.abs().max() < 1e-2


def test_groupnorm_train_equals_eval_and_batch_independent():
    net = small_net()
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(3, 80, 3, generator=g) * 0.1
    prior = torch.randn(3, 128, 3, generator=g) * 0.2
    cat = torch.tensor([0, 3, 5])
    with torch.no_grad():
        train_out = net.train()(pts, prior, cat).deltas
        eval_out = net.eval()(pts, prior, cat).deltas
        single = net(pts[1:2], prior[1:2], cat[1:2]).deltas
    torch.testing.assert_close(train_out, eval_out)
    torch.testing.assert_close(single[0], eval_out[1], atol=1e-6, rtol=1e-5)


def test_translation_invariant():
    net = small_net().eval()
    g = torch.Generator().manual_seed(4)
    pts = torch.randn(2, 100, 3, generator=g) * 0.1
    prior = torch.randn(2, 128, 3, generator=g) * 0.2
    cat = torch.tensor([1, 4])
    with torch.no_grad():
        a = net(pts, prior, cat).deltas
        b = net(pts + torch.tensor([0.3, -0.2, 1.1]), prior, cat).deltas
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_batchnorm_variant_eval_mode_batch_of_one():
    enc = {"norm": "batch"}
    net = small_net(instance_encoder=enc, prior_encoder=enc)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    pts, prior = torch.randn(2, 60, 3) * 0.1, torch.randn(2, 90, 3) * 0.2
    net.train()(pts, prior, torch.tensor([0, 1]))  # updates running statistics
    net.eval()
    with torch.no_grad():
        both = net(pts, prior, torch.tensor([0, 1])).deltas
        one = net(pts[:1], prior[:1], torch.tensor([0])).deltas
    torch.testing.assert_close(one[0], both[0], atol=1e-6, rtol=1e-5)


def test_gradients_reach_every_parameter():
    net = small_net(num_categories=2)
    g = torch.Generator().manual_seed(5)
    pts = torch.randn(2, 70, 3, generator=g) * 0.1
    prior = sphere(96, 0.3, g).expand(2, -1, -1)
    gt = torch.stack([box_surface(80, [0.3, 0.8, 0.3], g), box_surface(80, [0.7, 0.3, 0.6], g)])
    loss = deformation_loss(net(pts, prior, torch.tensor([0, 1])), gt)["loss"]
    loss.backward()
    assert_gradients_reach(net)


def test_loss_definition():
    g = torch.Generator().manual_seed(6)
    prior = torch.randn(2, 50, 3, generator=g)
    deltas = torch.randn(2, 50, 3, generator=g) * 0.1
    gt = torch.randn(2, 60, 3, generator=g)
    out = DeformationOutput(deltas, prior + deltas)
    terms = deformation_loss(out, gt)
    d = torch.cdist(prior + deltas, gt).square()
    cd = (d.min(2).values.mean(1) + d.min(1).values.mean(1)).mean()
    torch.testing.assert_close(terms["chamfer"], cd)
    torch.testing.assert_close(terms["delta"], deltas.norm(dim=-1).mean())
    torch.testing.assert_close(terms["loss"], 5.0 * cd + 0.01 * deltas.norm(dim=-1).mean())
    custom = deformation_loss(out, gt, chamfer_weight=1.0, delta_weight=0.0)["loss"]
    torch.testing.assert_close(custom, cd)


def test_overfits_one_batch():
    g = torch.Generator().manual_seed(0)
    gt = torch.stack([box_surface(64, [0.3, 0.8, 0.3], g), box_surface(64, [0.7, 0.25, 0.6], g)])
    prior = torch.stack([sphere(128, 0.3, g), sphere(128, 0.3, g)])
    pts = gt * 0.2 + torch.tensor([0.05, 0.0, 0.8])  # metric camera-frame observation
    # The prior here has only 128 points (spacing ~0.09), so its encoder gets radii 4x the
    # metric defaults to see more than the centre itself; the rest is the small preset.
    radii = tuple(tuple(4 * r for r in level) for level in PointNet2Config().sa_radii)
    net = small_net(num_categories=2, prior_encoder={"sa_radii": radii})
    cat = torch.tensor([0, 1])
    first, last = overfit(lambda: deformation_loss(net(pts, prior, cat), gt)["loss"], net.parameters(), lr=3e-3)
    assert last < 0.1 * first, (first, last)
    with torch.no_grad():
        deformed = net(pts, prior, cat).deformed
    assert chamfer_distance(deformed, gt) < 0.2 * chamfer_distance(prior, gt)


def test_paper_preset_forward():
    torch.manual_seed(0)
    net = DeformationNet(DeformationConfig.preset("paper")).eval()
    assert sum(p.numel() for p in net.parameters()) > 5_000_000
    with torch.no_grad():
        out = net(torch.randn(1, 256, 3) * 0.1, torch.randn(1, 1024, 3) * 0.2, torch.tensor([3]))
    assert out.deltas.shape == (1, 1024, 3) and torch.isfinite(out.deformed).all()


# ----------------------------------------------------------------------------- resampling


def test_resample_points():
    pts = torch.arange(30, dtype=torch.float32).view(10, 3)
    sub = resample_points(pts, 6, torch.Generator().manual_seed(0))
    assert sub.shape == (6, 3)
    rows = (sub[:, 0] / 3).long()
    assert rows.unique().numel() == 6  # without replacement
    torch.testing.assert_close(sub, pts[rows])
    again = resample_points(pts, 6, torch.Generator().manual_seed(0))
    assert torch.equal(sub, again)
    padded = resample_points(pts[:4], 10, torch.Generator())
    assert torch.equal(padded, pts[torch.tensor([0, 1, 2, 3, 0, 1, 2, 3, 0, 1])])  # numpy 'wrap'
    np_idx = shuffled_resample_indices(10, 10, np.random.default_rng(0))
    assert sorted(np_idx.tolist()) == list(range(10))
    with pytest.raises(ValueError, match="at least 1"):
        resample_points(pts[:0], 4, torch.Generator())
    with pytest.raises(TypeError, match="generator"):
        shuffled_resample_indices(10, 3, 42)


# ----------------------------------------------------------------------------- deformation basis


def test_basis_needs_the_prior_point_count():
    with pytest.raises(ValueError, match="prior_points"):
        DeformationConfig.preset("small", basis_rank=4)
    assert DeformationConfig.preset("small").basis_rank == 0  # SGPA's head alone unless asked


def test_basis_starts_near_zero_and_checks_the_prior():
    net = small_net(num_categories=2, basis_rank=4, prior_points=128)
    assert net.basis.shape == (2, 4, 128, 3)
    out = net(torch.randn(2, 64, 3) * 0.1, torch.randn(2, 128, 3) * 0.2, torch.tensor([1, 0]))
    assert out.deltas.shape == (2, 128, 3) and out.deltas.abs().max() < 1e-2
    with pytest.raises(ValueError, match="128"):
        net(torch.randn(2, 64, 3) * 0.1, torch.randn(2, 96, 3) * 0.2, torch.tensor([1, 0]))


def test_low_rank_field_is_the_mix_of_the_fields():
    from drpose.models.deformation import low_rank_field

    g = torch.Generator().manual_seed(3)
    basis, coef = torch.randn(2, 3, 5, 3, generator=g), torch.randn(2, 3, generator=g)
    want = torch.stack([sum(coef[b, k] * basis[b, k] for k in range(3)) for b in range(2)])
    torch.testing.assert_close(low_rank_field(basis, coef), want)


def test_basis_gets_gradients_and_follows_the_category():
    net = small_net(num_categories=2, basis_rank=3, prior_points=96)
    g = torch.Generator().manual_seed(5)
    pts = torch.randn(1, 70, 3, generator=g) * 0.1
    prior = sphere(96, 0.3, g)[None]
    gt = box_surface(80, [0.3, 0.8, 0.3], g)[None]
    deformation_loss(net(pts, prior, torch.tensor([1])), gt)["loss"].backward()
    assert net.basis.grad[1].abs().sum() > 0 and net.basis.grad[0].abs().sum() == 0  # only category 1's fields
    assert all(p.grad is not None for p in net.coefficients.parameters())


def test_basis_overfits_one_batch_by_its_fields():
    g = torch.Generator().manual_seed(0)
    gt = torch.stack([box_surface(64, [0.3, 0.8, 0.3], g), box_surface(64, [0.7, 0.25, 0.6], g)])
    prior = torch.stack([sphere(128, 0.3, g), sphere(128, 0.3, g)])
    pts = gt * 0.2 + torch.tensor([0.05, 0.0, 0.8])
    net = small_net(num_categories=1, basis_rank=4, prior_points=128)
    for p in net.head.parameters():  # the fields alone: SGPA's head kept at its initial ~0
        p.requires_grad_(False)
    cat = torch.tensor([0, 0])
    first, last = overfit(lambda: deformation_loss(net(pts, prior, cat), gt)["loss"],
                          [p for p in net.parameters() if p.requires_grad], lr=3e-3)
    assert last < 0.3 * first, (first, last)
