"""The instance classifier at the frame's border (docs/networks.md, "Instance classifier"): the
in-frame crop channel, the made-up border cuts of the training crops, their pipeline keys and
the checkpoints from before them."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

from drpose.data.crops import InstanceCropDataset, border_cut  # noqa: E402
from drpose.inference import SegmenterSpec  # noqa: E402
from drpose.models import MODEL_REGISTRY, build_from_checkpoint, save_checkpoint  # noqa: E402
from drpose.models.segmentation import CropClassifier, CropClassifierConfig, instance_crops  # noqa: E402
from drpose.segmenter import CLASSIFIER_KIND, Segmenter  # noqa: E402
from pipelines.config import hash_record, load_pipeline_config  # noqa: E402
from pipelines.stages import segment as segment_stage  # noqa: E402
from test_pipeline_stages import NOCS_CATS, tiny_config, write_config  # noqa: E402
from test_segmentation_classifier import CATS, FakeNet, H, W, fake_frame, square_frame  # noqa: E402
from test_segmentation_classifier import fixture_root  # noqa: E402,F401  (the 4-frame shard fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_in_frame_channel_marks_where_the_crop_leaves_the_frame():
    color, depth, mask = square_frame(top=0, left=0)  # box rows/columns -2 .. 11
    plain = instance_crops(color, depth, mask, 14, margin=0.15)[0]
    crop = instance_crops(color, depth, mask, 14, margin=0.15, frame=True)[0]
    assert crop.shape == (6, 14, 14)
    torch.testing.assert_close(crop[:5], plain, rtol=0, atol=0)  # the other channels are unchanged
    inside = torch.ones(14, 14)
    inside[:2], inside[:, :2] = 0.0, 0.0
    torch.testing.assert_close(crop[5], inside)
    # resampled (side 14 -> 28) the edge is a blend; with height the channel comes last
    up = instance_crops(color, depth, mask, 28, margin=0.15, height=torch.zeros_like(depth), frame=True)[0]
    assert up.shape == (7, 28, 28) and up[6, 0, 10] == 0 and up[6, 10, 10] == 1 and up[6].min() == 0
    assert instance_crops(color, depth, mask[:0], 14, frame=True).shape == (0, 6, 14, 14)
    # a crop well inside the frame is all in it
    assert instance_crops(*square_frame(), 14, frame=True)[0, 5].min() == 1


def test_border_cut_keeps_the_share_asked_on_the_far_side():
    mask = np.zeros((30, 40), bool)
    mask[5:15, 10:30] = True  # rows 5..14, columns 10..29
    assert border_cut(mask, 0, 0.5) == (10, 30, 0, 40)  # top border: rows 10..14 stay
    assert border_cut(mask, 1, 0.5) == (0, 10, 0, 40)
    assert border_cut(mask, 2, 0.25) == (0, 30, 25, 40)  # left border: columns 25..29 stay
    assert border_cut(mask, 3, 0.25) == (0, 30, 0, 15)
    assert border_cut(mask, 0, 1.0) == (5, 30, 0, 40)  # keep all: the cut runs along the mask's edge
    assert border_cut(mask, 3, 0.01) == (0, 30, 0, 11)  # at least one column stays
    with pytest.raises(ValueError, match="at least one pixel"):
        border_cut(np.zeros((4, 4), bool), 0, 0.5)
    with pytest.raises(ValueError, match="keep in"):
        border_cut(mask, 0, 0.0)
    with pytest.raises(ValueError, match="side must be"):
        border_cut(mask, 4, 0.5)


def test_training_crops_cut_by_a_made_up_border(fixture_root):
    kw = dict(crop_size=32, augment=True, seed=3, min_pixels=8, mask_targets=True)
    before = InstanceCropDataset([fixture_root], CATS, **kw)
    framed = InstanceCropDataset([fixture_root], CATS, frame_channel=True, **kw)
    cut = InstanceCropDataset([fixture_root], CATS, frame_channel=True, truncate=1.0, **kw)
    again = InstanceCropDataset([fixture_root], CATS, frame_channel=True, truncate=1.0, cache_mb=64, **kw)
    n_cut = 0
    for i in range(len(cut)):
        # without cuts the stream of draws is the one from before the keys: same crops, one more channel
        a, b = before[i], framed[i]
        torch.testing.assert_close(b["crop"][:-1], a["crop"], rtol=0, atol=0)
        torch.testing.assert_close(b["mask"], a["mask"], rtol=0, atol=0)
        s = cut[i]
        torch.testing.assert_close(s["crop"], again[i]["crop"], rtol=0, atol=0)  # seeded, cached alike
        inside = s["crop"][-1]
        out = inside < 0.5
        if out.any() and (b["crop"][-1] >= 0.5).all():
            n_cut += 1
            # beyond the made-up border: mean colour, a hole, no mask, no mask target
            assert s["crop"][:5, out].abs().max() == 0 and s["mask"][out].max() == 0
            # and the cut runs through the object: its mask reaches the border
            edge = torch.nn.functional.max_pool2d(out[None, None].float(), 3, 1, 1)[0, 0] > 0
            assert (s["mask"] > 0)[edge & ~out].any()
    assert n_cut >= len(cut) // 2, f"only {n_cut} of {len(cut)} crops were cut"
    with pytest.raises(ValueError, match="truncate must be in"):
        InstanceCropDataset([fixture_root], CATS, truncate=1.5)
    with pytest.raises(ValueError, match="truncate_keep"):
        InstanceCropDataset([fixture_root], CATS, truncate_keep=(0.0, 0.5))


def test_the_pipeline_keys_reach_the_classifier_and_its_hash(tmp_path):
    raw = tiny_config(NOCS_CATS)
    for key in ("frame_channel", "truncate"):  # unset they keep the earlier behaviour and hash
        raw["segment"]["classifier"].pop(key, None)
    before = load_pipeline_config(write_config(tmp_path / "a.yaml", raw))
    c = segment_stage.classifier_config(before)
    assert c.frame_channel is False and c.in_channels == 5 + int(c.use_height)
    assert "frame_channel" not in hash_record(before.segment)["classifier"]
    raw["segment"]["classifier"].update(frame_channel=True, truncate=0.3)
    after = load_pipeline_config(write_config(tmp_path / "b.yaml", raw))
    c = segment_stage.classifier_config(after)
    assert c.frame_channel is True and c.in_channels == 6 + int(c.use_height)
    assert hash_record(after.segment)["classifier"]["truncate"] == 0.3
    assert segment_stage.classifier_hash(after, None) != segment_stage.classifier_hash(before, None)
    assert segment_stage.network_hash(after, None) == segment_stage.network_hash(before, None)
    raw["segment"]["classifier"]["truncate"] = 1.5
    with pytest.raises(Exception, match=r"segment\.classifier\.truncate"):
        load_pipeline_config(write_config(tmp_path / "c.yaml", raw))


def test_old_checkpoints_load_without_the_channel_and_a_framed_one_classifies(tmp_path):
    torch.manual_seed(0)
    cfg = CropClassifierConfig.preset("small", num_categories=3, crop_size=32, stem_width=8, widths=(16,),
                                      depths=(1,))
    clf = CropClassifier(cfg).eval()
    ckpt = save_checkpoint(tmp_path / "classifier.pt", clf, cfg, CLASSIFIER_KIND, extra={"categories": CATS})
    del ckpt["config"]["frame_channel"]  # a checkpoint written before the field existed
    torch.save(ckpt, tmp_path / "old.pt")
    loaded, _ = build_from_checkpoint(tmp_path / "old.pt", MODEL_REGISTRY, "cpu", kind=CLASSIFIER_KIND)
    assert loaded.config.frame_channel is False and loaded.config.in_channels == 6
    # the segmenter crops with the channel when its classifier has it
    framed = CropClassifier(CropClassifierConfig.preset("small", num_categories=3, crop_size=32, stem_width=8,
                                                        widths=(16,), depths=(1,), frame_channel=True)).eval()
    seen = []
    framed.register_forward_pre_hook(lambda m, args: seen.append(args[0].shape[1]))
    color, depth = fake_frame()
    d = Segmenter(FakeNet(), CATS, SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.0),
                  classifier=framed)(color, depth)
    assert len(d) == 2 and seen and set(seen) == {7}
