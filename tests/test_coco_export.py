"""``drpose-data export-coco``: pycocotools reads the export and every mask is the shard's mask."""
from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
import shardfixture as sf  # noqa: E402
from datagen.cli import app  # noqa: E402
from datagen.coco_export import export_coco  # noqa: E402


@pytest.fixture(scope="module")
def fixture(tmp_path_factory) -> sf.FixtureInfo:
    return sf.make_dataset(tmp_path_factory.mktemp("coco") / "train", num_frames=5, frames_per_shard=2,
                           width=96, height=72, seed=3)


def _load(path: Path) -> COCO:
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints progress
        return COCO(str(path))


def _shard_frames(root: Path):
    """(global frame, color, depth, mask, rows {index: (category, model)}, K) of every frame."""
    meta = json.loads((root / "dataset.json").read_text())
    for sh in meta["shards"]:
        with h5py.File(root / sh["file"], "r") as f:
            g = f["instances"]
            fr, idx, cat = g["frame"][()], g["index"][()], g["category"][()]
            models = g["model"].asstr()[()]
            for i in range(int(f.attrs["num_frames"])):
                rows = {int(idx[j]): (int(cat[j]), str(models[j])) for j in np.flatnonzero(fr == i)}
                yield (int(f["frame_index"][i]), f["color"][i], f["depth"][i], f["mask"][i], rows, f.attrs["K"])


def test_export_reads_back_with_pycocotools_mask_for_mask(fixture, tmp_path):
    out = tmp_path / "coco"
    s = export_coco(fixture.root, out, depth=True)
    coco = _load(out / "instances.json")
    meta = json.loads((fixture.root / "dataset.json").read_text())
    assert [(c["id"], c["name"]) for c in coco.loadCats(coco.getCatIds())] == \
        [(c["id"], c["name"]) for c in meta["categories"]]
    frames = list(_shard_frames(fixture.root))
    assert sorted(coco.getImgIds()) == [f[0] for f in frames] == list(range(5))
    expected = 0
    for f, color, depth, mask, rows, K in frames:
        img = coco.loadImgs(f)[0]
        assert (img["height"], img["width"]) == mask.shape
        np.testing.assert_array_equal(np.asarray(img["intrinsics"]), K)
        np.testing.assert_array_equal(np.asarray(Image.open(out / "images" / img["file_name"])), color)
        np.testing.assert_array_equal(np.asarray(Image.open(out / img["depth_file"])), depth)
        anns = coco.loadAnns(coco.getAnnIds(imgIds=[f]))
        objects = {k: v for k, v in rows.items() if v[0] > 0}  # distractors are background
        assert sorted(a["instance_index"] for a in anns) == sorted(objects)
        expected += len(objects)
        for a in anns:
            k = a["instance_index"]
            want = mask == k
            got = coco.annToMask(a).astype(bool)  # pycocotools' own decoding of the RLE
            np.testing.assert_array_equal(got, want)
            assert (a["category_id"], a["model"]) == objects[k]
            assert a["area"] == int(want.sum()) == int(mask_utils.area(a["segmentation"]))
            v, u = np.nonzero(want)
            assert a["bbox"] == [u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1]
            assert a["iscrowd"] == 0
    assert expected == s.annotations == len(coco.getAnnIds()) > 0
    distractors = sum(1 for *_, rows, _ in frames for c, _ in rows.values() if c == 0)
    assert (s.images, s.distractors, s.empty) == (5, distractors, 0)


def test_cli_export_and_one_line_errors(fixture, tmp_path):
    runner, out = CliRunner(), tmp_path / "coco"
    r = runner.invoke(app, ["export-coco", str(fixture.root), "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert "5 images" in r.stdout and not (out / "depth").exists()  # depth only with --depth
    assert len(list((out / "images").glob("*.png"))) == 5

    def one_line(args, expected):
        r = runner.invoke(app, ["export-coco", *args, "-q"])
        assert r.exit_code == 2, r.output
        assert r.stderr.strip().splitlines() == [f"error: {expected}"]
        assert "Traceback" not in r.output

    one_line([str(fixture.root), "--out", str(out)],
             f"{out}: already holds a COCO export (instances.json, images); pass --overwrite to replace it")
    r = runner.invoke(app, ["export-coco", str(fixture.root), "--out", str(out), "--overwrite", "-q"])
    assert r.exit_code == 0, r.output

    missing = tmp_path / "nothing"
    one_line([str(missing), "--out", str(tmp_path / "x")],
             f"{missing / 'dataset.json'}: no dataset.json ({missing} is not a directory)")
    damaged = sf.copy_dataset(fixture, tmp_path / "damaged")
    sf.flip_byte(damaged / "shard-00001.h5")
    one_line([str(damaged), "--out", str(tmp_path / "y")],
             f"{damaged / 'shard-00001.h5'}: not a valid shard: sha256 does not match dataset.json: the file "
             f"changed after it was written; run drpose-data validate on {damaged} and re-render it")
    assert not (tmp_path / "y").exists()  # nothing written for a damaged dataset


def test_an_export_reads_back_through_predict_input_dir(fixture, tmp_path, one_thread):
    """docs/datagen.md: with --depth the export is a `predict --input-dir` folder (images/ + depth/)
    and its instances.json the folder's --detections; every annotation becomes one instance."""
    from types import SimpleNamespace

    from test_estimator import make_run

    from pipelines.predict import predict_folder

    out = tmp_path / "coco"
    export_coco(fixture.root, out, depth=True)
    meta = json.loads((fixture.root / "dataset.json").read_text())
    K = fixture.K
    cam = SimpleNamespace(camera=SimpleNamespace(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
                                                 width=fixture.width, height=fixture.height))
    run = make_run(tmp_path / "run", [c["name"] for c in meta["categories"]], [], data_cfg=cam, with_completion=False)
    s = predict_folder(run, out, tmp_path / "pred", detections=out / "instances.json", progress=False,
                       overlays=False, device="cpu")
    assert (s["frames"], s["predicted"], s["failed"], s["mask_source"]) == (5, 5, 0, ["detections"])
    coco = _load(out / "instances.json")
    lines = [json.loads(x) for x in (tmp_path / "pred" / "predictions.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in lines] == [f"{i:06d}" for i in range(5)]
    for r in lines:
        anns = coco.loadAnns(coco.getAnnIds(imgIds=[int(r["frame"])]))
        assert r["pred_class_ids"] == [a["category_id"] for a in anns] and r["pred_scores"] == [1.0] * len(anns)
        assert r["pred_num_points"] == [a["area"] for a in anns]  # the exported masks, pixel for pixel
