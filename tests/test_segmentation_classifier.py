"""The segmenter's per-instance classifier (docs/networks.md, Segmentation, "Instance
classifier"): crop geometry and encoding, the height channel's stride-4 plane, the crop
dataset, overfitting fixture crops, the Segmenter relabelling and rescoring detections with
it, and the segment stage training it (classifier.pt, accuracy report, resume, categories)."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import default_collate

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose.data.crops import InstanceCropDataset, coarsen_mask  # noqa: E402
from drpose.data.shards import FrameDataset  # noqa: E402
from drpose.inference import SegmenterSpec  # noqa: E402
from drpose.models import MODEL_REGISTRY, CheckpointError, build_from_checkpoint, save_checkpoint  # noqa: E402
from drpose.models.segmentation import (RGB_MEAN, RGB_STD, CropClassifier, CropClassifierConfig,  # noqa: E402
                                        SegmentationConfig, SegmentationNet, SegmentationOutput, crop_boxes,
                                        detect, frame_height, frame_plane, instance_crops)
from drpose.models.segmentation.plane import height_above_plane  # noqa: E402
from drpose.segmenter import CLASSIFIER_KIND, SEGMENTATION_KIND, Segmenter, SegmenterInputError  # noqa: E402
from drpose.utils.config import ConfigError  # noqa: E402
from pipelines.config import load_pipeline_config  # noqa: E402
from pipelines.registry import build_registry  # noqa: E402
from pipelines.runner import run_stages, stage_status  # noqa: E402
from pipelines.stages import segment as segment_stage  # noqa: E402
from test_pipeline_stages import NOCS_CATS, Killed, kill_at_call, tiny_config, write_config  # noqa: E402
from test_segmentation_plane import tabletop  # noqa: E402

CATS = ["can", "camera", "mug"]  # the shard fixture's categories
pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_classifier(**kw) -> CropClassifier:
    torch.manual_seed(0)
    cfg = CropClassifierConfig.preset("small", num_categories=3, crop_size=32, stem_width=8, widths=(16, 32),
                                      depths=(1, 1), dropout=0.0, **kw)
    return CropClassifier(cfg)


def norm_rgb(rgb) -> torch.Tensor:
    return (torch.tensor(rgb) - torch.tensor(RGB_MEAN)) / torch.tensor(RGB_STD)


# ----------------------------------------------------------------------------- crop geometry
def square_frame(h=40, w=60, top=10, left=20, n=10):
    color = torch.zeros(3, h, w)
    color[:] = torch.tensor([0.2, 0.4, 0.6]).view(3, 1, 1)
    color[:, top:top + n, left:left + n] = torch.tensor([1.0, 0.5, 0.0]).view(3, 1, 1)
    depth = torch.full((h, w), 0.7)
    depth[top:top + n, left:left + n] = 0.5
    mask = torch.zeros(1, h, w, dtype=torch.bool)
    mask[0, top:top + n, left:left + n] = True
    return color, depth, mask


def ones_extent(x: torch.Tensor) -> tuple[int, int, int, int]:
    r, c = x.any(1).nonzero()[:, 0], x.any(0).nonzero()[:, 0]
    return int(r[0]), int(r[-1]), int(c[0]), int(c[-1])


def test_a_square_mask_lands_centred_with_the_margin():
    color, depth, mask = square_frame()
    # L = 10, side = 10 + 2 round(1.5) = 14 (the parity of L): 2 pixels of context each side
    assert crop_boxes(mask, 0.15).tolist() == [[8, 18, 14]]
    crop = instance_crops(color, depth, mask, 14, margin=0.15)[0]  # side == S: no resampling
    assert crop.shape == (5, 14, 14)
    assert ones_extent(crop[4] > 0) == (2, 11, 2, 11)
    up = instance_crops(color, depth, mask, 28, margin=0.15)[0]  # x2: the mask stays centred
    assert ones_extent(up[4] > 0) == (4, 23, 4, 23)
    # margin 0.5: side 20, the mask fills the central half
    assert crop_boxes(mask, 0.5).tolist() == [[5, 15, 20]]
    half = instance_crops(color, depth, mask, 20, margin=0.5)[0]
    assert ones_extent(half[4] > 0) == (5, 14, 5, 14) and half[4].sum() == 100
    # boxes_jitter: side x 2, centre moved by (0.5, -0.25) of the nominal 13-pixel side
    assert crop_boxes(mask, 0.15, torch.tensor([[0.5, -0.25, 2.0]])).tolist() == [[2 + 7, 12 - 3, 26]]


def test_crop_channel_values():
    color, depth, mask = square_frame()
    depth[8, 18] = 0.0  # a hole at the crop's top-left pixel (box [8, 18, 14])
    height = torch.where(mask[0], 0.05, 0.0)
    crop = instance_crops(color, depth, mask, 14, margin=0.15, height=height)[0]
    assert crop.shape == (6, 14, 14)
    inside, outside = crop[:, 7, 7], crop[:, 1, 5]
    torch.testing.assert_close(inside[:3], norm_rgb([1.0, 0.5, 0.0]))
    torch.testing.assert_close(outside[:3], norm_rgb([0.2, 0.4, 0.6]))
    # depth relative to the median under the mask (0.5 m), / 0.1 m; 0 at the hole
    assert inside[3] == pytest.approx(0.0, abs=1e-6) and outside[3] == pytest.approx(2.0, abs=1e-5)
    assert crop[3, 0, 0] == 0.0
    assert (inside[4], outside[4]) == (1.0, 0.0)
    assert inside[5] == pytest.approx(1.0) and outside[5] == 0.0  # 0.05 m / 0.05
    # depth_scale / height_scale
    other = instance_crops(color, depth, mask, 14, margin=0.15, height=height, depth_scale=0.2, height_scale=0.1)[0]
    assert other[3, 1, 5] == pytest.approx(1.0, abs=1e-5) and other[5, 7, 7] == pytest.approx(0.5)


def test_crops_at_the_border_are_padded_and_bad_input_is_rejected():
    color, depth, mask = square_frame(top=0, left=0)
    (y0, x0, side), = crop_boxes(mask, 0.15).tolist()
    assert (y0, x0, side) == (-2, -2, 14)
    crop = instance_crops(color, depth, mask, 14, margin=0.15)[0]
    # rows/columns 0-1 lie outside the frame: mean colour (0), a hole (0), no mask
    assert crop[:, :2].abs().max() == 0 and crop[:, :, :2].abs().max() == 0
    assert ones_extent(crop[4] > 0) == (2, 11, 2, 11)
    torch.testing.assert_close(crop[:3, 12, 12], norm_rgb([0.2, 0.4, 0.6]))
    # uint8 colour gives the same crop as float colour
    u8 = (color * 255).round().to(torch.uint8)
    torch.testing.assert_close(instance_crops(u8, depth, mask, 14), instance_crops(u8.float() / 255, depth, mask, 14))
    two = torch.cat([mask, torch.zeros_like(mask)])
    with pytest.raises(ValueError, match="mask 1 of 2 is empty"):
        instance_crops(color, depth, two, 14)
    with pytest.raises(ValueError, match=r"masks must have shape \(K, 40, 60\)"):
        instance_crops(color, depth, mask[:, :20], 14)
    with pytest.raises(ValueError, match="boxes_jitter must have shape"):
        instance_crops(color, depth, mask, 14, boxes_jitter=torch.zeros(2, 3))
    assert instance_crops(color, depth, mask[:0], 14).shape == (0, 5, 14, 14)


def test_the_stride_4_plane_gives_the_full_resolution_height():
    """frame_plane fits every 4th pixel and maps the plane back to full-resolution pixels
    exactly: the height matches the full-resolution fit's."""
    z, box = tabletop(h=120, w=160)
    z = z.float()
    ours, full = frame_height(z), height_above_plane(z[None])[0]
    assert (ours - full).abs().max() < 2e-4
    assert torch.allclose(ours[box], torch.full_like(ours[box], 0.08), atol=2e-3)
    coeffs, found = frame_plane(z)
    assert found and coeffs.dtype == torch.float64
    assert not frame_plane(torch.zeros(120, 160))[1] and frame_height(torch.zeros(120, 160)).abs().max() == 0


# ----------------------------------------------------------------------------- dataset
@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("cropfix") / "train"
    shardfixture.make_dataset(root, num_frames=4, frames_per_shard=2, width=160, height=120, seed=4)
    return root


def test_dataset_samples_match_crops_of_the_whole_frame(fixture_root):
    ds = InstanceCropDataset([fixture_root], CATS, crop_size=32, margin=0.15, seed=0, min_pixels=1)
    frames = FrameDataset(fixture_root, load_color=True)
    assert len(ds) == sum(len(frames[i]["instances"]["index"]) for i in range(len(frames)))
    assert sum(ds.category_counts().values()) == len(ds) and ds.skipped == {c: 0 for c in CATS}
    shard_frames = {}
    for i in range(len(frames)):
        fr = frames[i]
        shard_frames[(fr["shard"], fr["shard_frame"])] = fr
    for i in range(len(ds)):
        where, s = ds.describe(i), ds[i]
        fr = shard_frames[(Path(where["shard"]).name, where["frame"])]
        mask = (fr["mask"] == where["instance"])[None]
        want = instance_crops(fr["color"].permute(2, 0, 1), fr["depth"], mask, 32, margin=0.15,
                              height=frame_height(fr["depth"]))[0]
        torch.testing.assert_close(s["crop"], want)  # the window the dataset reads = the whole frame
        assert s["label"].dtype == torch.int64 and CATS[int(s["label"])] == where["category"]
    # min_pixels skips (and counts) small instances
    smallest = min(int(v) for i in range(len(frames)) for v in frames[i]["instances"]["visible_pixels"])
    frames.close()
    fewer = InstanceCropDataset([fixture_root], CATS, min_pixels=smallest + 1)
    assert len(fewer) < len(ds) and sum(fewer.skipped.values()) == len(ds) - len(fewer)


def test_dataset_augmentation_is_seeded_per_epoch_and_cached_identically(fixture_root):
    kw = dict(crop_size=32, augment=True, seed=3, noise_prob=0.5)
    a = InstanceCropDataset([fixture_root], CATS, **kw)
    b = InstanceCropDataset([fixture_root], CATS, cache_mb=64, **kw)
    plain = InstanceCropDataset([fixture_root], CATS, crop_size=32, seed=3)
    for epoch in (0, 1):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        for i in range(len(a)):
            torch.testing.assert_close(a[i]["crop"], b[i]["crop"], rtol=0, atol=0)  # cached = read
    assert len(b._cache) == len(b)
    a.set_epoch(0)
    first = [a[i]["crop"] for i in range(len(a))]
    a.set_epoch(1)
    assert not any(torch.equal(x, a[i]["crop"]) for i, x in enumerate(first))
    assert not any(torch.equal(x, plain[i]["crop"]) for i, x in enumerate(first))
    # the mask coarsening: thin parts go, the bulk stays
    m = torch.zeros(16, 16)
    m[4:12, 4:12] = 1
    m[0:16, 14] = 1
    c = coarsen_mask(m, 1, 0.5)
    assert c[6:10, 6:10].all() and c[:, 14].sum() == 0 and torch.equal(coarsen_mask(m, 0, 0.5), m)


def test_classifier_overfits_fixture_crops_and_round_trips(fixture_root, tmp_path):
    ds = InstanceCropDataset([fixture_root], CATS, crop_size=32, seed=0)
    batch = default_collate([ds[i] for i in range(len(ds))])
    assert len(set(batch["label"].tolist())) == 3
    net = tiny_classifier()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(40):
        loss = segment_stage.classifier_terms(net, batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    assert segment_stage.classifier_terms(net, batch)["accuracy"] == 1.0
    save_checkpoint(tmp_path / "classifier.pt", net, net.config, CLASSIFIER_KIND, extra={"categories": CATS})
    again, ckpt = build_from_checkpoint(tmp_path / "classifier.pt", MODEL_REGISTRY, kind=CLASSIFIER_KIND)
    assert isinstance(again, CropClassifier) and ckpt["extra"]["categories"] == CATS
    torch.testing.assert_close(again(batch["crop"]), net(batch["crop"]))
    with pytest.raises(ValueError, match=r"crops must have shape \(B, 6, S, S\)"):
        net(batch["crop"][:, :5])


def test_config_presets():
    small, paper = CropClassifierConfig.preset("small"), CropClassifierConfig.preset("paper")
    assert small.in_channels == paper.in_channels == 6 and small.crop_size == 64
    assert CropClassifierConfig.preset("small", use_height=False).in_channels == 5
    n = lambda c: sum(p.numel() for p in CropClassifier(c).parameters())  # noqa: E731
    assert n(small) < n(paper)
    with pytest.raises(ConfigError, match="widths"):
        CropClassifierConfig.preset("small", widths=(8, 16), depths=(1,))
    with pytest.raises(ConfigError, match="unknown preset"):
        CropClassifierConfig.preset("huge")


# ----------------------------------------------------------------------------- segmenter
H, W = 120, 160
A = (slice(20, 40), slice(20, 40))  # red square, semantic head sure it is category 1
B = (slice(60, 90), slice(100, 130))  # green square, semantic votes split between 1 and 2


class FakeNet(nn.Module):
    """Stands in for a SegmentationNet with fixed full-resolution outputs (stride 1)."""

    def __init__(self, inputs: str = "rgbd"):
        super().__init__()
        self.config = SegmentationConfig.preset("small", num_categories=3, min_area=1, inputs=inputs)
        self.anchor = nn.Parameter(torch.zeros(1))  # detect() reads the device from it
        sem = torch.zeros(4, H, W)
        sem[0] = 5.0
        sem[(slice(None), *A)] = torch.tensor([0.0, 5.0, 0.0, 0.0]).view(4, 1, 1)
        sem[(slice(None), *B)] = torch.tensor([0.0, 3.0, 3.0, 0.0]).view(4, 1, 1)
        center = torch.zeros(H, W)
        center[30, 30], center[75, 115] = 0.9, 0.5
        self.out = SegmentationOutput(sem[None], center[None, None], torch.zeros(1, 2, H, W), stride=1,
                                      input_size=(H, W))

    def forward(self, color, depth=None):
        return self.out


class ForcedClassifier(CropClassifier):
    """Logits = (mean red - green normalised colour under the crop's mask) x gain x [1, 0, -1]
    + ``bias``: red instances are cans, green ones mugs; gain 0 gives softmax(bias) for all."""

    def __init__(self, gain: float = 2.0, bias=(0.0, 0.0, 0.0), num_categories: int = 3):
        super().__init__(CropClassifierConfig.preset("small", num_categories=num_categories, crop_size=32,
                                                     widths=(8,), depths=(1,), stem_width=8))
        self.gain, self.bias = gain, torch.tensor(bias)

    def forward(self, crops):
        m = crops[:, 4]
        rg = ((crops[:, 0] - crops[:, 1]) * m).sum((1, 2)) / m.sum((1, 2))
        return rg[:, None] * self.gain * torch.tensor([1.0, 0.0, -1.0]) + self.bias


def fake_frame():
    color = np.full((H, W, 3), 90, np.uint8)
    color[A] = (230, 20, 20)
    color[B] = (20, 230, 20)
    depth = np.full((H, W), 0.8, np.float32)
    depth[A] = depth[B] = 0.72
    return color, depth


def test_segmenter_relabels_and_rescores_with_the_classifier():
    spec = SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.3)
    color, depth = fake_frame()
    net = FakeNet()
    # without a classifier: the net's own classes; B's split votes halve its score (0.5 x 0.49)
    old = Segmenter(net, CATS, spec)(color, depth)
    assert old.class_ids.tolist() == [1] and old.masks[0][A].all() and old.masks[0].sum() == 400
    assert old.scores[0] == pytest.approx(0.9 * np.exp(5) / (np.exp(5) + 3), rel=1e-5)
    # with one: A (red) -> can, B (green) -> mug, score = class-agnostic score x probability
    seg = Segmenter(net, CATS, spec, classifier=ForcedClassifier())
    agnostic = detect(net, color, depth, agnostic=True, min_area=1, score_threshold=0.0)
    assert agnostic.scores.tolist() == pytest.approx([0.9 * (1 - 1 / (np.exp(5) + 3)),
                                                      0.5 * (1 - 1 / (2 * np.exp(3) + 2))], rel=1e-5)
    d = seg(color, depth)
    assert d.class_ids.tolist() == [1, 3]
    assert d.masks[0][A].all() and d.masks[1][B].all() and d.masks.sum(axis=0).max() == 1
    assert np.array_equal(d.masks, agnostic.masks)
    assert np.all(d.scores < agnostic.scores) and np.all(d.scores > 0.95 * agnostic.scores)
    # a doubtful classifier: p(camera) = 0.8 for both; B (0.49 x 0.8 = 0.39) drops at 0.45
    doubt = Segmenter(net, CATS, spec, classifier=ForcedClassifier(gain=0.0, bias=(0.0, np.log(8.0), 0.0)))
    d = doubt(color, depth)
    assert d.class_ids.tolist() == [2, 2] and d.scores == pytest.approx(agnostic.scores * 0.8, rel=1e-5)
    d = doubt(color, depth, score_threshold=0.45)
    assert d.class_ids.tolist() == [2] and d.masks[0][A].all() and d.scores[0] == pytest.approx(0.715, abs=1e-3)
    # the classifier needs colour and depth; category counts must agree
    with pytest.raises(SegmenterInputError, match="instance classifier reads colour and depth"):
        Segmenter(FakeNet("depth"), CATS, spec, classifier=ForcedClassifier())(None, depth)
    with pytest.raises(SegmenterInputError, match="instance classifier has 2 categories, the run 3"):
        Segmenter(FakeNet(), CATS, spec, classifier=ForcedClassifier(num_categories=2))


def test_segmenter_from_checkpoint_loads_classifier_pt_when_present(tmp_path):
    spec = SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.1)
    torch.manual_seed(0)
    net = SegmentationNet(SegmentationConfig.preset("small", num_categories=3, stem_width=8,
                                                    encoder_widths=(8, 16, 16), aspp_width=8, decoder_width=8,
                                                    skip_widths=(8, 8), head_width=8, instance_head_width=8,
                                                    instance_decoder_width=8, instance_skip_widths=(8, 8)))
    save_checkpoint(tmp_path / "model.pt", net, net.config, SEGMENTATION_KIND, extra={"categories": CATS})
    old = Segmenter.from_checkpoint(tmp_path / "model.pt", CATS, spec)
    assert old.classifier is None  # a run from before the classifier: unchanged behaviour
    clf = tiny_classifier()
    save_checkpoint(tmp_path / "classifier.pt", clf, clf.config, CLASSIFIER_KIND, extra={"categories": CATS})
    seg = Segmenter.from_checkpoint(tmp_path / "model.pt", CATS, spec)
    assert isinstance(seg.classifier, CropClassifier) and not seg.classifier.training
    for k, v in clf.state_dict().items():
        assert torch.equal(seg.classifier.state_dict()[k], v), k
    save_checkpoint(tmp_path / "classifier.pt", clf, clf.config, CLASSIFIER_KIND,
                    extra={"categories": ["can", "mug", "camera"]})
    with pytest.raises(CheckpointError, match=r"classifier\.pt: trained for categories \['can', 'mug', 'camera'\]"):
        Segmenter.from_checkpoint(tmp_path / "model.pt", CATS, spec)


# ----------------------------------------------------------------------------- the stage
@pytest.fixture(scope="module")
def clf_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("clfstage")
    cfg = tiny_config(NOCS_CATS, steps=4)
    path = write_config(d / "tiny.yaml", cfg)
    run = d / "runs" / "tiny"
    run_stages(load_pipeline_config(path), run, ["data", "segment"], registry=build_registry(progress=False))
    return path, run


def test_segment_stage_trains_the_classifier_and_resumes_it(clf_run, monkeypatch):
    path, run = clf_run
    cfg = load_pipeline_config(path)
    names = [c["name"] for c in NOCS_CATS]
    seg_dir = run / "segment"
    for f in ("model.pt", "classifier.pt", "classifier/last.pt", "last.pt", "metrics.json"):
        assert (seg_dir / f).is_file(), f
    clf, ckpt = build_from_checkpoint(seg_dir / "classifier.pt", MODEL_REGISTRY, kind=CLASSIFIER_KIND)
    assert ckpt["extra"]["categories"] == names and ckpt["extra"]["step"] == 20
    assert clf.config.crop_size == cfg.segment.classifier.crop_size == 32
    assert torch.load(seg_dir / "last.pt", weights_only=True)["state"]["step"] == 4  # the net's, untouched
    metrics = json.loads((seg_dir / "metrics.json").read_text())
    val = metrics["classifier"]["val"]
    # ci.yaml's classifier has the background class (its confusion matrix's last row and column)
    assert set(val["per_category"]) == set(names) | {"background"} and 0.0 <= val["accuracy"] <= 1.0
    assert val["instances"] == sum(v["instances"] for v in val["per_category"].values()) > 0
    assert np.array(val["confusion"]).sum() == val["instances"]
    assert metrics["classifier"]["train"]["step"] == 20 and set(metrics["mask_ap"]) >= {"AP", "AP50"}
    done = json.loads((seg_dir / "DONE.json").read_text())["summary"]
    assert done["classifier_accuracy"] == val["accuracy"] and done["steps"] == 4
    straight = torch.load(seg_dir / "classifier.pt", weights_only=True)["state_dict"]
    net_straight = torch.load(seg_dir / "model.pt", weights_only=True)["state_dict"]

    # killed in the classifier's training after its step-10 checkpoint: both resume
    real = kill_at_call(monkeypatch, segment_stage, "classifier_terms", 15)
    with pytest.raises(Killed):
        run_stages(cfg, run, ["segment"], force=["segment"], registry=build_registry(progress=False))
    assert stage_status(run, cfg)["segment"] == "partial"
    assert torch.load(seg_dir / "classifier" / "last.pt", weights_only=True)["state"]["step"] == 10
    monkeypatch.setattr(segment_stage, "classifier_terms", real)
    assert run_stages(cfg, run, ["segment"], registry=build_registry(progress=False)) == {"segment": "ran"}
    metrics = json.loads((seg_dir / "metrics.json").read_text())
    assert metrics["classifier"]["train"]["resumed_from"] == 10 and metrics["train"]["resumed_from"] == 4
    resumed = torch.load(seg_dir / "classifier.pt", weights_only=True)["state_dict"]
    for k in straight:
        assert torch.equal(straight[k], resumed[k]), k
    net_resumed = torch.load(seg_dir / "model.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(net_straight[k], net_resumed[k]) for k in net_straight)

    # the estimator's path: a classifier.pt of other categories is an error naming it
    spec = segment_stage.segmenter_spec(cfg)
    assert Segmenter.from_checkpoint(seg_dir / "model.pt", names, spec).classifier is not None
    ck = torch.load(seg_dir / "classifier.pt", weights_only=True)
    ck["extra"]["categories"] = names[::-1]
    torch.save(ck, seg_dir / "classifier.pt")
    with pytest.raises(CheckpointError, match=r"segment/classifier\.pt: trained for categories"):
        Segmenter.from_checkpoint(seg_dir / "model.pt", names, spec)


def test_classifier_config_errors_name_the_key(tmp_path):
    raw = tiny_config(NOCS_CATS)
    raw["segment"]["classifier"]["cropsize"] = 48
    with pytest.raises(ConfigError, match=r"segment\.classifier\.cropsize: unknown key"):
        load_pipeline_config(write_config(tmp_path / "a.yaml", raw))
    raw = tiny_config(NOCS_CATS)
    raw["segment"]["classifier"]["model"]["overrides"]["widths"] = [8]
    with pytest.raises(ConfigError, match=r"segment\.classifier\.model\.overrides"):
        segment_stage.network_config(load_pipeline_config(write_config(tmp_path / "b.yaml", raw)))
    raw = tiny_config(NOCS_CATS)
    raw["segment"]["classifier"]["model"]["overrides"]["crop_size"] = 48
    with pytest.raises(ConfigError, match=r"crop_size: set to 48, but the stage needs 32"):
        segment_stage.classifier_config(load_pipeline_config(write_config(tmp_path / "c.yaml", raw)))
    raw = tiny_config(NOCS_CATS)
    raw["segment"]["classifier"]["train"] = {"steps": 7}  # merged over the default recipe
    cfg = load_pipeline_config(write_config(tmp_path / "d.yaml", raw))
    assert cfg.segment.classifier.train.steps == 7 and cfg.segment.classifier.train.lr == 1e-3
