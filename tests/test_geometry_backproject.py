"""Back-projection / projection (OpenCV frame, NOCS/SPD pixel convention)."""

import pytest
import torch

from drpose.geometry import backproject, backproject_image, project

K_CAMERA = torch.tensor([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
K_REAL = torch.tensor([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])


def test_backproject_hand_values():
    depth = torch.zeros(480, 640, dtype=torch.float64)
    depth[239, 319] = 1.0  # off-centre pixel by half a pixel from (319.5, 239.5)
    depth[0, 639] = 2.0
    pts, pix = backproject(depth, K_CAMERA)
    assert pix.tolist() == [[0, 639], [239, 319]]  # row-major, [v, u]
    assert pix.dtype == torch.long and pts.dtype == torch.float64
    torch.testing.assert_close(pts[0], torch.tensor([(639 - 319.5) * 2 / 577.5, (0 - 239.5) * 2 / 577.5, 2.0], dtype=torch.float64))
    torch.testing.assert_close(pts[1], torch.tensor([-0.5 / 577.5, -0.5 / 577.5, 1.0], dtype=torch.float64))


def test_backproject_project_round_trip_and_mask():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(48, 64, generator=g) * 2 + 0.3
    depth[depth < 0.5] = 0.0
    depth[3, 4] = float("nan")
    mask = torch.rand(48, 64, generator=g) > 0.3
    pts, pix = backproject(depth, K_REAL, mask)
    valid = mask & (depth > 0)
    valid[3, 4] = False
    assert pts.shape == (int(valid.sum()), 3) and pix.shape == (pts.shape[0], 2)
    assert valid[pix[:, 0], pix[:, 1]].all()
    torch.testing.assert_close(pts[:, 2], depth[pix[:, 0], pix[:, 1]])
    uv = project(pts, K_REAL)
    torch.testing.assert_close(uv, pix.flip(1).float(), atol=2e-4, rtol=0)
    img = backproject_image(depth, K_REAL)
    assert img.shape == (48, 64, 3)
    torch.testing.assert_close(img[pix[:, 0], pix[:, 1]], pts)


def test_project_then_backproject_double():
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(2, 33, 3, generator=g, dtype=torch.float64)
    pts[..., 2] = pts[..., 2].abs() + 0.5
    K = K_REAL.double().clone()
    K[0, 1] = 0.7  # skew handled consistently both ways
    uv = project(pts, K)
    assert uv.shape == (2, 33, 2)
    # Rebuild the 3D points from (u, v, z) with the same inverse as backproject_image.
    fx, fy, cx, cy, sk = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    yn = (uv[..., 1] - cy) / fy
    xn = (uv[..., 0] - cx - sk * yn) / fx
    torch.testing.assert_close(torch.stack([xn, yn], -1) * pts[..., 2:], pts[..., :2])
    # Integer pixels land exactly on backproject_image's grid.
    depth = torch.full((5, 7), 2.0, dtype=torch.float64)
    img = backproject_image(depth, K)
    torch.testing.assert_close(project(img, K), torch.stack(torch.meshgrid(torch.arange(7.0), torch.arange(5.0), indexing="xy"), -1).double())


def test_backproject_errors():
    with pytest.raises(ValueError, match="float"):
        backproject(torch.zeros(4, 4, dtype=torch.int32), K_CAMERA)
    with pytest.raises(ValueError):
        backproject(torch.zeros(4, 4), K_CAMERA[:2])
    with pytest.raises(ValueError):
        backproject(torch.zeros(4, 4), K_CAMERA, torch.ones(4, 5, dtype=torch.bool))
    with pytest.raises(ValueError):
        backproject(torch.zeros(4, 4), torch.zeros(3, 3))
    with pytest.raises(ValueError):
        backproject(torch.zeros(2, 4, 4), K_CAMERA)
