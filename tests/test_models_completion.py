"""Completion network (PoinTr variant): normalisation, shapes, invariance, gradients, overfit."""
from __future__ import annotations

import pytest
import torch

from drpose.models import (
    CompletionConfig,
    CompletionNet,
    CompletionOutput,
    apply_normalization,
    complete_points,
    completion_loss,
    denormalize_points,
    normalize_points,
)
from drpose.models.completion import apply_rotary, rotary_tables
from drpose.utils.config import ConfigError
from netchecks import assert_gradients_reach, overfit
from pointsets import box_surface


pytestmark = pytest.mark.usefixtures("one_thread")




def small_net(**kw) -> CompletionNet:
    torch.manual_seed(0)
    return CompletionNet(CompletionConfig.preset("small", **kw))


def test_normalization_round_trip():
    g = torch.Generator().manual_seed(0)
    p = torch.randn(3, 50, 3, generator=g) * 0.1 + torch.tensor([0.2, -0.1, 0.9])
    p_hat, c, d = normalize_points(p)
    assert c.shape == (3, 3) and d.shape == (3,)
    torch.testing.assert_close(p_hat.mean(1), torch.zeros(3, 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(p_hat.norm(dim=-1).amax(1), torch.full((3,), 0.5))
    torch.testing.assert_close(denormalize_points(p_hat, c, d), p)
    torch.testing.assert_close(apply_normalization(p, c, d), p_hat)
    torch.testing.assert_close(d, 2 * (p - p.mean(1, keepdim=True)).norm(dim=-1).amax(1))
    same = torch.full((1, 4, 3), 0.3)  # degenerate cloud: finite and exact round trip
    q, c1, d1 = normalize_points(same)
    assert torch.equal(q, torch.zeros_like(q))
    torch.testing.assert_close(denormalize_points(q, c1, d1), same)
    with pytest.raises(ValueError, match="NaN"):
        normalize_points(torch.tensor([[[0.0, float("nan"), 0.0]]]))
    with pytest.raises(ValueError, match="expected c"):
        denormalize_points(p_hat, c[:2], d)


def test_presets():
    paper = CompletionConfig.preset("paper")
    assert (paper.dim, paper.heads, paper.encoder_depth, paper.decoder_depth) == (384, 6, 6, 8)
    assert paper.num_query == 32 and paper.points_per_centre == 36 and paper.num_pred == 1152
    assert paper.grouper_k == 16 and paper.transformer_k == 8
    small = CompletionConfig.preset("small")
    assert small.dim == 96 and small.num_pred == 256
    with pytest.raises(ConfigError, match="divisible"):
        CompletionConfig.preset("small", dim=100)
    with pytest.raises(ConfigError, match="unknown key"):
        CompletionConfig.preset("paper", depth=3)


def test_rotary_is_a_pairwise_rotation():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(2, 7, 3, generator=g) - 0.5
    cos, sin = rotary_tables(xyz, 12, 0.04, (-3.6, -2.4, 1.14), 10000.0)
    assert cos.shape == (2, 7, 12)
    # Channel pairs share one angle; axis blocks are x | y | z; frequency 1 on pair 0.
    torch.testing.assert_close(cos[..., 0], cos[..., 1])
    torch.testing.assert_close(cos[..., 0], ((xyz[..., 0] + 3.6) / 0.04).cos())
    torch.testing.assert_close(sin[..., 4], ((xyz[..., 1] + 2.4) / 0.04).sin())
    x = torch.randn(2, 7, 12, generator=g)
    y = apply_rotary(x, cos, sin)
    pair_norm = lambda t: t.unflatten(-1, (-1, 2)).norm(dim=-1)  # noqa: E731
    torch.testing.assert_close(pair_norm(y), pair_norm(x))
    torch.testing.assert_close(y[..., 0], x[..., 0] * cos[..., 0] - x[..., 1] * sin[..., 0])


def test_output_shapes_odd_sizes():
    net = small_net()
    for b, n in ((1, 33), (2, 5), (1, 1024)):
        out = net(normalize_points(torch.randn(b, n, 3))[0])
        assert isinstance(out, CompletionOutput)
        assert out.coarse.shape == (b, 16, 3)
        assert out.pred.shape == (b, 256, 3)
        assert out.fine.shape == (b, 256 + n, 3)
        assert torch.isfinite(out.fine).all()
    no_copy = small_net(append_input=False)
    out = no_copy(normalize_points(torch.randn(1, 33, 3))[0])
    assert out.fine.shape == (1, 256, 3) and torch.equal(out.fine, out.pred)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        net(torch.randn(33, 3))


def test_fine_is_centre_major_and_appends_input():
    net = small_net().eval()
    x = normalize_points(torch.randn(1, 40, 3))[0]
    with torch.no_grad():
        out = net(x)
    torch.testing.assert_close(out.fine[:, 256:], x)
    # With zero folding offsets, block k of 16 points sits exactly on centre k.
    last = net.folding.folding2[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    with torch.no_grad():
        out = net(x)
    torch.testing.assert_close(out.pred.view(1, 16, 16, 3), out.coarse[:, :, None].expand(-1, -1, 16, -1))


def test_permutation_invariant_and_batch_independent():
    net = small_net().eval()
    g = torch.Generator().manual_seed(2)
    x = normalize_points(torch.randn(2, 60, 3, generator=g))[0]
    perm = torch.randperm(60, generator=g)
    with torch.no_grad():
        a = net(x)
        b = net(x[:, perm])
        one = net(x[1:])
        train = net.train()(x)
    torch.testing.assert_close(b.pred, a.pred, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(one.pred[0], a.pred[1], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(train.pred, a.pred)  # GroupNorm: train == eval


def test_complete_points_metric_round_trip():
    net = small_net()
    net.train()
    p = torch.randn(2, 50, 3) * 0.05 + torch.tensor([0.0, 0.1, 0.8])
    out = complete_points(net, p)
    assert net.training  # mode restored
    torch.testing.assert_close(out.fine[:, 256:], p, atol=1e-6, rtol=1e-5)
    p_hat, c, d = normalize_points(p)
    with torch.no_grad():
        ref = net.eval()(p_hat)
    torch.testing.assert_close(out.pred, denormalize_points(ref.pred, c, d))


def test_loss_definition():
    g = torch.Generator().manual_seed(3)
    out = CompletionOutput(torch.randn(2, 8, 3, generator=g), torch.zeros(2, 1, 3), torch.randn(2, 30, 3, generator=g))
    gt = torch.randn(2, 25, 3, generator=g)

    def cd_l1(a, b):
        d = torch.cdist(a, b)
        return (0.5 * (d.min(2).values.mean(1) + d.min(1).values.mean(1))).mean()

    terms = completion_loss(out, gt)
    torch.testing.assert_close(terms["coarse"], cd_l1(out.coarse, gt))
    torch.testing.assert_close(terms["fine"], cd_l1(out.fine, gt))
    torch.testing.assert_close(terms["loss"], terms["coarse"] + terms["fine"])
    with pytest.raises(ValueError, match="batch"):
        completion_loss(out, gt[:1])


def test_gradients_reach_every_parameter():
    net = small_net()
    g = torch.Generator().manual_seed(4)
    full = box_surface(200, [0.3, 0.8, 0.3], g)[None].repeat(2, 1, 1)
    partial = full[:, :60] + 0.01 * torch.randn(2, 60, 3, generator=g)
    p_hat, c, d = normalize_points(partial)
    loss = completion_loss(net(p_hat), apply_normalization(full, c, d))["loss"]
    loss.backward()
    assert_gradients_reach(net)


def test_overfits_one_batch():
    g = torch.Generator().manual_seed(0)
    full = torch.stack([box_surface(16, [0.3, 0.8, 0.3], g), box_surface(16, [0.7, 0.25, 0.6], g)])
    partial = full[:, :8]
    p_hat, c, d = normalize_points(partial)
    gt = apply_normalization(full, c, d)
    net = small_net()
    # up to 600 steps: the AMD EPYC with AVX-512 needs a few more than 300 (10.6 % at step 300),
    # the AVX2 machines fewer; the loop stops at 10 % either way
    first, last = overfit(lambda: completion_loss(net(p_hat), gt)["loss"], net.parameters(), lr=1e-3, steps=600)
    assert last < 0.1 * first, (first, last)


def test_paper_preset_forward():
    torch.manual_seed(0)
    net = CompletionNet(CompletionConfig.preset("paper")).eval()
    with torch.no_grad():
        out = net(normalize_points(torch.randn(1, 1024, 3))[0])
    assert out.coarse.shape == (1, 32, 3)
    assert out.pred.shape == (1, 1152, 3)
    assert out.fine.shape == (1, 2176, 3)
    assert "folding.seed" not in net.state_dict()  # seed grid is a non-persistent buffer
