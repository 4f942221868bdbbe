"""The segment stage and the segmenter around it: overfitting to mask AP50 = 100 through the same
path the stage reports with, detection-to-GT matching, the segmenter's edge cases, resume and
staleness of the stage."""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch.utils.data import default_collate

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose.data.segmentation import SegmentationDataset  # noqa: E402
from drpose.inference import SegmenterSpec  # noqa: E402
from drpose.models import CheckpointError, save_checkpoint  # noqa: E402
from drpose.models.segmentation import SegmentationConfig, SegmentationNet  # noqa: E402
from drpose.segmenter import SEGMENTATION_KIND, Segmenter, SegmenterInputError  # noqa: E402
from pipelines.config import load_pipeline_config  # noqa: E402
from pipelines.curves import loop_curves, read_log  # noqa: E402
from pipelines.registry import build_registry  # noqa: E402
from pipelines.runner import run_stages, stage_status  # noqa: E402
from pipelines.stages import segment as segment_stage  # noqa: E402
from pipelines.stages.evaluate import _match_masks  # noqa: E402
from test_pipeline_stages import Killed, NOCS_CATS, kill_at_call, tiny_config, write_config  # noqa: E402

CATS = ["can", "camera", "mug"]  # the shard fixture's categories
H, W = 120, 160
pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_net(**kw) -> SegmentationNet:
    torch.manual_seed(0)
    cfg = SegmentationConfig.preset("small", num_categories=3, stem_width=8, encoder_widths=(16, 24, 32),
                                    aspp_width=16, decoder_width=24, skip_widths=(8, 8), head_width=16,
                                    instance_head_width=16, center_sigma=3.0, min_area=4, **kw)
    return SegmentationNet(cfg)


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("segfix") / "train"
    shardfixture.make_dataset(root, num_frames=2, frames_per_shard=2, width=W, height=H, seed=4)
    return root


# ----------------------------------------------------------------------------- overfit
@pytest.mark.parametrize("other", [False, True])
def test_overfit_a_few_frames_to_mask_ap50_100(fixture_root, tmp_path, other):
    """Two frames, the stage's loss and its report path (Segmenter -> COCO files -> pycocotools);
    with ``other`` the fixture's distractor is a class of its own, learned and then dropped."""
    ds = SegmentationDataset([fixture_root], categories=CATS, size=(H, W), scale=1.0, other_objects=other)
    batch = default_collate([ds[i] for i in range(len(ds))])
    assert bool((batch["semantic"] == len(CATS) + 1).any()) == other  # the fixture has a distractor
    net = tiny_net(other_class=other)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(250):
        loss = segment_stage.segmentation_terms(net, batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    seg = Segmenter(net, CATS, SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.05))
    ap = segment_stage.mask_report(seg, fixture_root, CATS, tmp_path, max_frames=2, progress=False)
    assert ap["AP50"] == pytest.approx(100.0), ap
    assert ap["gt_instances"] >= 3 and (tmp_path / "val_detections.json").is_file()
    assert (tmp_path / "val_preview.png").is_file()
    from pycocotools.coco import COCO

    COCO(str(tmp_path / "val_gt_instances.json"))  # valid COCO


# ----------------------------------------------------------------------------- matching
def test_match_masks_pairs_same_class_by_score_at_iou_half():
    gt = np.zeros((2, 10, 10), bool)
    gt[0, :5, :5] = True  # class 1
    gt[1, 5:, 5:] = True  # class 2
    det = np.zeros((4, 10, 10), bool)
    det[0, :5, :4] = True  # IoU 0.8 with gt 0, class 1
    det[1, :5, :5] = True  # IoU 1 with gt 0, class 1, lower score: gt 0 is taken
    det[2, 5:, 5:] = True  # exact gt 1, but class 1: no pair
    det[3, 5:, 7:] = True  # IoU 0.6 with gt 1, class 2
    pairs = _match_masks(det, np.array([1, 1, 1, 2]), np.array([0.9, 0.5, 0.99, 0.3]), gt, np.array([1, 2]))
    assert pairs == {0: 0, 3: 1}
    det[3] = False
    det[3, 5:, 8:] = True  # IoU 0.4 < 0.5
    assert _match_masks(det, np.array([1, 1, 1, 2]), np.array([0.9, 0.5, 0.99, 0.3]), gt,
                        np.array([1, 2])) == {0: 0}
    assert _match_masks(det[:0], np.zeros(0, np.int64), np.zeros(0), gt, np.array([1, 2])) == {}


# ----------------------------------------------------------------------------- segmenter edge cases
def _quiet_net() -> SegmentationNet:
    """A net whose centre head never fires: every frame has no detection."""
    net = tiny_net()
    with torch.no_grad():
        last = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.out_channels == 1][-1]
        last.weight.zero_()
        last.bias.fill_(-10.0)
    return net


def test_segmenter_edge_cases(tmp_path):
    spec = SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.1)
    color = np.full((H, W, 3), 80, np.uint8)
    depth = np.full((H, W), 0.8, np.float32)
    seg = Segmenter(_quiet_net(), CATS, spec)
    d = seg(color, depth)  # a frame with no objects: no detections, not an error
    assert len(d) == 0 and d.masks.shape == (0, H, W) and d.class_ids.dtype == np.int64
    assert len(seg(color, np.zeros((H, W), np.float32))) == 0  # all-zero depth: the RGB-D net runs on colour
    with pytest.warns(UserWarning, match=r"frame size 320x240 differs from the training frames' 160x120"):
        big = seg(np.full((240, 320, 3), 80, np.uint8), np.full((240, 320), 0.8, np.float32))
    assert big.masks.shape == (0, 240, 320)
    assert seg.frame_scale(240, 320) == pytest.approx(0.5)  # back to the training pixel size
    with pytest.raises(SegmenterInputError, match=r"frame size 160x160 has another aspect ratio .*160x120"):
        seg(np.zeros((160, 160, 3), np.uint8), np.ones((160, 160), np.float32))
    with pytest.raises(SegmenterInputError, match="uint8"):
        seg(color.astype(np.float32), depth)
    with pytest.raises(SegmenterInputError, match="reads depth"):
        seg(color, None)
    depth_only = Segmenter(tiny_net(inputs="depth"), CATS, spec)
    with pytest.raises(SegmenterInputError, match="depth-only segmenter"):
        depth_only(None, np.zeros((H, W), np.float32))
    with pytest.raises(SegmenterInputError, match="3 categories, the run 2"):
        Segmenter(tiny_net(), ["can", "mug"], spec)
    # a checkpoint trained for other categories than the run's
    net = tiny_net()
    save_checkpoint(tmp_path / "model.pt", net, net.config, SEGMENTATION_KIND, extra={"categories": CATS})
    assert Segmenter.from_checkpoint(tmp_path / "model.pt", CATS, spec).categories == CATS
    with pytest.raises(CheckpointError, match=r"model\.pt: trained for categories \['can', 'camera', 'mug'\]"):
        Segmenter.from_checkpoint(tmp_path / "model.pt", ["can", "camera", "bowl"], spec)


# ----------------------------------------------------------------------------- the stage
@pytest.fixture(scope="module")
def seg_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("segstage")
    cfg = tiny_config(NOCS_CATS, steps=4)
    cfg["segment"]["train"].update(checkpoint_every=2)
    path = write_config(d / "tiny.yaml", cfg)
    run = d / "runs" / "tiny"
    run_stages(load_pipeline_config(path), run, ["data", "segment"], registry=build_registry(progress=False))
    return path, run


def test_segment_stage_outputs_resume_and_staleness(seg_run, monkeypatch, tmp_path):
    path, run = seg_run
    cfg = load_pipeline_config(path)
    metrics = yaml.safe_load((run / "segment" / "metrics.json").read_text())
    assert set(metrics["mask_ap"]) >= {"AP", "AP50", "AP75", "per_category", "files", "errors"}
    errors = metrics["mask_ap"]["errors"]  # every val GT instance gets one outcome
    assert sum(v["n"] for v in errors["gt"].values()) == errors["gt_instances"] > 0
    assert set(metrics["mask_ap"]["per_category"]) == {"bottle", "camera", "mug"}
    for f in ("model.pt", "val_gt_instances.json", "val_detections.json", "val_preview.png"):
        assert (run / "segment" / f).is_file(), f
    straight = torch.load(run / "segment" / "model.pt", weights_only=True)["state_dict"]

    # killed mid-run, resumed from its step-2 checkpoint: the same weights as the straight run
    real = kill_at_call(monkeypatch, segment_stage, "segmentation_loss", 4)
    with pytest.raises(Killed):
        run_stages(cfg, run, ["segment"], force=["segment"], registry=build_registry(progress=False))
    assert stage_status(run, cfg)["segment"] == "partial"
    monkeypatch.setattr(segment_stage, "segmentation_loss", real)
    assert run_stages(cfg, run, ["segment"], registry=build_registry(progress=False)) == {"segment": "ran"}
    resumed = torch.load(run / "segment" / "model.pt", weights_only=True)["state_dict"]
    for k in straight:
        assert torch.equal(straight[k], resumed[k]), k

    # an edit of the segment section makes segment (and evaluate) stale, nothing else
    raw = yaml.safe_load(path.read_text())
    raw["segment"]["scale_jitter"] = [0.9, 1.1]
    edited = load_pipeline_config(write_config(tmp_path / "tiny.yaml", raw))
    st = stage_status(run, edited)
    assert st["segment"] == "stale" and st["data"] == "done" and st["prior"] == "missing"


def _state(path: Path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


def _log_events(run: Path) -> list[str]:
    return [yaml.safe_load(line)["event"] for line in (run / "segment" / "log.jsonl").read_text().splitlines()]


def test_segment_rerun_reuses_the_net_when_only_the_classifier_changed(tmp_path):
    cfg = tiny_config(NOCS_CATS, steps=4)
    run = tmp_path / "runs" / "tiny"
    reg = build_registry(progress=False)
    run_stages(load_pipeline_config(write_config(tmp_path / "a" / "tiny.yaml", cfg)), run, ["data", "segment"],
               registry=reg)
    net0, clf0 = _state(run / "segment" / "model.pt"), _state(run / "segment" / "classifier.pt")
    val0 = yaml.safe_load((run / "segment" / "metrics.json").read_text())["val"]
    assert val0 is not None

    # the classifier's learning rate and the score threshold: the net is taken from segment.prev
    cfg["segment"]["classifier"]["train"]["lr"] = 3e-3
    cfg["segment"]["score_threshold"] = 0.2
    edited = load_pipeline_config(write_config(tmp_path / "b" / "tiny.yaml", cfg))
    assert stage_status(run, edited)["segment"] == "stale"
    assert run_stages(edited, run, ["segment"], registry=reg) == {"segment": "ran"}
    events = _log_events(run)
    assert "reuse_network" in events and events.count("train") == 2  # the net's copied records (steps 2, 4)
    assert events.index("start") < events.index("train") < events.index("classifier_train")
    net_curves = loop_curves(read_log(run / "segment" / "log.jsonl")[0], "")
    assert [r["step"] for r in net_curves.train] == [2, 4] and net_curves.val  # its curves as before
    net1, clf1 = _state(run / "segment" / "model.pt"), _state(run / "segment" / "classifier.pt")
    assert all(torch.equal(net0[k], net1[k]) for k in net0)
    assert any(not torch.equal(clf0[k], clf1[k]) for k in clf0)  # retrained with the new rate
    metrics = yaml.safe_load((run / "segment" / "metrics.json").read_text())
    assert metrics["val"] == val0 and metrics["mask_ap"] is not None
    done = yaml.safe_load((run / "segment" / "DONE.json").read_text())
    assert done["summary"]["network_reused"] is True and stage_status(run, edited)["segment"] == "done"

    assert "reuse_classifier" not in events

    # inference keys only (the classifier's two options): the classifier is taken too, and only
    # the report runs
    cfg["segment"]["classifier"]["flip_test"] = True
    cfg["segment"]["classifier"]["drop_background"] = False
    cfg["segment"]["score_threshold"] = 0.3
    inference = load_pipeline_config(write_config(tmp_path / "d" / "tiny.yaml", cfg))
    assert stage_status(run, inference)["segment"] == "stale"
    assert run_stages(inference, run, ["segment"], registry=reg) == {"segment": "ran"}
    events = _log_events(run)
    assert "reuse_network" in events and "reuse_classifier" in events
    assert events.index("train") < events.index("classifier_train")  # the net's records first, as before
    clf_steps = [r["step"] for r in loop_curves(read_log(run / "segment" / "log.jsonl")[0], "classifier_").train]
    assert clf_steps == [r["step"] for r in loop_curves(read_log(run / "segment.prev" / "log.jsonl")[0],
                                                         "classifier_").train] and clf_steps
    clf2 = _state(run / "segment" / "classifier.pt")
    assert all(torch.equal(clf1[k], clf2[k]) for k in clf1)
    done = yaml.safe_load((run / "segment" / "DONE.json").read_text())
    assert done["summary"]["classifier_reused"] is True and stage_status(run, inference)["segment"] == "done"
    assert yaml.safe_load((run / "segment" / "metrics.json").read_text())["mask_ap"] is not None
    edited = inference

    # --force retrains both, even where they could be reused
    run_stages(edited, run, ["segment"], force=["segment"], registry=reg)
    events = _log_events(run)
    assert "reuse_network" not in events and "reuse_classifier" not in events
    clf3 = _state(run / "segment" / "classifier.pt")
    assert all(torch.equal(clf1[k], clf3[k]) for k in clf1)  # its own seed: whatever the net drew

    # a key only the net depends on: the net trains again (other weights), the classifier is taken
    cfg["segment"]["train"]["lr"] = 5e-3
    relr = load_pipeline_config(write_config(tmp_path / "c" / "tiny.yaml", cfg))
    run_stages(relr, run, ["segment"], registry=reg)
    events = _log_events(run)
    assert "reuse_network" not in events and "reuse_classifier" in events
    assert events.index("train") < events.index("classifier_train")  # the net's new records first
    assert any(not torch.equal(net0[k], v) for k, v in _state(run / "segment" / "model.pt").items())
    clf4 = _state(run / "segment" / "classifier.pt")
    assert all(torch.equal(clf3[k], clf4[k]) for k in clf3)
    done = yaml.safe_load((run / "segment" / "DONE.json").read_text())
    assert done["summary"]["classifier_reused"] is True and done["summary"]["network_reused"] is False

    # a key the classifier depends on: trained again
    cfg["segment"]["noise_prob"] = 0.25
    renoise = load_pipeline_config(write_config(tmp_path / "e" / "tiny.yaml", cfg))
    run_stages(renoise, run, ["segment"], registry=reg)
    assert "reuse_classifier" not in _log_events(run)


def test_the_frame_cache_enters_neither_network_hash(tmp_path):
    """segment.cache_mb changes no sample (tests/test_data_frame_cache.py), so neither the net's
    nor the classifier's reuse hash sees it."""
    cfg = tiny_config(NOCS_CATS, steps=4)
    a = load_pipeline_config(write_config(tmp_path / "a" / "tiny.yaml", cfg))
    cfg["segment"]["cache_mb"] = 256
    b = load_pipeline_config(write_config(tmp_path / "b" / "tiny.yaml", cfg))
    assert b.segment.cache_mb == 256
    assert segment_stage.network_hash(a, "r") == segment_stage.network_hash(b, "r")
    assert segment_stage.classifier_hash(a, "r") == segment_stage.classifier_hash(b, "r")
