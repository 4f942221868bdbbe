"""Height above the dominant plane (drpose/models/segmentation/plane.py): a synthetic tabletop
with a box on it, with holes and outliers; frames without a plane; resizing keeps the plane."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from drpose.models.segmentation import SegmentationConfig, SegmentationNet
from drpose.models.segmentation.plane import fit_inverse_depth_plane, height_above_plane


def tabletop(h: int = 96, w: int = 128, box_height: float = 0.08) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (H,W) float64 of a tilted table plane seen by a pinhole camera (f = 100 px) with a
    box standing on it (a patch brought ``box_height`` m closer along each ray), and the box mask."""
    f, cu, cv = 100.0, (w - 1) / 2, (h - 1) / 2
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                          indexing="ij")
    rays = torch.stack([(u - cu) / f, (v - cv) / f, torch.ones_like(u)], -1)  # (H,W,3), z = 1
    n, d = torch.tensor([0.0, -0.8, -0.6], dtype=torch.float64), -0.9  # n . X = d: a plane seen from above
    z = d / (rays @ n)  # depth of the plane along each ray
    box = (u > 50) & (u < 80) & (v > 30) & (v < 60)
    z = torch.where(box, z - box_height, z)
    return z, box


def test_the_table_is_found_and_the_box_stands_on_it():
    z, box = tabletop()
    z[5:9, 5:30] = 0.0  # holes
    z[70:72, 100:110] = 3.0  # far outliers
    height = height_above_plane(z[None].float())[0]
    table = ~box & (z > 0) & (z < 2.0)
    assert height[table].abs().max() < 2e-3  # the plane, up to float32
    assert torch.allclose(height[box].double(), torch.full_like(z[box], 0.08), atol=2e-3)
    assert (height[z == 0] == 0).all()
    assert height[70:72, 100:110].max() == pytest.approx(-0.5)  # clipped at `limit` below the plane


def test_the_fit_is_exact_on_a_plane_and_deterministic():
    z, _ = tabletop(box_height=0.0)
    coeffs, found = fit_inverse_depth_plane(z[None])
    again, _ = fit_inverse_depth_plane(z[None])
    assert bool(found[0]) and torch.equal(coeffs, again)
    assert height_above_plane(z[None])[0].abs().max() < 1e-9


def test_resizing_the_frame_keeps_the_plane():
    """Inverse depth is affine in (u, v), so a nearest-neighbour resize or a crop of the frame is
    fitted as well as the frame itself (the segmenter sees resized, cropped frames)."""
    z, box = tabletop()
    small = F.interpolate(z[None, None], size=(48, 64), mode="nearest")[0]
    mbox = F.interpolate(box[None, None].double(), size=(48, 64), mode="nearest")[0, 0] > 0.5
    hs = height_above_plane(small)[0]
    assert hs[~mbox].abs().max() < 1e-6 and torch.allclose(hs[mbox], torch.full_like(hs[mbox], 0.08), atol=1e-6)
    crop = z[10:80, 20:110][None]
    hc = height_above_plane(crop)[0]
    assert hc[~box[10:80, 20:110]].abs().max() < 1e-6


def test_frames_without_a_plane_give_zeros():
    z, _ = tabletop()
    frames = torch.stack([torch.zeros_like(z), z]).float()
    frames[0, 3, 4] = 1.0  # two valid pixels: too few for a plane
    frames[0, 5, 6] = 1.2
    coeffs, found = fit_inverse_depth_plane(frames)
    assert found.tolist() == [False, True] and (coeffs[0] == 0).all()
    height = height_above_plane(frames)
    assert (height[0] == 0).all() and height[1].abs().max() > 0


def test_the_network_takes_the_height_channel():
    cfg = SegmentationConfig.preset("small", num_categories=2)
    assert cfg.height_channel and cfg.in_channels == 6
    assert SegmentationConfig.preset("small", inputs="depth").in_channels == 3
    assert SegmentationConfig.preset("small", inputs="rgb").in_channels == 3  # no depth, no height
    assert SegmentationConfig(height_channel=False).in_channels == 5  # checkpoints from before the channel
    net = SegmentationNet(cfg).eval()
    z, _ = tabletop(h=64, w=96)
    out = net(torch.rand(1, 3, 64, 96), z[None].float())
    assert out.semantic.shape == (1, 3, 16, 24)
