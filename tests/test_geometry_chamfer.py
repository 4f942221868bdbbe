"""Chamfer distance: hand cases, brute force, gradients."""

import numpy as np
import pytest
import torch

from drpose.geometry import chamfer_distance, nn_dist2


def test_chamfer_hand_case():
    a = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    b = torch.tensor([[[0.0, 0, 0], [0.0, 2.0, 0], [3.0, 0, 0]]])
    # a->b squared: [0, 1] -> mean 0.5 ; b->a squared: [0, 4, 4] -> mean 8/3
    torch.testing.assert_close(chamfer_distance(a, b), torch.tensor(0.5 + 8 / 3))
    # l1: a->b dist [0, 1] -> 0.5 ; b->a dist [0, 2, 2] -> 4/3 ; half the sum
    torch.testing.assert_close(chamfer_distance(a, b, variant="l1"), torch.tensor(0.5 * (0.5 + 4 / 3)))
    d2, idx = nn_dist2(a, b)
    assert d2.tolist() == [[0.0, 1.0]] and idx.tolist() == [[0, 0]]


def test_chamfer_identical_is_zero_and_reduction():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(3, 33, 3, generator=g)
    assert chamfer_distance(a, a).item() == 0.0
    b = torch.rand(3, 17, 3, generator=g)
    per = chamfer_distance(a, b, reduction="none")
    assert per.shape == (3,)
    torch.testing.assert_close(chamfer_distance(a, b), per.mean())
    for i in range(3):
        d = ((a[i, :, None] - b[i, None]) ** 2).sum(-1)
        torch.testing.assert_close(per[i], d.min(1).values.mean() + d.min(0).values.mean())
    per1 = chamfer_distance(a, b, variant="l1", reduction="none")
    for i in range(3):
        d = ((a[i, :, None] - b[i, None]) ** 2).sum(-1).sqrt()
        torch.testing.assert_close(per1[i], 0.5 * (d.min(1).values.mean() + d.min(0).values.mean()))


def test_chamfer_gradients_flow_and_finite_at_zero():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(1, 33, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 20, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: chamfer_distance(x, y), (a, b))
    assert torch.autograd.gradcheck(lambda x, y: chamfer_distance(x, y, variant="l1"), (a, b))
    # Coincident points: sqrt'(0) must not produce NaN gradients.
    c = a.detach().clone().requires_grad_(True)
    chamfer_distance(c, a.detach()[:, :10], variant="l1").backward()
    assert torch.isfinite(c.grad).all() and c.grad.abs().sum() > 0


def test_chamfer_gradient_moves_points_together():
    a = torch.zeros(1, 1, 3, requires_grad=True)
    b = torch.tensor([[[1.0, 0, 0]]])
    chamfer_distance(a, b).backward()
    np.testing.assert_allclose(a.grad[0, 0].numpy(), [-4.0, 0, 0])  # d/da of 2*(a-b)^2


def test_chamfer_errors():
    a = torch.rand(2, 5, 3)
    with pytest.raises(ValueError):
        chamfer_distance(a, torch.rand(3, 5, 3))
    with pytest.raises(ValueError):
        chamfer_distance(a, a, variant="l3")
    with pytest.raises(ValueError):
        chamfer_distance(a, a, reduction="sum")
    with pytest.raises(ValueError):
        chamfer_distance(a, torch.rand(2, 0, 3))


def test_chamfer_chunked_matches_brute_force(monkeypatch):
    from drpose.geometry import neighbors as nb_mod

    g = torch.Generator().manual_seed(4)
    a = torch.rand(2, 33, 3, generator=g, dtype=torch.float64)
    b = torch.rand(2, 21, 3, generator=g, dtype=torch.float64)
    full = chamfer_distance(a, b, reduction="none")
    monkeypatch.setattr(nb_mod, "_CHUNK_ELEMS", 50)  # ~1 row of a per chunk
    chunked = chamfer_distance(a, b, reduction="none")
    d = ((a[:, :, None] - b[:, None]) ** 2).sum(-1)
    ref = d.min(2).values.mean(1) + d.min(1).values.mean(1)
    torch.testing.assert_close(chunked, ref, rtol=1e-12, atol=0)
    torch.testing.assert_close(full, ref, rtol=1e-12, atol=0)
