"""Shape-prior autoencoder: shapes, category prior, gradients, overfit."""
from __future__ import annotations

import pytest
import torch

from drpose.models import PriorOutput, ShapePriorAE, ShapePriorConfig, category_prior, prior_loss
from drpose.utils.config import ConfigError
from netchecks import overfit
from pointsets import box_surface


pytestmark = pytest.mark.usefixtures("one_thread")




def small_ae(**kw) -> ShapePriorAE:
    torch.manual_seed(0)
    return ShapePriorAE(ShapePriorConfig.preset("small", **kw))


def test_presets():
    paper = ShapePriorConfig.preset("paper")
    assert paper.latent_dim == 512 and paper.num_points == 1024
    small = ShapePriorConfig.preset("small")
    assert small.latent_dim == 128 and small.num_points == 1024
    with pytest.raises(ConfigError, match="unknown key"):
        ShapePriorConfig.preset("small", latent=3)
    with pytest.raises(ConfigError, match="latent_dim"):
        ShapePriorConfig.preset("small", latent_dim=0)


def test_shapes_odd_sizes():
    ae = small_ae()
    for b, n in ((1, 33), (3, 1024), (2, 1)):
        out = ae(torch.randn(b, n, 3) * 0.2)
        assert isinstance(out, PriorOutput)
        assert out.latent.shape == (b, 128) and out.points.shape == (b, 1024, 3)
    with pytest.raises(ValueError, match="latent"):
        ae.decode(torch.randn(2, 64))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        ae.encode(torch.randn(10, 3))


def test_encoder_permutation_invariant_and_batch_independent():
    ae = small_ae()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 100, 3, generator=g) * 0.2
    perm = torch.randperm(100, generator=g)
    with torch.no_grad():
        z = ae.encode(x)
        torch.testing.assert_close(ae.encode(x[:, perm]), z, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(ae.encode(x[2:]), z[2:], atol=1e-6, rtol=1e-5)


def test_category_prior_is_decoded_mean_latent():
    ae = small_ae(num_points=200)
    g = torch.Generator().manual_seed(2)
    models = torch.stack([box_surface(300, [0.3, 0.8, 0.3], g) for _ in range(5)])
    ae.train()
    prior = category_prior(ae, models, batch_size=2)  # several chunks
    assert prior.shape == (200, 3)
    assert ae.training  # mode restored
    with torch.no_grad():
        ref = ae.decode(ae.encode(models).mean(0, keepdim=True))[0]
    torch.testing.assert_close(prior, ref, atol=1e-6, rtol=1e-5)
    one = category_prior(ae, models[:1])
    assert one.shape == (200, 3) and not prior.requires_grad


def test_loss_definition_and_gradients():
    ae = small_ae(num_points=64)
    g = torch.Generator().manual_seed(3)
    gt = torch.stack([box_surface(80, [0.3, 0.8, 0.3], g), box_surface(80, [0.6, 0.3, 0.6], g)])
    out = ae(gt)
    terms = prior_loss(out.points, gt)
    d = torch.cdist(out.points, gt).square()
    torch.testing.assert_close(terms["loss"], (d.min(2).values.mean(1) + d.min(1).values.mean(1)).mean())
    terms["loss"].backward()
    for name, p in ae.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    with pytest.raises(ValueError, match="batch"):
        prior_loss(out.points, gt[:1])


def test_overfits_one_batch():
    g = torch.Generator().manual_seed(0)
    gt = torch.stack([
        box_surface(128, [0.3, 0.8, 0.3], g),
        box_surface(128, [0.7, 0.25, 0.6], g),
        box_surface(128, [0.5, 0.5, 0.5], g),
    ])
    ae = small_ae(num_points=128)
    first, last = overfit(lambda: prior_loss(ae(gt).points, gt)["loss"], ae.parameters(), lr=1e-3)
    assert last < 0.1 * first, (first, last)


def test_paper_preset_forward():
    torch.manual_seed(0)
    ae = ShapePriorAE(ShapePriorConfig.preset("paper"))
    prior = category_prior(ae, torch.randn(3, 1024, 3) * 0.2)
    assert prior.shape == (1024, 3) and torch.isfinite(prior).all()
