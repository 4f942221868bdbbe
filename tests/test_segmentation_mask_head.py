"""The instance classifier's mask head (docs/networks.md, Segmentation, "Instance classifier"):
pasting crop-resolution masks back into the frame, one owner per pixel, the head's shapes,
its exact-mask targets in the crop dataset, that it learns to redraw coarsened masks, the
Segmenter using it, and the segment stage training it."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

from drpose.data.crops import InstanceCropDataset  # noqa: E402
from drpose.inference import SegmenterSpec  # noqa: E402
from drpose.models import MODEL_REGISTRY, build_from_checkpoint  # noqa: E402
from drpose.models.segmentation import CropClassifier, CropClassifierConfig, crop_boxes, paste_masks  # noqa: E402
from drpose.segmenter import CLASSIFIER_KIND, Segmenter, disjoint_masks  # noqa: E402
from pipelines.config import load_pipeline_config  # noqa: E402
from pipelines.registry import build_registry  # noqa: E402
from pipelines.runner import run_stages  # noqa: E402
from pipelines.stages import segment as segment_stage  # noqa: E402
from test_pipeline_stages import NOCS_CATS, tiny_config, write_config  # noqa: E402
# fixture_root: the classifier tests' shard fixture (4 frames of 160x120), shared
from test_segmentation_classifier import A, B, CATS, H, W, FakeNet, fake_frame, fixture_root  # noqa: E402,F401

pytestmark = pytest.mark.usefixtures("one_thread")


def head_classifier(**kw) -> CropClassifier:
    torch.manual_seed(0)
    cfg = CropClassifierConfig.preset("small", num_categories=3, crop_size=32, stem_width=8, widths=(16, 32, 32),
                                      depths=(1, 1, 1), dropout=0.0, mask_head=True, mask_width=16, **kw)
    return CropClassifier(cfg)


def iou(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.bool(), b.bool()
    return float((a & b).sum()) / max(float((a | b).sum()), 1.0)


# ----------------------------------------------------------------------------- geometry
def test_paste_masks_fills_each_box_and_nothing_else():
    masks = torch.zeros(2, 50, 60, dtype=torch.bool)
    masks[0, 10:20, 5:25] = True
    masks[1, 40:50, 50:60] = True  # at the corner: its box reaches outside the frame
    boxes = crop_boxes(masks, 0.15)
    logits = torch.full((2, 16, 16), -8.0)
    logits[0] = 8.0
    logits[1, 4:12, 4:12] = 8.0  # the middle half of the box
    prob = paste_masks(logits, boxes, (50, 60))
    assert prob.shape == (2, 50, 60) and prob.dtype == torch.float32
    y0, x0, side = boxes[0].tolist()
    inside = torch.zeros(50, 60, dtype=torch.bool)
    inside[max(y0, 0):y0 + side, max(x0, 0):x0 + side] = True
    assert bool((prob[0][inside] > 0.99).all()) and bool((prob[0][~inside] == 0).all())
    # the second box's middle half, cut at the frame's edge, at half-pixel centres
    y0, x0, side = boxes[1].tolist()
    on = prob[1] > 0.5
    rows, cols = on.any(1).nonzero()[:, 0], on.any(0).nonzero()[:, 0]
    assert int(rows[0]) == y0 + side // 4 and int(cols[0]) == x0 + side // 4
    assert int(rows[-1]) == min(y0 + 3 * side // 4, 50) - 1 and int(cols[-1]) == min(x0 + 3 * side // 4, 60) - 1
    with pytest.raises(ValueError, match="disagree"):
        paste_masks(logits, boxes[:1], (50, 60))


def test_disjoint_masks_give_each_pixel_to_the_surest_instance():
    prob = np.zeros((3, 4, 5), np.float32)
    prob[0, :, :3] = 0.9
    prob[1, :, 2:] = 0.8  # overlaps instance 0 in column 2: 0 keeps it
    prob[2, 0, 4] = 0.95  # wins one pixel of instance 1
    prob[1, 3, 4] = 0.4  # under the threshold: nobody's
    m = disjoint_masks(prob)
    assert m.dtype == bool and m.sum(axis=0).max() == 1
    assert m[0].sum() == 12 and m[0][:, :3].all()
    assert m[2].sum() == 1 and m[2, 0, 4]
    assert m[1].sum() == 6 and not m[1, 3, 4] and not m[1, 0, 4] and not m[1][:, 2].any()
    assert disjoint_masks(np.zeros((0, 4, 5))).shape == (0, 4, 5)
    # ties go to the lower index
    assert disjoint_masks(np.full((2, 1, 1), 0.7))[:, 0, 0].tolist() == [True, False]


# ----------------------------------------------------------------------------- the head
def test_mask_head_shapes_and_classes_unchanged_by_it():
    net = head_classifier(background=True).eval()
    x = torch.randn(5, net.config.in_channels, 32, 32)
    logits, masks = net(x, with_masks=True)
    assert logits.shape == (5, 4) and masks.shape == (5, 32, 32)
    torch.testing.assert_close(net(x), logits)  # the class logits do not depend on the flag
    # other crop sizes work: the top-down path follows the features' sizes
    assert net(torch.randn(2, net.config.in_channels, 40, 40), with_masks=True)[1].shape == (2, 40, 40)
    plain = CropClassifier(CropClassifierConfig.preset("small", num_categories=3, crop_size=32))
    with pytest.raises(ValueError, match="no mask head"):
        plain(x, with_masks=True)
    # without the head the state dict is the classifier's as before (old classifier.pt files load)
    assert not any(k.startswith("mask_") for k in plain.state_dict())


def test_dataset_mask_targets_are_the_exact_masks(fixture_root):
    plain = InstanceCropDataset([fixture_root], CATS, crop_size=32, seed=0)
    exact = InstanceCropDataset([fixture_root], CATS, crop_size=32, seed=0, mask_targets=True)
    assert "mask" not in plain[0]
    for i in range(len(exact)):
        s = exact[i]
        torch.testing.assert_close(s["crop"], plain[i]["crop"])  # the flag changes no input
        assert s["mask"].shape == (32, 32) and torch.equal(s["mask"], s["crop"][4])
    jit = InstanceCropDataset([fixture_root], CATS, crop_size=32, seed=0, augment=True, mask_jitter=1.0,
                              mask_targets=True)
    coarsened = 0
    for i in range(len(jit)):
        s = jit[i]
        assert set(s["mask"].unique().tolist()) <= {0.0, 1.0}
        coarsened += int(not torch.equal(s["mask"], s["crop"][4]))
    assert coarsened >= len(jit) // 2  # the input mask is coarsened, the target is not


def test_the_head_learns_to_redraw_coarsened_masks(fixture_root):
    ds = InstanceCropDataset([fixture_root], CATS, crop_size=32, seed=1, augment=True, mask_jitter=1.0,
                             color_jitter=None, mask_targets=True)
    batch = default_collate([ds[i] for i in range(len(ds))])
    given = np.mean([iou(c[4] > 0.5, m > 0.5) for c, m in zip(batch["crop"], batch["mask"])])
    net = head_classifier()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(120):
        terms = segment_stage.classifier_terms(net, batch)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    net.eval()
    terms = segment_stage.classifier_terms(net, batch)
    assert set(terms) == {"loss", "cross_entropy", "mask", "accuracy"}
    _, masks = net(batch["crop"], with_masks=True)
    redrawn = np.mean([iou(p > 0, m > 0.5) for p, m in zip(masks, batch["mask"])])
    assert redrawn > given + 0.05 and redrawn > 0.85, (given, redrawn)
    # background samples carry no mask loss: a batch of them only has the cross-entropy
    bg = {"crop": batch["crop"], "label": torch.full_like(batch["label"], 3), "mask": batch["mask"]}
    bg_net = head_classifier(background=True)
    t = segment_stage.classifier_terms(bg_net, bg)
    assert float(t["mask"]) == 0.0 and float(t["loss"].detach()) == pytest.approx(float(t["cross_entropy"]))


# ----------------------------------------------------------------------------- segmenter
class BoxMaskClassifier(CropClassifier):
    """Names every instance a can; its mask logits are +8 on the crop's central ``keep`` share
    (rows and columns) and -8 elsewhere, or -8 everywhere for crops whose red is under 0."""

    def __init__(self, keep: float):
        super().__init__(CropClassifierConfig.preset("small", num_categories=3, crop_size=32, widths=(8,),
                                                     depths=(1,), stem_width=8, mask_head=True))
        self.keep = keep

    def forward(self, crops, with_masks=False):
        logits = torch.tensor([5.0, 0.0, 0.0]).expand(len(crops), 3)
        if not with_masks:
            return logits
        s = crops.shape[-1]
        lo, hi = round(s * (1 - self.keep) / 2), round(s * (1 + self.keep) / 2)
        m = torch.full((len(crops), s, s), -8.0)
        m[:, lo:hi, lo:hi] = 8.0
        red = ((crops[:, 0] - crops[:, 1]) * crops[:, 4]).sum((1, 2)) > 0
        m[~red] = -8.0
        return logits, m


def test_segmenter_pastes_the_heads_masks_disjoint_and_drops_empty_ones():
    spec = SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.0)
    color, depth = fake_frame()
    net = FakeNet()
    plain = Segmenter(net, CATS, spec)(color, depth)
    d = Segmenter(net, CATS, spec, classifier=BoxMaskClassifier(keep=1.0))(color, depth)
    # A (red) keeps a mask: its whole crop box; B (green) is redrawn empty and dropped
    assert len(d) == 1 and d.class_ids.tolist() == [1]
    box = crop_boxes(torch.from_numpy(plain.masks[:1]), 0.15)[0].tolist()
    y0, x0, side = box
    want = np.zeros((H, W), bool)
    want[max(y0, 0):y0 + side, max(x0, 0):x0 + side] = True
    assert np.array_equal(d.masks[0], want) and d.masks[0][A].all()
    # a head that keeps the middle half of the crop: smaller than the proposal, inside it
    half = Segmenter(net, CATS, spec, classifier=BoxMaskClassifier(keep=0.5))(color, depth)
    assert 0 < half.masks[0].sum() < plain.masks[0].sum() and not (half.masks[0] & ~want).any()
    assert not half.masks[0][B].any()


# ----------------------------------------------------------------------------- the stage
def test_segment_stage_trains_the_mask_head(tmp_path):
    raw = tiny_config(NOCS_CATS, steps=2)
    raw["segment"]["classifier"].update(refine_masks=True, mask_weight=0.5)
    raw["segment"]["classifier"]["train"] = {**raw["segment"]["classifier"]["train"], "steps": 4}
    cfg = load_pipeline_config(write_config(tmp_path / "tiny.yaml", raw))
    run = tmp_path / "runs" / "tiny"
    run_stages(cfg, run, ["data", "segment"], registry=build_registry(progress=False))
    clf, ckpt = build_from_checkpoint(run / "segment" / "classifier.pt", MODEL_REGISTRY, kind=CLASSIFIER_KIND)
    assert clf.config.mask_head and ckpt["extra"]["step"] == 4
    metrics = json.loads((run / "segment" / "metrics.json").read_text())
    assert {"mask", "cross_entropy"} <= set(metrics["classifier"]["train"]["last_val"])
    logged = [json.loads(x) for x in (run / "segment" / "log.jsonl").read_text().splitlines()]
    assert any(r["event"] == "classifier_train" and "mask" in r for r in logged)
    assert set(metrics["mask_ap"]) >= {"AP", "AP50", "AP75"}
    spec = segment_stage.segmenter_spec(cfg)
    seg = Segmenter.from_checkpoint(run / "segment" / "model.pt", [c["name"] for c in NOCS_CATS], spec)
    assert seg.classifier.config.mask_head
