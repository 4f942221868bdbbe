"""The instance classifier's optional background class (docs/networks.md, "Instance
classifier"): background samples from distractors and table blobs, seeded; the segmenter
dropping instances classified background; classifiers without it unchanged."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose.data.crops import InstanceCropDataset, background_count, ellipse_mask  # noqa: E402
from drpose.data.shards import FrameDataset  # noqa: E402
from drpose.inference import SegmenterSpec  # noqa: E402
from drpose.models import MODEL_REGISTRY, build_from_checkpoint, save_checkpoint  # noqa: E402
from drpose.models.segmentation import (CropClassifier, CropClassifierConfig, detect, frame_height,  # noqa: E402
                                        instance_crops)
from drpose.segmenter import CLASSIFIER_KIND, Segmenter, classify_crops, name_instances  # noqa: E402
from drpose.utils.config import ConfigError  # noqa: E402
from pipelines.config import load_pipeline_config  # noqa: E402
from pipelines.stages import segment as segment_stage  # noqa: E402
from test_pipeline_stages import NOCS_CATS, tiny_config, write_config  # noqa: E402
from test_segmentation_classifier import B, CATS, H, W, FakeNet, fake_frame  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("bgfix") / "train"
    shardfixture.make_dataset(root, num_frames=8, frames_per_shard=4, width=160, height=120, seed=4)
    return root


def test_background_samples_are_distractor_crops_with_label_c(root):
    ds = InstanceCropDataset([root], CATS, crop_size=32, seed=0, min_pixels=1, background=True,
                             background_fraction=0.5, blob_share=0.0)
    assert ds.num_distractors > 0, "the fixture must render a distractor"
    assert ds.num_background == ds.num_objects == background_count(ds.num_objects, 0.5)
    assert len(ds) == 2 * ds.num_objects and ds.category_counts()["background"] == ds.num_background
    assert (ds.labels[ds.num_objects:] == len(CATS)).all()
    frames = FrameDataset(root, load_color=True, include_distractors=True)
    by_shard = {}
    for j in range(len(frames)):
        fr = frames[j]
        by_shard[(fr["shard"], fr["shard_frame"])] = fr
    seen = set()
    for i in range(ds.num_objects, len(ds)):
        where, s = ds.describe(i), ds[i]
        assert where["kind"] == "distractor" and where["category"] == "background"
        assert int(s["label"]) == len(CATS) and s["label"].dtype == torch.int64
        fr = by_shard[(Path(where["shard"]).name, where["frame"])]
        inst = fr["instances"]
        cat = inst["category"][list(inst["index"]).index(where["instance"])]
        assert int(cat) == 0  # the shard's distractor category
        want = instance_crops(fr["color"].permute(2, 0, 1), fr["depth"], (fr["mask"] == where["instance"])[None],
                              32, margin=0.15, height=frame_height(fr["depth"]))[0]
        torch.testing.assert_close(s["crop"], want)
        seen.add((where["shard"], where["frame"], where["instance"]))
    frames.close()
    assert len(seen) > 1


def test_background_draws_are_seeded_and_leave_the_object_samples_alone(root):
    kw = dict(crop_size=32, augment=True, seed=5, noise_prob=0.5)
    plain = InstanceCropDataset([root], CATS, **kw)
    a = InstanceCropDataset([root], CATS, background=True, **kw)
    b = InstanceCropDataset([root], CATS, background=True, cache_mb=64, **kw)
    assert len(plain) == a.num_objects and a.num_background == background_count(a.num_objects, 0.2) > 0
    for i in range(a.num_objects):  # the object samples draw exactly as without background
        torch.testing.assert_close(a[i]["crop"], plain[i]["crop"], rtol=0, atol=0)
    kinds = set()
    for epoch in (0, 1):
        a.set_epoch(epoch)
        b.set_epoch(epoch)
        for i in range(a.num_objects, len(a)):
            kinds.add(a.describe(i)["kind"])
            assert a.describe(i) == b.describe(i)
            torch.testing.assert_close(a[i]["crop"], b[i]["crop"], rtol=0, atol=0)
    assert kinds == {"blob", "distractor"}
    a.set_epoch(0)
    first = [a[i]["crop"] for i in range(a.num_objects, len(a))]
    a.set_epoch(1)
    assert not all(torch.equal(x, a[a.num_objects + j]["crop"]) for j, x in enumerate(first))


def test_blobs_are_seeded_background_masks(root):
    kw = dict(crop_size=32, background=True, blob_share=1.0, augment=True)
    a, b, c = (InstanceCropDataset([root], CATS, seed=s, **kw) for s in (1, 1, 2))
    for i in range(a.num_objects, len(a)):
        s, where = a[i], a.describe(i)
        assert where["kind"] == "blob" and where["instance"] is None and int(s["label"]) == len(CATS)
        assert s["crop"][4].sum() > 0  # a mask
        torch.testing.assert_close(s["crop"], b[i]["crop"], rtol=0, atol=0)
    assert not all(torch.equal(a[i]["crop"], c[i]["crop"]) for i in range(a.num_objects, len(a)))
    m = ellipse_mask((9, 11), (4, 5), (3.0, 1.0), 0.0)
    assert m[4, 2:9].all() and not m[4, 1] and m[3:6, 5].all() and not m[2, 5] and m.sum() == 9


def test_name_instances():
    prob = np.array([[0.6, 0.1, 0.1, 0.2], [0.2, 0.3, 0.0, 0.5], [0.1, 0.45, 0.0, 0.45]])
    label, named, p = name_instances(prob, True)
    assert label.tolist() == [0, 1, 1] and named.tolist() == [True, False, True]
    assert p.tolist() == pytest.approx([0.6, 0.3, 0.45])  # = P(class | object) x (1 - p_bg)
    label, named, p = name_instances(prob[:, :3], False)
    assert label.tolist() == [0, 1, 1] and named.all() and p.tolist() == pytest.approx([0.6, 0.3, 0.45])
    with pytest.raises(ValueError, match=r"prob must have shape \(K, C \+ 1\)"):
        name_instances(np.ones((2, 1)), True)


class BackgroundForced(CropClassifier):
    """Logits over [can, camera, mug, background]: red instances are cans, green ones background."""

    def __init__(self, background: bool = True):
        super().__init__(CropClassifierConfig.preset("small", num_categories=3, crop_size=32, widths=(8,),
                                                     depths=(1,), stem_width=8, background=background))

    def forward(self, crops):
        m = crops[:, 4]
        rg = ((crops[:, 0] - crops[:, 1]) * m).sum((1, 2)) / m.sum((1, 2))
        w = torch.tensor([1.0, 0.0, 0.0, -1.0] if self.config.background else [1.0, 0.0, -1.0])
        return rg[:, None] * 2.0 * w


def test_segmenter_drops_instances_classified_background():
    spec = SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.0)
    color, depth = fake_frame()
    net = FakeNet()
    agnostic = detect(net, color, depth, agnostic=True, min_area=1, score_threshold=0.0)
    assert len(agnostic) == 2 and agnostic.masks[1][B].all()
    seg = Segmenter(net, CATS, spec, classifier=BackgroundForced())
    d = seg(color, depth)
    assert d.class_ids.tolist() == [1] and np.array_equal(d.masks[0], agnostic.masks[0])  # A kept, B dropped
    crops = instance_crops(torch.from_numpy(color).permute(2, 0, 1), torch.from_numpy(depth),
                           torch.from_numpy(agnostic.masks[:1]), 32, height=frame_height(torch.from_numpy(depth)))
    p = seg.classifier(crops).softmax(dim=1)[0]
    assert p[3] < p[0] and d.scores[0] == pytest.approx(agnostic.scores[0] * float(p[0]), rel=1e-5)
    # without the background column the same weights name B a mug, as before
    old = Segmenter(net, CATS, spec, classifier=BackgroundForced(background=False))(color, depth)
    assert old.class_ids.tolist() == [1, 3]


def test_segmenter_keeps_background_instances_at_their_lowered_score_when_asked():
    color, depth = fake_frame()
    net = FakeNet()
    agnostic = detect(net, color, depth, agnostic=True, min_area=1, score_threshold=0.0)
    kept = Segmenter(net, CATS, SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.0,
                                              drop_background=False), classifier=BackgroundForced())
    d = kept(color, depth)
    crops = instance_crops(torch.from_numpy(color).permute(2, 0, 1), torch.from_numpy(depth),
                           torch.from_numpy(agnostic.masks), 32, height=frame_height(torch.from_numpy(depth)))
    p = kept.classifier(crops).softmax(dim=1).double().numpy()
    assert p[1].argmax() == 3  # B: background is its likeliest column
    label = int(p[1, :3].argmax())
    assert d.class_ids.tolist() == [1, label + 1] and np.array_equal(d.masks[1], agnostic.masks[1])
    assert d.scores.tolist() == pytest.approx([agnostic.scores[0] * p[0, 0], agnostic.scores[1] * p[1, label]],
                                              rel=1e-5)
    assert d.scores[1] < d.scores[0]
    # the score threshold still drops it: its category probability is under 1 - p_background
    high = Segmenter(net, CATS, SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=float(d.scores[1]) + 1e-6,
                                              drop_background=False), classifier=BackgroundForced())
    assert high(color, depth).class_ids.tolist() == [1]


class Sided(CropClassifier):
    """Logits that tell left from right (the mask channel's mass per half) and mask logits = the
    mask channel x a left-to-right ramp, so mirroring changes both."""

    def __init__(self):
        super().__init__(CropClassifierConfig.preset("small", num_categories=2, crop_size=8, widths=(8,),
                                                     depths=(1,), stem_width=8, mask_head=True))

    def forward(self, crops, with_masks=False):
        m = crops[:, 4]
        left, right = m[..., :4].sum((1, 2)), m[..., 4:].sum((1, 2))
        logits = torch.stack([left, right], dim=1) * 0.1
        ramp = torch.linspace(0.0, 1.0, m.shape[-1])
        return (logits, m * ramp) if with_masks else logits


def test_flip_test_averages_each_crop_with_its_mirror():
    torch.manual_seed(0)
    clf = Sided().eval()
    crops = torch.rand(3, clf.config.in_channels, 8, 8)
    prob, masks = classify_crops(clf, crops)
    logits, mask_logits = clf(crops, with_masks=True)
    torch.testing.assert_close(prob, logits.softmax(1))
    torch.testing.assert_close(masks, mask_logits)
    prob, masks = classify_crops(clf, crops, flip=True)
    mirrored = crops.flip(-1)
    torch.testing.assert_close(prob, 0.5 * (logits.softmax(1) + clf(mirrored).softmax(1)))
    ramp = torch.linspace(0.0, 1.0, 8)
    torch.testing.assert_close(masks, 0.5 * crops[:, 4] * (ramp + ramp.flip(0)))  # mirrored back: symmetric ramp
    assert not torch.allclose(prob, logits.softmax(1))


def test_pipeline_config_passes_the_inference_options_and_hashes_them_only_when_set(tmp_path):
    from pipelines.config import hash_record

    raw = tiny_config(NOCS_CATS)
    for key in ("flip_test", "drop_background"):  # ci.yaml sets both; unset, they keep the earlier behaviour
        raw["segment"]["classifier"].pop(key, None)
    before = load_pipeline_config(write_config(tmp_path / "a.yaml", raw))
    spec = segment_stage.segmenter_spec(before)
    assert spec.flip_test is False and spec.drop_background is True
    raw["segment"]["classifier"].update(flip_test=True, drop_background=False)
    after = load_pipeline_config(write_config(tmp_path / "b.yaml", raw))
    spec = segment_stage.segmenter_spec(after)
    assert spec.flip_test is True and spec.drop_background is False
    assert "flip_test" not in hash_record(before.segment)["classifier"]
    assert hash_record(after.segment)["classifier"]["flip_test"] is True
    # an inference.json written before the options loads with the earlier behaviour
    assert SegmenterSpec(image_size=(H, W), scale=1.0, score_threshold=0.1).drop_background is True


def test_checkpoints_without_background_load_and_classify_as_before(tmp_path):
    torch.manual_seed(0)
    cfg = CropClassifierConfig.preset("small", num_categories=3, crop_size=32, stem_width=8, widths=(16,),
                                      depths=(1,))
    assert cfg.background is False and cfg.num_outputs == 3
    clf = CropClassifier(cfg).eval()
    ckpt = save_checkpoint(tmp_path / "classifier.pt", clf, cfg, CLASSIFIER_KIND, extra={"categories": CATS})
    del ckpt["config"]["background"]  # a checkpoint written before the field existed
    torch.save(ckpt, tmp_path / "old.pt")
    for name in ("classifier.pt", "old.pt"):
        loaded, _ = build_from_checkpoint(tmp_path / name, MODEL_REGISTRY, "cpu", kind=CLASSIFIER_KIND)
        assert loaded.config.background is False and loaded.fc.out_features == 3
        x = torch.randn(2, cfg.in_channels, 32, 32)
        torch.testing.assert_close(loaded.eval()(x), clf(x))
    with_bg = CropClassifier(CropClassifierConfig.preset("small", num_categories=3, crop_size=32, background=True))
    assert with_bg(torch.zeros(2, 6, 32, 32)).shape == (2, 4)


def test_pipeline_config_sets_the_background_class(tmp_path):
    raw = tiny_config(NOCS_CATS)
    raw["segment"]["classifier"].update(background=True, background_fraction=0.3)
    cfg = load_pipeline_config(write_config(tmp_path / "a.yaml", raw))
    c = segment_stage.classifier_config(cfg)
    assert c.background is True and c.num_outputs == c.num_categories + 1
    assert cfg.segment.classifier.background_fraction == 0.3
    raw = tiny_config(NOCS_CATS)  # ci.yaml's classifier has the class; without it distractors are background
    raw["segment"]["distractors"] = "background"
    raw["segment"]["classifier"]["background"] = False
    plain = load_pipeline_config(write_config(tmp_path / "b.yaml", raw))
    assert segment_stage.classifier_config(plain).background is False
    raw = tiny_config(NOCS_CATS)
    raw["segment"]["classifier"]["background_fraction"] = 1.0
    with pytest.raises(ConfigError, match=r"segment\.classifier\.background_fraction"):
        load_pipeline_config(write_config(tmp_path / "c.yaml", raw))
    raw = tiny_config(NOCS_CATS)
    raw["segment"]["distractors"] = "background"
    raw["segment"]["classifier"]["background"] = False
    raw["segment"]["classifier"]["model"]["overrides"]["background"] = True
    with pytest.raises(ConfigError, match=r"overrides\.background: set to True, but the stage needs False"):
        segment_stage.classifier_config(load_pipeline_config(write_config(tmp_path / "d.yaml", raw)))
