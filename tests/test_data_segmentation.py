"""drpose.data.segmentation (frames -> colour, depth, semantic, instance) and drpose.data.noise.

The frames come from the exact ray-cast fixture (tests/shardfixture.py, 160x120); the expected
labels are built independently from the shard's mask and instance table (FrameDataset).
"""
from __future__ import annotations

import hashlib
import os
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose.data.noise import DepthNoise, add_depth_noise, depth_edges  # noqa: E402
from drpose.data.segmentation import (  # noqa: E402
    ColorJitter, SegmentationDataset, hue_rotation, jitter_color, source_indices,
)
from drpose.data.shards import FrameDataset  # noqa: E402

CATS = ["can", "camera", "mug"]  # the fixture's categories, ids 1..3 in this order
H, W = 120, 160
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def fixture_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("seg") / "train"
    info = shardfixture.make_dataset(root, num_frames=4, frames_per_shard=2, width=W, height=H, seed=4)
    return root, info


def expected_frame(root: Path, i: int, cats: list[str]) -> dict[str, np.ndarray]:
    """Exact labels of frame i from the shard: semantic (category of mask k, 0 for distractors and
    other categories), dense instance ids in order of k, depth metres, colour uint8."""
    fds = FrameDataset(root, include_distractors=True, load_color=True)
    item = fds[i]
    fds.close()
    mask = item["mask"].numpy()
    semantic, instance = np.zeros(mask.shape, np.int64), np.zeros(mask.shape, np.int64)
    n = 0
    for k, c in sorted(zip(item["instances"]["index"].tolist(), item["instances"]["category"].tolist())):
        name = shardfixture.CATEGORIES[c - 1]["name"] if c > 0 else None
        if name in cats:
            n += 1
            semantic[mask == k] = cats.index(name) + 1
            instance[mask == k] = n
    return {"semantic": semantic, "instance": instance, "depth": item["depth"].numpy(),
            "color": item["color"].numpy(), "mask": mask}


def same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in ("color", "depth", "semantic", "instance"))


def flipped(s: dict) -> dict:
    return {"color": s["color"].flip(-1), **{k: s[k].flip(-1) for k in ("depth", "semantic", "instance")}}


# ------------------------------------------------------------------------ geometry
def test_shapes_dtypes_and_collate(fixture_ds):
    root, _ = fixture_ds
    for augment in (False, True):
        ds = SegmentationDataset([root], categories=CATS, size=(60, 80), scale=0.5, augment=augment, seed=3)
        assert len(ds) == 4 and ds.image_size == (H, W)
        s = ds[2]
        assert s["color"].shape == (3, 60, 80) and s["color"].dtype == torch.float32
        assert 0.0 <= float(s["color"].min()) and float(s["color"].max()) <= 1.0
        assert s["depth"].shape == (60, 80) and s["depth"].dtype == torch.float32 and float(s["depth"].min()) >= 0
        for k in ("semantic", "instance"):
            assert s[k].shape == (60, 80) and s[k].dtype == torch.int64
        assert s["frame"].shape == () and s["frame"].dtype == torch.int64 and int(s["frame"]) == 2
        batch = default_collate([ds[0], ds[1]])
        assert batch["semantic"].shape == (2, 60, 80) and batch["color"].shape == (2, 3, 60, 80)
        ds.close()


def test_full_frame_labels_equal_the_shard(fixture_ds):
    root, info = fixture_ds
    ds = SegmentationDataset([root], categories=CATS, size=(H, W), scale=1.0)
    saw_distractor = False
    for i in range(len(ds)):
        s, e = ds[i], expected_frame(root, i, CATS)
        assert np.array_equal(s["semantic"].numpy(), e["semantic"])
        assert np.array_equal(s["instance"].numpy(), e["instance"])
        assert np.array_equal(s["depth"].numpy(), e["depth"])
        assert torch.equal(s["color"], torch.from_numpy(e["color"]).permute(2, 0, 1).float() / 255.0)
        distractor = (e["mask"] > 0) & (e["semantic"] == 0)
        saw_distractor |= bool(distractor.any())
        assert int(s["instance"].max()) == len(np.unique(e["instance"])) - 1  # dense 1..n
    assert saw_distractor  # the fixture has a sphere (category 0): it must read as background
    expect = {c: sum(1 for r in info.instances if r["category"] == j + 1 and r["visible_pixels"] >= 1)
              for j, c in enumerate(CATS)}
    assert ds.category_counts() == expect and sum(expect.values()) > 0
    d = ds.describe(1)
    assert d["root"] == str(root) and Path(d["shard"]).name == "shard-00000.h5" and d["frame"] == 1
    assert sorted(k for k, _ in d["instances"]) == sorted(
        r["index"] for r in info.instances if r["frame"] == 1)


def test_other_objects_label_distractors_as_things(fixture_ds):
    """other_objects: distractors and other categories' instances get label C + 1 and an instance
    id each; the categories' labels stay as they are."""
    root, _ = fixture_ds
    cats = CATS[:2]  # mug becomes an "other object" too
    plain = SegmentationDataset([root], categories=cats, size=(H, W), scale=1.0)
    other = SegmentationDataset([root], categories=cats, size=(H, W), scale=1.0, other_objects=True)
    saw = False
    for i in range(len(plain)):
        p, o, e = plain[i], other[i], expected_frame(root, i, cats)
        mask = e["mask"]
        rest = (mask > 0) & (e["semantic"] == 0)  # objects of no run category
        saw |= bool(rest.any())
        sem = o["semantic"].numpy()
        assert np.array_equal(sem[~rest], p["semantic"].numpy()[~rest])
        assert np.all(sem[rest] == len(cats) + 1)
        ids = o["instance"].numpy()
        assert np.all(ids[rest] > 0) and np.all(ids[mask == 0] == 0)
        for k in np.unique(mask[mask > 0]):  # one id per object, distinct between objects
            assert len(np.unique(ids[mask == k])) == 1
        assert len(np.unique(ids[mask > 0])) == len(np.unique(mask[mask > 0]))
    assert saw
    plain.close()
    other.close()


def halve(img: np.ndarray) -> np.ndarray:
    """(H,W,C) -> (H/2,W/2,C) by the separable [1,3,3,1]/8 filter at stride 2, renormalised at borders."""
    for axis in (0, 1):
        n = img.shape[axis]
        pad = [(0, 0)] * img.ndim
        pad[axis] = (1, 1)
        x = np.pad(img, pad)
        ones = np.pad(np.ones(n), 1)
        taps = [np.take(x, np.arange(o, o + n, 2), axis) for o in range(4)]
        wts = [np.take(ones, np.arange(o, o + n, 2)) for o in range(4)]
        shape = [1] * img.ndim
        shape[axis] = -1
        num = sum(w * t for w, t in zip((1, 3, 3, 1), taps))
        den = sum(w * m for w, m in zip((1, 3, 3, 1), wts)).reshape(shape)
        img = num / den
    return img


def test_half_scale_is_nearest_subsampling_and_colour_is_antialiased(fixture_ds):
    root, _ = fixture_ds
    ds = SegmentationDataset([root], categories=CATS, size=(H // 2, W // 2), scale=0.5)
    for i in range(len(ds)):
        s, e = ds[i], expected_frame(root, i, CATS)
        # pixel centre j of the half-size image is source coordinate 2j + 0.5: nearest = 2j + 1
        assert np.array_equal(s["depth"].numpy(), e["depth"][1::2, 1::2])
        assert np.array_equal(s["semantic"].numpy(), e["semantic"][1::2, 1::2])
        inst = e["instance"][1::2, 1::2]
        assert set(np.unique(s["instance"].numpy())) <= set(np.unique(inst))
        # antialiased halving: the triangle filter stretched by 2 around source coordinate 2j + 0.5
        # weighs pixels 2j-1 .. 2j+2 by 1, 3, 3, 1 (renormalised at the border); the uint8 resize
        # rounds after each of its two passes, so a value may be one step off
        err = np.abs(s["color"].permute(1, 2, 0).numpy() - halve(e["color"] / 255.0)) * 255
        assert err.max() <= 1.0 + 1e-4 and err.mean() < 0.25
    assert np.array_equal(source_indices(4, 2, 4, 0), [1, 3, -1, -1])
    assert np.array_equal(source_indices(5, 8, 4, 1), [-1, 0, 0, 1, 1])


def test_augmented_labels_are_nearest_and_consistent(fixture_ds):
    root, _ = fixture_ds
    padded = cropped = 0
    for size, epoch in [((50, 70), e) for e in range(2)] + [((12, 16), e) for e in range(4)]:
        ds = SegmentationDataset([root], categories=CATS, size=size, scale=0.5, augment=True, noise_prob=0.0,
                                 scale_jitter=(0.6, 1.6), seed=11)
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            s, e = ds[i], expected_frame(root, i, CATS)
            sem, inst, depth = s["semantic"].numpy(), s["instance"].numpy(), s["depth"].numpy()
            inside = sem >= 0
            assert set(np.unique(depth[inside])) <= set(np.unique(e["depth"]))  # never blended
            assert set(np.unique(sem)) <= set(np.unique(e["semantic"])) | {-1}
            assert np.all(depth[~inside] == 0) and np.all(inst[~inside] == 0)
            assert np.all(s["color"].numpy()[:, ~inside] == 0)
            ids = np.unique(inst[inst > 0])
            assert np.array_equal(ids, np.arange(1, ids.size + 1))  # dense after the crop
            for k in ids:  # one category per instance, and every labelled object pixel has an id
                assert np.unique(sem[inst == k]).size == 1 and np.all(sem[inst == k] > 0)
            assert np.all(inst[sem > 0] > 0)
            padded += int((~inside).any())
            cropped += int(ids.size < e["instance"].max())
    assert padded > 0 and cropped > 0  # both geometry branches were exercised


def test_flip_moves_everything_together(fixture_ds):
    root, _ = fixture_ds
    plain = SegmentationDataset([root], categories=CATS, size=(H, W), scale=1.0)
    aug = SegmentationDataset([root], categories=CATS, size=(H, W), scale=1.0, augment=True, scale_jitter=(1, 1),
                              color_jitter=None, noise_prob=0.0, seed=5)
    flips = kept = 0
    for epoch in range(4):
        aug.set_epoch(epoch)
        for i in range(len(aug)):
            a, p = aug[i], plain[i]
            assert not torch.equal(p["semantic"], p["semantic"].flip(-1))  # a flip is visible
            if same(a, p):
                kept += 1
            else:
                assert same(a, flipped(p))
                flips += 1
    assert flips > 0 and kept > 0


def test_determinism_epochs_and_pickling(fixture_ds):
    root, _ = fixture_ds
    kw = dict(categories=CATS, size=(48, 64), scale=0.4, augment=True, noise_prob=0.5, seed=7)
    a, b = SegmentationDataset([root], **kw), SegmentationDataset([root], **kw)
    assert all(same(a[i], b[i]) for i in range(len(a)))
    first = [a[i] for i in range(len(a))]
    a.set_epoch(1)
    assert not all(same(x, a[i]) for i, x in enumerate(first))
    a.set_epoch(0)
    assert all(same(x, a[i]) for i, x in enumerate(first))
    c = SegmentationDataset([root], **{**kw, "seed": 8})
    assert not all(same(x, c[i]) for i, x in enumerate(first))
    clone = pickle.loads(pickle.dumps(a))  # handles are open in `a`: only paths travel
    assert clone._files.open_count == 0
    assert all(same(x, clone[i]) for i, x in enumerate(first))
    a.close()
    clone.close()


def test_category_subset_and_min_pixels(fixture_ds):
    root, info = fixture_ds
    full = SegmentationDataset([root], categories=CATS, size=(H, W), scale=1.0)
    mugs = SegmentationDataset([root], categories=["mug"], size=(H, W), scale=1.0)
    assert mugs.category_counts() == {"mug": full.category_counts()["mug"]}
    for i in range(len(full)):
        f, m = full[i]["semantic"], mugs[i]
        assert torch.equal(m["semantic"], (f == 3).long())  # mug -> 1, can and camera -> background
        assert torch.equal(m["instance"] > 0, f == 3)
    small = min(r["visible_pixels"] for r in info.instances if r["category"] > 0)
    strict = SegmentationDataset([root], categories=CATS, size=(H, W), scale=1.0, min_pixels=small + 1)
    assert sum(strict.category_counts().values()) < sum(full.category_counts().values())
    for i in range(len(full)):
        f, s = full[i], strict[i]
        small_px = (s["semantic"] == -1).numpy()
        assert np.all(f["semantic"].numpy()[small_px] > 0) and np.all(s["instance"].numpy()[small_px] == 0)
        assert torch.equal(s["semantic"][~small_px], f["semantic"][~small_px])
    assert (strict[next(i for i in range(4) if (strict[i]["semantic"] == -1).any())]["semantic"] == -1).any()


def test_bad_input_errors(fixture_ds, tmp_path):
    root, _ = fixture_ds
    with pytest.raises(ValueError, match=r"categories \['bottle'\] are in none of the datasets"):
        SegmentationDataset([root], categories=["mug", "bottle"])
    with pytest.raises(ValueError, match="duplicate"):
        SegmentationDataset([root], categories=["mug", "mug"])
    with pytest.raises(ValueError, match="size"):
        SegmentationDataset([root], categories=CATS, size=(0, 10))
    with pytest.raises(ValueError, match="scale_jitter"):
        SegmentationDataset([root], categories=CATS, scale_jitter=(1.2, 0.9))
    with pytest.raises(ValueError, match="hole_radius"):
        SegmentationDataset([root], categories=CATS, noise={"hole_radius": (0.0, 3.0)})
    other = tmp_path / "other"
    shardfixture.make_dataset(other, num_frames=1, frames_per_shard=1, width=80, height=60, seed=1)
    with pytest.raises(ValueError, match=r"frames differ in size: .*other.* has 60x80 .*train has 120x160"):
        SegmentationDataset([root, other], categories=CATS)
    with pytest.raises(IndexError):
        SegmentationDataset([root], categories=CATS)[4]


# -------------------------------------------------------------------------- colour
def test_color_jitter_identity_range_and_hue():
    x = torch.rand(3, 8, 9, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(jitter_color(x, 1.0, 1.0, 1.0, 0.0), x, atol=1e-6)
    y = jitter_color(x, 1.4, 0.6, 1.3, 0.5)
    assert 0 <= float(y.min()) and float(y.max()) <= 1 and not torch.allclose(y, x)
    grey = jitter_color(x, 1.0, 1.0, 0.0, 0.0)  # saturation 0: every channel equals the luma
    assert torch.allclose(grey[0], grey[1], atol=1e-6) and torch.allclose(grey[1], grey[2], atol=1e-6)
    R = hue_rotation(2 * np.pi / 3)  # a third of a turn about grey cycles R -> G -> B
    assert torch.allclose(R @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    assert torch.allclose(R @ torch.ones(3), torch.ones(3), atol=1e-6)
    b, c, s, h = ColorJitter(0.2, 0.1, 0.3, 0.05).draw(np.random.default_rng(0))
    assert 0.8 <= b <= 1.2 and 0.9 <= c <= 1.1 and 0.7 <= s <= 1.3 and abs(h) <= 0.05 * 2 * np.pi
    with pytest.raises(ValueError, match="brightness"):
        ColorJitter(brightness=1.5)


# --------------------------------------------------------------------------- noise
def noise_input() -> np.ndarray:
    """48x64 metres: a sloped 0.8 m plane, a 0.5 m box (depth edges) and a hole (missing depth)."""
    d = np.full((48, 64), 0.8, np.float32)
    d[10:30, 20:44] = 0.5
    d += np.linspace(0, 0.1, 64, dtype=np.float32)[None, :]
    d[35:40, 5:12] = 0.0
    return np.round(d * 1000) / 1000


# Recorded from datagen.noise.add_depth_noise before the model moved to drpose.data.noise
# (NoiseConfig(enabled=True) defaults, default_rng(1234)): rendered shards depend on these bytes.
RECORDED_SHA = "52d6fd6cf3ef803f49ee0364a318030e13f117957e80c50fb043589dfad19654"
RECORDED_BITS = {(0, 0): 1061938145, (5, 7): 1062207535, (12, 25): 1057623794, (20, 30): 1057752772,
                 (47, 63): 1063679300, (29, 43): 0}
RECORDED_ZEROS = 510
RECORDED_NEXT = 1461135536074017825  # default_rng(1234).integers(0, 2**62) after the call
RECORDED_EDGES_SHA = "ea3b319965e979c27b5e0c970533a03a6326abbba10cf4b23da06575ea0556a4"
# NoiseConfig(enabled=True, sigma_base=0.002, sigma_quadratic=0.001, edge_dropout=0.7, holes=5,
# hole_radius=(2, 6)), default_rng(99)
RECORDED_SHA_2 = "9fd85c6bf16fca4b75275d6bb9af33baeb4bdd8ad4f244ee68bf58652b3fba99"


def test_depth_noise_is_byte_identical_to_the_recorded_generator():
    from datagen.config import NoiseConfig
    from datagen import noise as dg

    d = noise_input()
    assert hashlib.sha256(depth_edges(d).tobytes()).hexdigest() == RECORDED_EDGES_SHA
    assert dg.depth_edges is depth_edges
    cfg = NoiseConfig(enabled=True)
    for out, rng in ((dg.add_depth_noise(d, cfg, r := np.random.default_rng(1234)), r),
                     (add_depth_noise(d, DepthNoise(), r2 := np.random.default_rng(1234)), r2)):
        assert out.dtype == np.float32 and out.shape == d.shape
        assert hashlib.sha256(out.tobytes()).hexdigest() == RECORDED_SHA
        assert {p: int(out[p].view(np.uint32)) for p in RECORDED_BITS} == RECORDED_BITS
        assert int((out == 0).sum()) == RECORDED_ZEROS
        assert int(rng.integers(0, 2**62)) == RECORDED_NEXT  # same number of draws
    cfg2 = NoiseConfig(enabled=True, sigma_base=0.002, sigma_quadratic=0.001, edge_dropout=0.7, holes=5,
                       hole_radius=(2.0, 6.0))
    out2 = dg.add_depth_noise(d, cfg2, np.random.default_rng(99))
    assert hashlib.sha256(out2.tobytes()).hexdigest() == RECORDED_SHA_2
    assert dg.add_depth_noise(d, NoiseConfig(), np.random.default_rng(0)) is d  # disabled: untouched
    # the drpose defaults are the generator's
    defaults = NoiseConfig()
    assert DepthNoise() == DepthNoise(defaults.sigma_base, defaults.sigma_quadratic, defaults.edge_dropout,
                                      defaults.holes, tuple(defaults.hole_radius))


def test_depth_noise_in_augmentation(fixture_ds):
    root, _ = fixture_ds
    kw = dict(categories=CATS, size=(H, W), scale=1.0, augment=True, scale_jitter=(1, 1), color_jitter=None, seed=2)
    clean = SegmentationDataset([root], noise_prob=0.0, **kw)
    noisy = SegmentationDataset([root], noise_prob=1.0, noise=DepthNoise(holes=2, edge_dropout=1.0), **kw)
    for i in range(len(clean)):
        c, n = clean[i], noisy[i]
        assert torch.equal(c["semantic"], n["semantic"]) and torch.equal(c["color"], n["color"])
        assert not torch.equal(c["depth"], n["depth"])
        assert torch.all(n["depth"][c["depth"] == 0] == 0)  # no depth stays no depth
        both = (c["depth"] > 0) & (n["depth"] > 0)
        assert float((n["depth"] - c["depth"])[both].abs().max()) < 0.02  # mm-scale Gaussian
        edges = torch.from_numpy(depth_edges(c["depth"].numpy()))
        assert torch.all(n["depth"][edges] == 0)  # edge_dropout 1 removes every edge pixel
    with pytest.raises(ValueError, match="edge_dropout"):
        DepthNoise(edge_dropout=1.5)
