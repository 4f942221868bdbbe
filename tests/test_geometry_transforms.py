"""Similarity matrices and rotation helpers."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from drpose.geometry import (
    apply_similarity,
    decompose_similarity,
    quaternion_to_matrix,
    random_rotation,
    rotation_about_y,
    rotation_angle_deg,
    similarity_matrix,
)


def test_random_rotation_is_so3_and_seeded():
    R = random_rotation(500, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert R.shape == (500, 3, 3) and R.dtype == torch.float64
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(500, dtype=torch.float64))
    again = random_rotation(500, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.equal(R, again)
    # Uniform on SO(3): E[R] = 0 and the angle density is (1 - cos)/pi, mean pi/2 + 2/pi.
    assert R.mean(0).abs().max() < 0.1
    ang = rotation_angle_deg(R, torch.eye(3, dtype=torch.float64)) * math.pi / 180
    assert abs(ang.mean().item() - (math.pi / 2 + 2 / math.pi)) < 0.08


def test_rotation_about_y_and_angles():
    th = torch.tensor([0.0, 0.3, -1.2, math.pi], dtype=torch.float64)
    R = rotation_about_y(th)
    assert R.shape == (4, 3, 3)
    # +90 deg about +y maps +z to +x (right-handed).
    R90 = rotation_about_y(torch.tensor(math.pi / 2, dtype=torch.float64))
    torch.testing.assert_close(R90 @ torch.tensor([0.0, 0, 1], dtype=torch.float64), torch.tensor([1.0, 0, 0], dtype=torch.float64))
    ang = rotation_angle_deg(R, torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(ang, th.abs() * 180 / math.pi)
    # Accurate for tiny angles where arccos(trace) is not.
    tiny = rotation_angle_deg(rotation_about_y(torch.tensor(1e-9, dtype=torch.float64)), torch.eye(3, dtype=torch.float64))
    # R @ I is exact (products with 0 and 1), so only the angle formula's own relative error
    # (a few ulps of 5.7e-8 deg) is left: 1e-15 is ~2e-8 relative.
    assert abs(tiny.item() - 1e-9 * 180 / math.pi) < 1e-15


def test_quaternion_identity_and_normalisation():
    torch.testing.assert_close(quaternion_to_matrix(torch.tensor([2.0, 0, 0, 0])), torch.eye(3))
    # (cos 45, 0, sin 45, 0) is 90 deg about y
    q = torch.tensor([math.cos(math.pi / 4), 0, math.sin(math.pi / 4), 0], dtype=torch.float64)
    torch.testing.assert_close(quaternion_to_matrix(q), rotation_about_y(torch.tensor(math.pi / 2, dtype=torch.float64)))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), b=st.integers(1, 4))
def test_similarity_compose_decompose_apply(seed, b):
    g = torch.Generator().manual_seed(seed)
    R = random_rotation(b, g, dtype=torch.float64)
    s = torch.rand(b, generator=g, dtype=torch.float64) * 4.95 + 0.05
    t = torch.randn(b, 3, generator=g, dtype=torch.float64)
    T = similarity_matrix(s, R, t)
    assert T.shape == (b, 4, 4)
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(b, 4))
    s2, R2, t2 = decompose_similarity(T)
    torch.testing.assert_close(s2, s)
    torch.testing.assert_close(R2, R)
    torch.testing.assert_close(t2, t)
    x = torch.randn(b, 33, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(apply_similarity(T, x), s[:, None, None] * x @ R.transpose(1, 2) + t[:, None])


def test_decompose_rejects_reflection():
    T = torch.eye(4)
    T[0, 0] = -1
    with pytest.raises(ValueError):
        decompose_similarity(T)


def test_rotation_to_y_takes_each_direction_to_up_with_the_smallest_turn():
    from drpose.geometry import rotation_to_y

    g = torch.Generator().manual_seed(0)
    u = torch.randn(64, 3, generator=g, dtype=torch.float64)
    u = torch.cat([u, torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, -2.0, 1e-12]], dtype=torch.float64)])
    Q = rotation_to_y(u)
    un = u / u.norm(dim=-1, keepdim=True)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close((Q @ un[..., None])[..., 0], up.expand_as(un), atol=1e-9, rtol=0)
    torch.testing.assert_close(Q @ Q.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(Q), atol=1e-9, rtol=0)
    torch.testing.assert_close(torch.linalg.det(Q), torch.ones(len(u), dtype=torch.float64))
    # the smallest turn: the angle of Q is the angle between u and +y, and u x y is left in place
    angle = torch.rad2deg(torch.arccos(((Q.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))
    torch.testing.assert_close(angle[:64], torch.rad2deg(torch.arccos(un[:64, 1])), atol=1e-6, rtol=0)
    axis = torch.cross(un[:64], up.expand(64, 3), dim=-1)
    torch.testing.assert_close((Q[:64] @ axis[..., None])[..., 0], axis, atol=1e-9, rtol=0)
    torch.testing.assert_close(Q[-3], torch.eye(3, dtype=torch.float64))  # already up
    with pytest.raises(ValueError, match=r"u must be \(\.\.\., 3\)"):
        rotation_to_y(torch.ones(2, 4))
