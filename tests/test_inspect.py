"""datagen.inspect statistics and montages, and drpose.viz drawing primitives."""
from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
from PIL import Image

import shardfixture as sf  # tests/ is on sys.path (rootdir-relative import, no __init__.py)
from datagen.inspect import MONTAGE_GAP, inspect_dataset, pick_frames
from datagen.validate import DatasetError
from drpose import viz


@pytest.fixture(scope="module")
def info(tmp_path_factory) -> sf.FixtureInfo:
    return sf.make_dataset(tmp_path_factory.mktemp("insp") / "ds", num_frames=7, frames_per_shard=3, seed=2)


def test_inspect_counts_and_montages(info, tmp_path):
    out = tmp_path / "out"
    rep = inspect_dataset(info.root, out=out, max_frames=3, progress=False)
    st = rep.stats
    # counts per category from the fixture's own record of what it rendered
    names = {c["id"]: c["name"] for c in sf.CATEGORIES} | {0: "distractor"}
    want = Counter(names[i["category"]] for i in info.instances)
    assert {k: v["instances"] for k, v in st["categories"].items()} == {n: want.get(n, 0) for n in names.values()}
    assert st["num_instances"] == len(info.instances)
    per_frame = Counter(i["frame"] for i in info.instances)
    counts = [per_frame.get(f, 0) for f in range(info.num_frames)]
    ipf = st["instances_per_frame"]
    assert (ipf["min"], ipf["max"]) == (min(counts), max(counts))
    assert ipf["mean"] == pytest.approx(np.mean(counts))
    assert sum(ipf["histogram"].values()) == info.num_frames
    for name in ("can", "camera", "mug"):
        vis = [i["visible_pixels"] for i in info.instances if names[i["category"]] == name]
        if vis:
            v = st["categories"][name]["visible_pixels"]
            assert (v["min"], v["max"], v["zero"]) == (min(vis), max(vis), 0)
            assert v["mean"] == pytest.approx(np.mean(vis))
    mugs = [i["handle_visible"] for i in info.instances if names[i["category"]] == "mug"]
    hv = st["mug_handle_visible"]
    assert hv["instances"] == len(mugs) > 0 and hv["visible"] == sum(mugs)
    assert hv["fraction"] == pytest.approx(sum(mugs) / len(mugs))
    assert (st["num_frames"], st["num_shards"]) == (7, 3)

    # montages: first, middle and last frame, five panels side by side
    assert [p.name for p in rep.montages] == ["frame-000000.png", "frame-000003.png", "frame-000006.png"]
    for p in rep.montages:
        im = Image.open(p)
        assert im.mode == "RGB"
        assert im.size == (5 * info.width + 4 * MONTAGE_GAP, info.height)
    # the mask panel shows exactly the frame's instances (one colour each + background)
    mask_panel = np.asarray(Image.open(rep.montages[1]))[:, 2 * (info.width + MONTAGE_GAP) :][:, : info.width]
    colours = {tuple(c) for c in mask_panel[20:].reshape(-1, 3)}  # skip the title strip
    assert len(colours) == per_frame[3] + 1

    summary = json.loads((out / "summary.json").read_text())
    assert summary["categories"] == json.loads(json.dumps(st["categories"]))
    assert summary["montages"] == [p.name for p in rep.montages]
    text = rep.summary()
    assert "mug handle visible" in text and "camera" in text and str(out) in text


def test_inspect_default_out_and_no_montages(info):
    rep = inspect_dataset(info.root, max_frames=0, progress=False)
    assert rep.out == info.root / "inspect" and rep.montages == []
    assert (info.root / "inspect" / "summary.json").is_file()


def test_inspect_missing_dataset(tmp_path):
    with pytest.raises(DatasetError, match="dataset.json"):
        inspect_dataset(tmp_path, progress=False)
    with pytest.raises(ValueError, match="max_frames"):
        pick_frames(5, -1)


def test_inspect_refuses_a_changed_shard(info, tmp_path):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(info.root, root)
    sf.flip_chunk(root / "shard-00001.h5", "nocs", 0)
    with pytest.raises(DatasetError, match=r"shard-00001.h5: sha256 does not match dataset.json .*validate"):
        inspect_dataset(root, out=tmp_path / "out", max_frames=7, progress=False)
    sf.refresh_checksums(root)  # digests agree with the damage: the chunk checksum still names it
    with pytest.raises(DatasetError, match=r"shard-00001.h5: cannot read 'nocs' of frame 0 .*validate"):
        inspect_dataset(root, out=tmp_path / "out", max_frames=7, progress=False)


def test_pick_frames():
    assert pick_frames(10, 3).tolist() == [0, 4, 9]  # linspace 0, 4.5, 9; round half to even
    assert pick_frames(2, 16).tolist() == [0, 1]
    assert pick_frames(0, 4).tolist() == []


# ------------------------------------------------------------------------ viz
def test_nocs_and_mask_colours():
    nocs = np.zeros((2, 2, 3))
    nocs[0, 0] = (-0.5, 0.0, 0.5)
    rgb = viz.nocs_to_rgb(nocs)
    assert rgb[0, 0].tolist() == [0, 128, 255] and rgb[1, 1].tolist() == [0, 0, 0]
    m = np.array([[0, 1], [2, 1]], np.uint8)
    c = viz.mask_to_rgb(m)
    assert c[0, 0].tolist() == [0, 0, 0] and c[0, 1].tolist() == c[1, 1].tolist() != c[1, 0].tolist()
    with pytest.raises(ValueError):
        viz.mask_to_rgb(np.zeros((2, 2), np.float32))


def test_depth_colour_map_orders_and_marks_invalid():
    d = np.array([[0, 500, 1000, 2000]], np.uint16)
    c = viz.depth_to_rgb(d, vmin=500, vmax=2000)
    assert c[0, 0].tolist() == [0, 0, 0]
    assert c[0, 1].tolist() == viz.colormap(np.array(0.0)).tolist()
    assert c[0, 3].tolist() == viz.colormap(np.array(1.0)).tolist()
    assert len({tuple(x) for x in c[0, 1:]}) == 3


def test_draw_pose_box_projects_where_expected():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    img = np.zeros((100, 100, 3), np.uint8)
    # unit-diagonal cube scaled by s, 1 m in front of the camera: corners at +-0.1 m
    s, size = 0.2 * np.sqrt(3), np.full(3, 1 / np.sqrt(3))
    out = viz.draw_pose(img, K, s, np.eye(3), np.array([0, 0, 1.0]), size, color=(255, 255, 255), axes=False)
    assert img.sum() == 0  # input untouched
    lit = np.argwhere(out.sum(-1) > 0)
    # near face (z = 0.9) spans 50 +- 11.1 px, far face (z = 1.1) 50 +- 9.1 px
    assert lit[:, 0].min() in (38, 39) and lit[:, 0].max() in (61, 62)
    assert out[50, 50].sum() == 0  # box is hollow
    ax = viz.draw_pose(img, K, s, np.eye(3), np.array([0, 0, 1.0]), size, axes=True)
    assert ax[50, 55, 0] == 255 and ax[50, 55, 1:].sum() == 0  # +x axis is red, toward +u
    assert ax[55, 50, 1] == 255  # +y axis (down in the image) is green
    # a box behind the camera draws nothing, and does not fail
    assert viz.draw_pose(img, K, s, np.eye(3), np.array([0, 0, -1.0]), size).sum() == 0


def test_montage_layout():
    a = np.full((4, 6, 3), 10, np.uint8)
    b = np.full((3, 5), 20, np.uint8)
    m = viz.montage([a, b, a], cols=2, gap=1, background=(255, 0, 0))
    assert m.shape == (2 * 4 + 1, 2 * 6 + 1, 3)
    assert m[0, 0, 0] == 10 and m[0, 7, 0] == 20 and m[4, 0].tolist() == [255, 0, 0]
    with pytest.raises(ValueError):
        viz.montage([])
