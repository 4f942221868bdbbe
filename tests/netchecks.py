"""Checks shared by the network tests: gradients reach the parameters, a batch can be overfit."""
from __future__ import annotations

from typing import Callable

import torch


def assert_gradients_reach(net: torch.nn.Module, nonzero_fraction: float = 0.9) -> None:
    """Every parameter has a finite gradient, and at least ``nonzero_fraction`` a non-zero one."""
    params = list(net.named_parameters())
    nonzero = 0
    for name, p in params:
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        nonzero += bool(p.grad.abs().sum() > 0)
    assert nonzero >= nonzero_fraction * len(params)


def overfit(loss_fn: Callable[[], torch.Tensor], params, lr: float = 1e-3, steps: int = 300) -> tuple[float, float]:
    """Adam on ``loss_fn()`` until it falls below 10 % of its first value; returns (first, last)."""
    opt = torch.optim.Adam(params, lr=lr)
    first = None
    for _ in range(steps):
        loss = loss_fn()
        first = loss.item() if first is None else first
        if loss.item() < 0.1 * first:
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, loss.item()
