"""Synthetic point sets shared by the network tests."""
from __future__ import annotations

import torch


def box_surface(n: int, ext, g: torch.Generator) -> torch.Tensor:
    """(n, 3) random points on the surface of an axis-aligned box with extents ``ext`` (3,)."""
    p = torch.rand(n, 3, generator=g) * 2 - 1
    axis = torch.randint(0, 3, (n,), generator=g)
    rows = torch.arange(n)
    p[rows, axis] = torch.sign(p[rows, axis])
    return p * torch.tensor(ext) / 2
