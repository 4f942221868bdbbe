"""Bottom-up segmentation network: config, shapes, input encoding, targets, grouping of ideal
outputs, loss, overfit, one-frame detect, determinism."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from drpose.models.segmentation import (
    Detections,
    SegmentationConfig,
    SegmentationNet,
    SegmentationOutput,
    detect,
    instances_from_output,
    normalize_inputs,
    panoptic_targets,
    segmentation_loss,
    semantic_argmax,
    upsample_output,
    window_max,
)
from drpose.models.segmentation.postprocess import find_centers, group_pixels
from drpose.models.checkpoint import build_from_checkpoint, save_checkpoint
from drpose.utils.config import ConfigError

pytestmark = pytest.mark.usefixtures("one_thread")

H, W = 24, 32
# two instances: id 1 = category 2 (rows 3..9, cols 4..12: centre (6, 8)),
# id 2 = category 1 (rows 12..20, cols 18..28: centre (16, 23));
# a distractor with an instance id on background (must be ignored) and an ignored patch.
BOXES = {1: (slice(3, 10), slice(4, 13), 2, (6.0, 8.0)), 2: (slice(12, 21), slice(18, 29), 1, (16.0, 23.0))}


def label_maps(h: int = H, w: int = W) -> tuple[torch.Tensor, torch.Tensor]:
    sem = torch.zeros(1, h, w, dtype=torch.long)
    inst = torch.zeros_like(sem)
    for k, (rows, cols, cat, _) in BOXES.items():
        sem[0, rows, cols] = cat
        inst[0, rows, cols] = k
    inst[0, 20:23, 1:4] = 3  # distractor: semantic stays 0
    sem[0, 0:2, 26:32] = -1  # ignored
    return sem, inst


def box_mask(k: int, h: int = H, w: int = W) -> np.ndarray:
    m = np.zeros((h, w), bool)
    rows, cols, _, _ = BOXES[k]
    m[rows, cols] = True
    return m


def ideal_output(sem: torch.Tensor, targets: dict, num_categories: int = 2, scale: float = 5.0) -> SegmentationOutput:
    logits = scale * torch.nn.functional.one_hot(sem.clamp(min=0), num_categories + 1).permute(0, 3, 1, 2).float()
    return SegmentationOutput(logits, targets["center"], targets["offset"], stride=1, input_size=tuple(sem.shape[-2:]))


def tiny_net(**kw) -> SegmentationNet:
    torch.manual_seed(0)
    return SegmentationNet(SegmentationConfig.preset("small", num_categories=2, **kw))


# ----------------------------------------------------------------------------- config


def test_presets_and_strictness():
    paper = SegmentationConfig.preset("paper")
    assert paper == SegmentationConfig(height_channel=True)  # the defaults keep older checkpoints loading
    assert paper.dual_decoder and paper.encoder_widths == (64, 128, 256, 512) and paper.input_multiple == 32
    small = SegmentationConfig.preset("small", num_categories=3, inputs="depth")
    assert small.num_categories == 3 and small.in_channels == 3 and small.dual_decoder  # depth, hole, height
    assert small.input_multiple == 16 and small.output_stride == 4
    assert small.postprocess_defaults()["nms_kernel"] == 7
    for name in ("paper", "small"):
        net = SegmentationNet(SegmentationConfig.preset(name, num_categories=2))
        assert net.stride == 4
        assert net.instance_decoder is not None  # both presets have the second decoder
    with pytest.raises(ConfigError, match="unknown key"):
        SegmentationConfig.preset("small", widths=(8, 8, 8))
    with pytest.raises(ConfigError, match="unknown preset"):
        SegmentationConfig.preset("huge")


@pytest.mark.parametrize("bad, match", [
    ({"num_categories": 0}, "num_categories"),
    ({"inputs": "rgbx"}, "inputs"),
    ({"nms_kernel": 4}, "odd"),
    ({"encoder_widths": (8, 16)}, "at least 3 stages"),
    ({"encoder_depths": (1, 1)}, "encoder_depths has 2"),
    ({"encoder_depths": (1, 0, 1)}, "encoder_depths must all be >= 1"),
    ({"aspp_rates": ()}, "aspp_rates"),
    ({"center_threshold": 1.5}, "center_threshold"),
    ({"center_sigma": 0.0}, "center_sigma"),
    ({"score_threshold": -0.1}, "score_threshold"),
    ({"depth_scale": -1.0}, "depth_scale"),
])
def test_config_rejects_bad_values(bad, match):
    with pytest.raises(ConfigError, match=match):
        SegmentationConfig.preset("small", **bad)


# ----------------------------------------------------------------------------- forward


@pytest.mark.parametrize("inputs, channels", [("rgbd", 6), ("rgb", 3), ("depth", 3)])  # + height but rgb
@pytest.mark.parametrize("size", [(24, 32), (23, 37), (1, 5)])
def test_forward_shapes_all_inputs_and_odd_sizes(inputs, channels, size):
    net = tiny_net(inputs=inputs)
    assert net.encoder.stem[0].in_channels == channels
    h, w = size
    color = torch.rand(2, 3, h, w) if inputs != "depth" else None
    depth = torch.rand(2, h, w) + 0.5 if inputs != "rgb" else None
    out = net(color, depth)
    ho, wo = -(-h // 4), -(-w // 4)
    assert out.semantic.shape == (2, 3, ho, wo) and out.semantic.dtype == torch.float32
    assert out.center.shape == (2, 1, ho, wo) and out.offset.shape == (2, 2, ho, wo)
    assert out.stride == 4 and out.input_size == (h, w)
    assert all(torch.isfinite(t).all() for t in out[:3])


def test_batch_norm_variant():
    net = tiny_net(norm="batch")
    assert isinstance(net.encoder.stem[1], torch.nn.BatchNorm2d)
    out = net(torch.rand(2, 3, 20, 20), torch.rand(2, 20, 20) + 0.5)
    assert out.semantic.shape == (2, 3, 5, 5) and torch.isfinite(out.offset).all()


def test_forward_ignores_the_unused_modality():
    g = torch.Generator().manual_seed(1)
    color, depth = torch.rand(1, 3, 16, 16, generator=g), torch.rand(1, 16, 16, generator=g) + 0.5
    rgb, dep = tiny_net(inputs="rgb").eval(), tiny_net(inputs="depth").eval()
    with torch.no_grad():
        assert torch.equal(rgb(color, depth).semantic, rgb(color, depth * 2).semantic)
        assert torch.equal(dep(color, depth).semantic, dep(torch.zeros_like(color), depth).semantic)
        assert torch.equal(rgb(color, None).center, rgb(color, depth).center)


def test_forward_rejects_bad_inputs():
    net = tiny_net()
    color, depth = torch.rand(1, 3, 8, 8), torch.rand(1, 8, 8)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        net(color * 255, depth)
    with pytest.raises(ValueError, match="color must be a float"):
        net((color * 255).to(torch.uint8), depth)
    with pytest.raises(ValueError, match="color must have shape"):
        net(color[:, :2], depth)
    with pytest.raises(ValueError, match="depth must be finite and >= 0"):
        net(color, -depth)
    with pytest.raises(ValueError, match="disagree"):
        net(color, torch.rand(1, 8, 9))
    with pytest.raises(TypeError, match="depth must be"):
        net(color, None)


def test_input_encoding():
    g = torch.Generator().manual_seed(2)
    color = torch.rand(2, 3, 6, 7, generator=g)
    depth = torch.rand(2, 6, 7, generator=g) + 0.5
    depth[0, 1, 2] = depth[1, :3] = 0.0  # holes
    x = normalize_inputs(color, depth, "rgbd", 0.25)
    assert x.shape == (2, 5, 6, 7)
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(x[:, :3], (color - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1))
    holes = depth == 0
    assert torch.equal(x[:, 4], holes.float())
    assert (x[:, 3][holes] == 0).all()
    for b in range(2):  # relative to the frame's median valid depth, in units of depth_scale
        med = depth[b][~holes[b]].median()
        torch.testing.assert_close(x[b, 3][~holes[b]], (depth[b][~holes[b]] - med) / 0.25)
    # moving the camera back by 1 m changes nothing; an all-hole frame is all zeros + hole = 1
    shifted = torch.where(holes, depth, depth + 1.0)
    torch.testing.assert_close(normalize_inputs(color, shifted, "rgbd", 0.25), x)
    empty = normalize_inputs(None, torch.zeros(1, 3, 3), "depth", 0.25)
    assert torch.equal(empty, torch.stack([torch.zeros(3, 3), torch.ones(3, 3)])[None])
    assert normalize_inputs(color, None, "rgb", 0.25).shape == (2, 3, 6, 7)


# ----------------------------------------------------------------------------- targets


def test_targets_full_resolution():
    sem, inst = label_maps()
    t = panoptic_targets(sem, inst, stride=1, sigma=2.0)
    assert t["semantic"].shape == (1, H, W) and t["center"].shape == (1, 1, H, W)
    assert t["offset"].shape == (1, 2, H, W) and t["offset_weight"].shape == (1, 1, H, W)
    heat = t["center"][0, 0]
    # peaks of exactly 1 at the two centres of mass, the only local maxima; the distractor has none
    for _, _, _, (cy, cx) in BOXES.values():
        assert heat[int(cy), int(cx)] == 1.0
    pooled = torch.nn.functional.max_pool2d(heat[None, None], 3, 1, 1)[0, 0]
    assert ((heat == pooled) & (heat > 0.01)).sum() == 2
    assert abs(heat[6, 10].item() - np.exp(-4 / 8)) < 1e-6  # Gaussian of sigma 2
    # offsets from every instance pixel point at its centre; weight 1 exactly on instance pixels
    ys, xs = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    for k, (_, _, _, (cy, cx)) in BOXES.items():
        m = torch.from_numpy(box_mask(k))
        torch.testing.assert_close(ys[m] + t["offset"][0, 0][m], torch.full((int(m.sum()),), cy))
        torch.testing.assert_close(xs[m] + t["offset"][0, 1][m], torch.full((int(m.sum()),), cx))
    things = torch.from_numpy(box_mask(1) | box_mask(2)).float()
    assert torch.equal(t["offset_weight"][0, 0], things)
    assert (t["offset"][0][:, things == 0] == 0).all()
    # ignored pixels weigh nothing for semantics and centre
    ignored = (sem[0] == -1).float()
    assert torch.equal(t["semantic_weight"][0], 1 - ignored)
    assert torch.equal(t["center_weight"][0, 0], 1 - ignored)
    assert torch.equal(t["semantic"], sem)
    small = panoptic_targets(sem, inst, stride=1, sigma=2.0, small_instance_area=70, small_instance_weight=3.0)
    assert torch.equal(small["semantic_weight"][0], (1 - ignored) + 2 * torch.from_numpy(box_mask(1)).float())


def test_targets_on_the_output_grid():
    sem, inst = label_maps(H + 1, W)  # 25 rows: 7 cells of stride 4
    t = panoptic_targets(sem, inst, stride=4, sigma=4.0)
    assert t["semantic"].shape == (1, 7, 8) and t["center"].shape == (1, 1, 7, 8)
    # cells take the label of the pixel nearest their centre (4i + 2, clamped to the last row)
    assert torch.equal(t["semantic"][0], sem[0, [2, 6, 10, 14, 18, 22, 24]][:, 2::4])
    heat = t["center"][0, 0]
    # centre (6, 8) -> nearest cell (round((6 - 1.5) / 4), round((8 - 1.5) / 4)) = (1, 2)
    assert heat[1, 2] == 1.0 and heat[4, 5] == 1.0
    cy = torch.arange(7).float() * 4 + 1.5
    cx = torch.arange(8).float() * 4 + 1.5
    member = t["offset_weight"][0, 0] > 0
    assert member.sum() > 0
    for k, (_, _, _, (ky, kx)) in BOXES.items():
        cells = member & (inst[0, [2, 6, 10, 14, 18, 22, 24]][:, 2::4] == k)
        assert cells.any()
        pts_y = cy.view(7, 1).expand(7, 8)[cells] + t["offset"][0, 0][cells]
        pts_x = cx.view(1, 8).expand(7, 8)[cells] + t["offset"][0, 1][cells]
        torch.testing.assert_close(pts_y, torch.full_like(pts_y, ky))
        torch.testing.assert_close(pts_x, torch.full_like(pts_x, kx))


def test_targets_reject_bad_labels():
    sem, inst = label_maps()
    with pytest.raises(ValueError, match="int64"):
        panoptic_targets(sem.int(), inst, stride=1, sigma=2.0)
    with pytest.raises(ValueError, match="differ in shape"):
        panoptic_targets(sem, inst[:, :-1], stride=1, sigma=2.0)
    with pytest.raises(ValueError, match="instance ids"):
        panoptic_targets(sem, inst - 5, stride=1, sigma=2.0)
    with pytest.raises(ValueError, match="semantic labels"):
        panoptic_targets(sem - 3, inst, stride=1, sigma=2.0)
    with pytest.raises(ValueError, match="stride"):
        panoptic_targets(sem, inst, stride=0, sigma=2.0)


# ----------------------------------------------------------------------------- post-processing


def test_ideal_outputs_give_the_exact_masks():
    sem, inst = label_maps()
    out = ideal_output(sem, panoptic_targets(sem, inst, stride=1, sigma=2.0))
    (det,) = instances_from_output(out, (H, W), min_area=1, score_threshold=0.0)
    assert isinstance(det, Detections) and len(det) == 2
    assert det.masks.dtype == bool and det.masks.shape == (2, H, W)
    assert det.class_ids.dtype == np.int64 and det.scores.dtype == np.float64
    assert np.all(det.scores >= 0) and np.all(det.scores <= 1) and np.all(np.diff(det.scores) <= 0)
    found = {int(c): m for c, m in zip(det.class_ids, det.masks)}
    for k, (_, _, cat, _) in BOXES.items():
        assert np.array_equal(found[cat], box_mask(k))
    assert det.masks.sum(axis=0).max() <= 1
    # score = centre value (1) x mean probability of the class (softmax of 5-scaled one-hot, 3 classes)
    np.testing.assert_allclose(det.scores, np.exp(5) / (np.exp(5) + 2), rtol=1e-6)


def test_postprocess_empty_small_and_threshold():
    sem, inst = label_maps()
    t = panoptic_targets(sem, inst, stride=1, sigma=2.0)
    out = ideal_output(sem, t)
    none = instances_from_output(out._replace(center=torch.zeros_like(out.center)), (H, W))[0]
    assert len(none) == 0 and none.masks.shape == (0, H, W) and none.masks.dtype == bool
    assert none.class_ids.shape == (0,) and none.class_ids.dtype == np.int64 and none.scores.dtype == np.float64
    # areas are 63 (id 1) and 99 (id 2) pixels
    big = instances_from_output(out, (H, W), min_area=80, score_threshold=0.0)[0]
    assert len(big) == 1 and np.array_equal(big.masks[0], box_mask(2)) and big.class_ids[0] == 1
    assert len(instances_from_output(out, (H, W), min_area=1, score_threshold=0.999)[0]) == 0
    # top_k keeps the higher centre; a batch of two gives two results
    out2 = SegmentationOutput(*(torch.cat([x, x]) for x in out[:3]), stride=1, input_size=(H, W))
    assert [len(d) for d in instances_from_output(out2, (H, W), min_area=1, top_k=1)] == [1, 1]
    with pytest.raises(ValueError, match="nms_kernel"):
        instances_from_output(out, (H, W), nms_kernel=2)
    with pytest.raises(ValueError, match="does not match"):
        instances_from_output(out._replace(stride=4), (H, W))


def test_other_objects_are_dropped_or_proposed():
    """With other_class the last semantic class (here 3 = "other") is a thing: its instance is
    dropped by the plain grouping and kept, named by a category, by the agnostic one; its pixels
    never join the categories' instances."""
    sem, inst = label_maps()
    sem[0, 20:23, 1:4] = 3  # the distractor of label_maps, now labelled "other objects"
    out = ideal_output(sem, panoptic_targets(sem, inst, stride=1, sigma=2.0), num_categories=3)
    (plain,) = instances_from_output(out, (H, W), min_area=1, score_threshold=0.0, other=True)
    assert sorted(plain.class_ids.tolist()) == [1, 2]
    found = {int(c): m for c, m in zip(plain.class_ids, plain.masks)}
    for k, (_, _, cat, _) in BOXES.items():
        assert np.array_equal(found[cat], box_mask(k))
    (agn,) = instances_from_output(out, (H, W), min_area=1, score_threshold=0.0, other=True, agnostic=True)
    assert len(agn) == 3 and set(agn.class_ids.tolist()) <= {1, 2}
    distractor = np.zeros((H, W), bool)
    distractor[20:23, 1:4] = True
    assert any(np.array_equal(m, distractor) for m in agn.masks)
    # without `other` the same logits read as a third category
    (three,) = instances_from_output(out, (H, W), min_area=1, score_threshold=0.0)
    assert sorted(three.class_ids.tolist()) == [1, 2, 3]


def test_other_class_adds_a_semantic_logit():
    net = tiny_net(other_class=True)
    assert net.config.semantic_classes == 4
    out = net.eval()(torch.rand(1, 3, 32, 48), torch.rand(1, 32, 48) + 0.5)
    assert out.semantic.shape[1] == 4
    assert tiny_net().config.semantic_classes == 3


def test_postprocess_at_another_resolution():
    """Ideal outputs of a half-size input grouped at full size: same instances, scaled masks."""
    sem, inst = label_maps()
    t = panoptic_targets(sem, inst, stride=1, sigma=2.0)
    out = ideal_output(sem, t, scale=50.0)
    (det,) = instances_from_output(out, (2 * H, 2 * W), min_area=1, score_threshold=0.0)
    assert len(det) == 2
    found = {int(c): m for c, m in zip(det.class_ids, det.masks)}
    for k, (_, _, cat, _) in BOXES.items():
        want = box_mask(k).repeat(2, axis=0).repeat(2, axis=1)
        iou = (found[cat] & want).sum() / (found[cat] | want).sum()
        assert iou > 0.9


def test_postprocess_primitives_match_their_references():
    g = torch.Generator().manual_seed(4)
    x = torch.rand(13, 17, generator=g)
    for k in (1, 3, 7):
        ref = torch.nn.functional.max_pool2d(x[None, None], k, 1, k // 2)[0, 0]
        assert torch.equal(window_max(x, k), ref)
    logits = torch.randint(0, 3, (4, 9, 11), generator=g).float()  # many ties
    assert torch.equal(semantic_argmax(logits), logits.argmax(dim=0))
    pts, ctr = torch.rand(50, 2, generator=g) * 100, torch.rand(6, 2, generator=g) * 100
    assert torch.equal(group_pixels(pts, ctr), torch.cdist(pts.double(), ctr.double()).argmin(dim=1))
    plateau = torch.zeros(8, 8)
    plateau[2:4, 2:4] = 0.9  # one upsampled peak: a single centre at its first pixel
    plateau[6, 6] = 0.5
    idx, val = find_centers(plateau, 0.1, 3, 10)
    assert idx.tolist() == [2 * 8 + 2, 6 * 8 + 6] and val.tolist() == pytest.approx([0.9, 0.5])
    assert find_centers(plateau, 0.1, 3, 1)[0].tolist() == [18]


def test_upsample_output_geometry():
    """Cell (i, j) of a stride-s grid sits at input pixel (i*s + (s-1)/2, j*s + (s-1)/2); bilinear
    upsampling reproduces a linear ramp exactly away from the borders, also to another size."""
    s, hi, wi = 4, 22, 30
    h, w = -(-hi // s), -(-wi // s)
    ramp_y = (torch.arange(h).float() * s + (s - 1) / 2).view(1, 1, h, 1).expand(1, 1, h, w)
    out = SegmentationOutput(ramp_y.expand(1, 3, h, w), ramp_y, ramp_y.expand(1, 2, h, w), stride=s,
                             input_size=(hi, wi))
    up = upsample_output(out, (hi, wi))
    assert up.center.shape == (1, 1, hi, wi) and up.stride == 1
    torch.testing.assert_close(up.center[0, 0, 2:-4, 0], torch.arange(2, hi - 4).float())
    big = upsample_output(out, (2 * hi, 2 * wi))  # pixel y of the big image is input pixel (y + 0.5)/2 - 0.5
    ys = torch.arange(4, 2 * hi - 8).float()
    torch.testing.assert_close(big.center[0, 0, 4:-8, 0], (ys + 0.5) / 2 - 0.5)
    torch.testing.assert_close(big.offset, upsample_output(out._replace(input_size=(hi, wi)), (2 * hi, 2 * wi)).offset)
    torch.testing.assert_close(big.offset[0, 0], 2 * big.center[0, 0])  # offsets in pixels of the new size
    odd = upsample_output(out, (37, 45))  # a non-integer ratio, 37/22 and 45/30
    ys = torch.arange(4, 37 - 8).float()
    torch.testing.assert_close(odd.center[0, 0, 4:-8, 0], (ys + 0.5) * 22 / 37 - 0.5)
    torch.testing.assert_close(odd.offset[0, 0], odd.center[0, 0] * 37 / 22)


# ----------------------------------------------------------------------------- loss


def test_loss_terms():
    sem, inst = label_maps()
    t = panoptic_targets(sem, inst, stride=1, sigma=2.0)
    perfect = segmentation_loss(ideal_output(sem, t, scale=30.0), t)
    assert set(perfect) == {"loss", "semantic", "center", "offset"}
    assert all(v.dim() == 0 for v in perfect.values())
    assert perfect["offset"].item() < 1e-6 and perfect["center"].item() < 1e-12
    assert perfect["semantic"].item() < 1e-6
    net = tiny_net()
    out = net(torch.rand(1, 3, H, W), torch.rand(1, H, W) + 0.5)
    losses = segmentation_loss(out, t)  # full-resolution targets: outputs upsampled inside
    assert all(torch.isfinite(v) for v in losses.values()) and losses["loss"] > 0
    expected = losses["semantic"] + 200 * losses["center"] + 0.01 * losses["offset"]
    torch.testing.assert_close(losses["loss"], expected)
    grid = segmentation_loss(out, panoptic_targets(sem, inst, stride=4, sigma=2.0), weights={"center": 0.0})
    torch.testing.assert_close(grid["loss"], grid["semantic"] + 0.01 * grid["offset"])
    losses["loss"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    with pytest.raises(ValueError, match="unknown loss weight"):
        segmentation_loss(out, t, weights={"centre": 1.0})
    with pytest.raises(ValueError, match="neither the output grid"):
        segmentation_loss(out, panoptic_targets(sem[:, :20], inst[:, :20], stride=1, sigma=2.0))
    with pytest.raises(ValueError, match="out of range"):
        segmentation_loss(out, panoptic_targets(torch.where(sem == 2, 5, sem), inst, stride=1, sigma=2.0))


def test_hard_pixel_mining_keeps_the_hardest_fifth():
    sem, inst = label_maps()
    t = panoptic_targets(sem, inst, stride=1, sigma=2.0)
    out = ideal_output(sem, t, scale=30.0)
    logits = out.semantic.clone()
    hard = box_mask(2)  # 99 pixels wrong, out of 756 valid ones (20 %: 151)
    logits[0, :, torch.from_numpy(hard)] = torch.tensor([[30.0], [0.0], [0.0]])
    mined = segmentation_loss(out._replace(semantic=logits), t)["semantic"].item()
    full = segmentation_loss(out._replace(semantic=logits), t, hard_pixel_fraction=1.0)["semantic"].item()
    np.testing.assert_allclose(mined, 30.0 * 99 / 151, rtol=1e-3)
    np.testing.assert_allclose(full, 30.0 * 99 / 756, rtol=1e-3)


# ----------------------------------------------------------------------------- overfit, detect


def scene() -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]:
    """A 32x48 RGB-D frame with two boxes of different colour and depth: uint8 (H,W,3), float (H,W)."""
    h, w = 32, 48
    rng = np.random.default_rng(0)
    color = rng.integers(100, 150, size=(h, w, 3)).astype(np.uint8)
    depth = np.full((h, w), 0.8, np.float32)
    sem = torch.zeros(1, h, w, dtype=torch.long)
    inst = torch.zeros_like(sem)
    for k, (rows, cols, cat, rgb, z) in enumerate([
        (slice(4, 14), slice(5, 17), 1, (230, 50, 25), 0.70),
        (slice(16, 28), slice(26, 42), 2, (25, 75, 230), 0.72),
    ], start=1):
        color[rows, cols] = rgb
        depth[rows, cols] = z
        sem[0, rows, cols], inst[0, rows, cols] = cat, k
    depth[0, :5] = 0.0  # a few holes
    return color, depth, sem, inst


def test_overfit_one_frame_then_detect():
    color_u8, depth_np, sem, inst = scene()
    color = torch.from_numpy(color_u8).permute(2, 0, 1)[None].float() / 255
    depth = torch.from_numpy(depth_np)[None]
    net = tiny_net(center_sigma=2.0)
    t = panoptic_targets(sem, inst, stride=1, sigma=net.config.center_sigma)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    history = []
    for _ in range(80):
        losses = segmentation_loss(net(color, depth), t)
        history.append({k: v.item() for k, v in losses.items()})
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
    assert history[-1]["loss"] < 0.1 * history[0]["loss"]
    assert history[-1]["offset"] < 0.6 * history[0]["offset"]
    net.train()
    det = detect(net, color_u8, depth_np, min_area=1)
    assert net.training  # mode restored
    dets_direct = instances_from_output(net.eval()(color, depth), (32, 48), min_area=1)[0]
    for d in (det, dets_direct):
        assert len(d) == 2 and sorted(d.class_ids.tolist()) == [1, 2]
        assert d.masks.sum(axis=0).max() <= 1
        for k in (1, 2):
            gt = (inst[0] == k).numpy()
            m = d.masks[list(d.class_ids).index(k)]
            assert (m & gt).sum() / (m | gt).sum() > 0.8
    np.testing.assert_allclose(det.scores, dets_direct.scores, rtol=1e-5)
    # half resolution in, full resolution out
    half = detect(net, torch.from_numpy(color_u8), depth_np, scale=0.5, min_area=1, score_threshold=0.0)
    assert half.masks.shape[1:] == (32, 48)


def test_detect_validates():
    net = tiny_net()
    color, depth = np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32)
    some = detect(net, color, depth)  # untrained: whatever it finds, at the frame's size
    assert some.masks.shape[1:] == (8, 8) and some.masks.dtype == bool
    with pytest.raises(ValueError, match="uint8"):
        detect(net, color.astype(np.float32), depth)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        detect(net, color[..., :2], depth)
    with pytest.raises(ValueError, match="float metres"):
        detect(net, color, depth.astype(np.uint16))
    with pytest.raises(ValueError, match="differ in size"):
        detect(net, color, depth[:, :7])
    with pytest.raises(ValueError, match="scale"):
        detect(net, color, depth, scale=0.0)
    with pytest.raises(TypeError, match="unknown post-processing"):
        detect(net, color, depth, threshold=0.3)
    with pytest.raises(TypeError, match="SegmentationNet"):
        detect(torch.nn.Linear(2, 2), color, depth)
    rgb_only = tiny_net(inputs="rgb")
    assert detect(rgb_only, color, None).masks.shape[1:] == (8, 8)


def test_determinism():
    a, b = tiny_net(), tiny_net()
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    torch.manual_seed(1)
    c = SegmentationNet(a.config)
    assert not torch.equal(c.semantic_head[1].weight, a.semantic_head[1].weight)
    g = torch.Generator().manual_seed(3)
    color, depth = torch.rand(2, 3, 20, 28, generator=g), torch.rand(2, 20, 28, generator=g) + 0.5
    oa, ob = a(color, depth), b(color, depth)
    assert all(torch.equal(x, y) for x, y in zip(oa[:3], ob[:3]))


def test_checkpoint_round_trip(tmp_path):
    net = tiny_net(inputs="rgb", encoder_depths=(1, 2, 1))
    save_checkpoint(tmp_path / "seg.pt", net, net.config, "segmentation")
    again, _ = build_from_checkpoint(tmp_path / "seg.pt", {"segmentation": SegmentationNet})
    assert again.config == net.config and again.config.encoder_depths == (1, 2, 1)
    color = torch.rand(1, 3, 16, 16)
    net.eval()
    with torch.no_grad():
        assert torch.equal(again(color, None).semantic, net(color, None).semantic)
