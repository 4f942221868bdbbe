"""benchmarks/bench_deformation.py's oracle frames of the instance points."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_deformation import framed_points  # noqa: E402
from drpose.geometry import random_rotation  # noqa: E402


def test_oracle_frames_undo_the_pose():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(4, 50, 3, generator=g, dtype=torch.float64) - 0.5  # NOCS-like object points
    R = random_rotation(4, generator=g, dtype=torch.float64)
    s, t = 0.2, torch.rand(4, 3, generator=g, dtype=torch.float64)
    p = s * x @ R.transpose(1, 2) + t[:, None]
    assert torch.equal(framed_points(p, R, t, "camera"), p)
    torch.testing.assert_close(framed_points(p, R, t, "object"), s * x)
    up = framed_points(p, R, t, "upright")
    # centred, and the object's y axis is +y: what is left is a turn about y
    torch.testing.assert_close(up.mean(dim=1), torch.zeros(4, 3, dtype=torch.float64))
    xc = s * (x - x.mean(dim=1, keepdim=True))
    torch.testing.assert_close(up[..., 1], xc[..., 1])
    torch.testing.assert_close(up[..., [0, 2]].norm(dim=-1), xc[..., [0, 2]].norm(dim=-1))
    with pytest.raises(ValueError, match="frame must be one of"):
        framed_points(p, R, t, "table")
