"""The pure parts of benchmarks/bench_targets.py (issue 20's measurements of a trained run)."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import torch

from benchmarks.bench_targets import lens_facing, per_sample_nocs_error


def _sRT(R: np.ndarray, t, s: float = 0.2) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = s * R, t
    return m


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def test_lens_facing_follows_the_lens_axis_and_the_viewing_ray():
    t = [0.0, 0.0, 1.0]  # 1 m in front of the camera, which looks along +z
    # NOCS +x (the lens) turned to -z points at the camera; to +z away from it; sideways at 80° still faces
    poses = np.stack([_sRT(_rot_y(90), t), _sRT(_rot_y(-90), t), _sRT(_rot_y(80), t), _sRT(_rot_y(-80), t)])
    assert lens_facing(poses).tolist() == [True, False, True, False]
    # the scale of the sRT does not matter, the ray does: off to the side the lens pointing -x faces the camera
    side = _sRT(_rot_y(180), [1.0, 0.0, 0.1], s=3.0)
    assert lens_facing(side[None]).tolist() == [True]


def test_per_sample_nocs_error_ignores_padding():
    nocs = torch.zeros(2, 3, 3)
    gt = torch.zeros(2, 3, 3)
    gt[0, :, 0] = torch.tensor([0.1, 0.3, 5.0])  # row 2 of cloud 0 is padding
    gt[1, :, 1] = 0.2
    out = SimpleNamespace(nocs=nocs, source_mask=torch.tensor([[True, True, False], [True, True, True]]))
    assert torch.allclose(per_sample_nocs_error(out, gt), torch.tensor([0.2, 0.2]))
