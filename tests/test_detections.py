"""drpose/eval/detections.py: COCO results JSON -> per-frame masks, and evaluate.masks reading one."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from drpose.eval.coco import DetFrame, coco_results, write_coco  # noqa: E402
from drpose.eval.detections import DetectionsError, decode_detections, read_coco_detections  # noqa: E402

CATS = ["can", "camera", "mug"]
H, W = 30, 40


def _masks(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = np.zeros((n, H, W), bool)
    for k in range(n):
        y, x = rng.integers(0, H - 8), rng.integers(0, W - 8)
        m[k, y:y + rng.integers(3, 8), x:x + rng.integers(3, 8)] = True
    return m


def _file(tmp_path: Path, obj, name: str = "dets.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


def test_rle_results_round_trip_per_frame(tmp_path):
    frames = [DetFrame(3, _masks(0, 2), np.array([1, 3]), np.array([0.9, 0.4])),
              DetFrame(7, _masks(1, 1), np.array([2]), np.array([0.75]))]
    path = tmp_path / "dets.json"
    write_coco(path, coco_results(frames))  # what drpose's evaluate writes as detections.json
    coco = read_coco_detections(path, CATS)
    groups = coco.by_frame(["000003", "000005", "000007"], [3, 5, 7])
    assert [len(g) for g in groups] == [2, 0, 1]
    for g, f in zip((groups[0], groups[2]), frames):
        fd = decode_detections(g, (H, W))
        np.testing.assert_array_equal(fd.masks, f.masks)
        np.testing.assert_array_equal(fd.class_ids, f.category_ids)
        np.testing.assert_allclose(fd.scores, f.scores)
    assert len(decode_detections(groups[0], (H, W), min_score=0.5)) == 1  # the 0.4 one is dropped
    empty = decode_detections(groups[1], (H, W))
    assert empty.masks.shape == (0, H, W) and empty.class_ids.dtype == np.int64


def test_polygons_names_file_names_and_category_tables(tmp_path):
    square = [[10, 5, 20, 5, 20, 15, 10, 15]]  # x, y corners of a 10x10 square
    entries = [{"file_name": "color/000012_color.png", "category_name": "mug", "score": 0.8,
                "segmentation": square},
               {"image_id": 4, "category_id": 2, "score": 1, "segmentation": square}]
    coco = read_coco_detections(_file(tmp_path, entries), CATS)
    (a,), (b,) = coco.by_frame(["000012", "frame4"], [12, 4])
    fd = decode_detections([a], (H, W))
    assert fd.class_ids.tolist() == [3] and fd.scores.tolist() == [0.8]
    assert 90 <= fd.masks.sum() <= 121 and fd.masks[0, 10, 15] and not fd.masks[0, 0, 0]  # pycocotools' rasterisation
    assert b.category_id == 2
    # a COCO object file: its images name the frames, its categories the ids (here in another order)
    obj = {"images": [{"id": 100, "file_name": "a.png"}, {"id": 101, "file_name": "b.png"}],
           "categories": [{"id": 1, "name": "mug"}, {"id": 2, "name": "can"}],
           "annotations": [{"image_id": 101, "category_id": 1, "score": 0.5, "segmentation": square},
                           {"image_id": 100, "category_id": 2, "score": 0.6, "segmentation": square}]}
    ga, gb = read_coco_detections(_file(tmp_path, obj, "obj.json"), CATS).by_frame(["a", "b"])
    assert [d.category_id for d in ga] == [1] and [d.category_id for d in gb] == [3]


def test_a_coco_instances_file_reads_as_detections_of_score_1(tmp_path):
    """Ground truth (export-coco's instances.json): annotations have no score (1) and crowd regions
    are left out; a results list without scores is still an error."""
    m = _masks(2, 2)
    rles = [coco_results([DetFrame(0, m[k:k + 1], np.array([1]), np.array([1.0]))])[0]["segmentation"]
            for k in range(2)]
    gt = {"images": [{"id": 5, "file_name": "000005.png", "height": H, "width": W}],
          "categories": [{"id": 1, "name": "mug"}, {"id": 2, "name": "can"}],
          "annotations": [{"id": 1, "image_id": 5, "category_id": 2, "segmentation": rles[0], "iscrowd": 0},
                          {"id": 2, "image_id": 5, "category_id": 1, "segmentation": rles[1], "iscrowd": 1},
                          {"id": 3, "image_id": 5, "category_id": 1, "segmentation": rles[1], "score": 0.3}]}
    (g,) = read_coco_detections(_file(tmp_path, gt, "instances.json"), CATS).by_frame(["000005"])
    fd = decode_detections(g, (H, W))
    assert fd.class_ids.tolist() == [1, 3] and fd.scores.tolist() == [1.0, 0.3]  # the crowd region is out
    np.testing.assert_array_equal(fd.masks, m)
    results = [{k: v for k, v in a.items() if k != "score"} for a in gt["annotations"][:1]]
    with pytest.raises(DetectionsError, match=r"res\.json\[0\]: missing 'score'"):
        read_coco_detections(_file(tmp_path, results, "res.json"), CATS)


def _entry(**kw):
    return {"image_id": 1, "category_id": 1, "score": 0.5,
            "segmentation": {"size": [H, W], "counts": [H * W]}, **kw}


@pytest.mark.parametrize("entry,expected", [
    (_entry(score=1.5), r"dets\.json\[0\]: score 1\.5 is outside \[0, 1\]"),
    (_entry(score=-0.1), r"outside \[0, 1\]"),
    (_entry(category_id=None, category_name="kettle"),
     r"dets\.json\[0\]: category 'kettle' is not a category of the run \(the run's categories: can, camera, mug\)"),
    (_entry(category_id=9), r"category_id 9 is outside 1\.\.3 \(the run's categories: can, camera, mug"),
    (_entry(category_id=1, category_name="mug"), r"category_id 1 is 'can' but category_name is 'mug'"),
    (_entry(segmentation=None), r"box-only detections give no object pixels"),
    (_entry(segmentation={"size": [H, W], "counts": [5]}), r"RLE runs add up to 5 pixels, not H\*W"),
    (_entry(segmentation=[[1, 2, 3]]), r"dets\.json\[0\]\.segmentation\[0\]: a polygon is"),
])
def test_bad_entries_name_the_file_and_entry(tmp_path, entry, expected):
    if entry.get("category_id", 0) is None:
        del entry["category_id"]
    with pytest.raises(DetectionsError, match=expected):
        read_coco_detections(_file(tmp_path, [entry]), CATS)


def test_frame_level_errors(tmp_path):
    coco = read_coco_detections(_file(tmp_path, [_entry(), _entry(image_id=17)]), CATS)
    with pytest.raises(DetectionsError, match=r"dets\.json\[1\]: image_id 17 is not a frame of frames/ "
                                              r"\(frames: 000001, 000002\)"):
        coco.by_frame(["000001", "000002"], [1, 2], frames_label="frames/")
    with pytest.raises(DetectionsError, match=r"holds detections of 2 images \(1, 17\); a per-frame file"):
        coco.single_frame()
    (g,) = coco.by_frame(["000001", "000017"], [1, 17])[:1]
    with pytest.raises(DetectionsError, match=r"dets\.json\[0\]: mask is 40x30 \(RLE size \[30, 40\]\) but the "
                                              r"frame d\.png is 64x48"):
        decode_detections(g, (48, 64), frame="the frame d.png")
    no_image = read_coco_detections(_file(tmp_path, [{k: v for k, v in _entry().items() if k != "image_id"}]), CATS)
    assert len(no_image.single_frame()) == 1  # a per-frame file needs no image key
    with pytest.raises(DetectionsError, match="needs 'image_id' or 'file_name'"):
        no_image.by_frame(["a"])
    with pytest.raises(DetectionsError, match=r"nope\.json: cannot read detections: no such file"):
        read_coco_detections(tmp_path / "nope.json", CATS)
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DetectionsError, match=r"bad\.json: not valid JSON"):
        read_coco_detections(tmp_path / "bad.json", CATS)


# ------------------------------------------------------------------------------- evaluate.masks
@pytest.fixture(scope="module")
def fixture_run(tmp_path_factory, one_thread):
    from types import SimpleNamespace

    import shardfixture
    from test_estimator import make_run

    root = tmp_path_factory.mktemp("detrun")
    run = root / "run"
    info = shardfixture.make_dataset(run / "data" / "val", num_frames=2, frames_per_shard=2, width=80, height=60,
                                     seed=3, split="val")
    K = info.K
    cam = SimpleNamespace(camera=SimpleNamespace(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=80, height=60))
    make_run(run, CATS, [], data_cfg=cam, with_completion=False)
    return run


def test_evaluate_reads_a_coco_file_like_the_npz_folder(fixture_run, tmp_path):
    from drpose.data import FrameDataset
    from drpose.estimator import PoseEstimator
    from pipelines.stages.evaluate import evaluate_split

    est = PoseEstimator.from_run(fixture_run, device="cpu", max_source_points=400)
    split = fixture_run / "data" / "val"
    ds = FrameDataset(split)
    npz, frames = tmp_path / "npz", []
    npz.mkdir()
    for i in range(len(ds)):
        fr = ds[i]
        inst = fr["instances"]
        masks = (fr["mask"][None] == inst["index"][:, None, None].to(fr["mask"].dtype)).numpy()
        ids = inst["category"].numpy()
        scores = np.linspace(0.9, 0.6, len(ids))
        np.savez(npz / f"{fr['frame_index']:06d}.npz", masks=masks, class_ids=ids, scores=scores)
        frames.append(DetFrame(int(fr["frame_index"]), masks, ids, scores))
    ds.close()
    write_coco(tmp_path / "dets.json", coco_results(frames))
    kw = dict(oracle=False, plots=False, progress=False)
    a = evaluate_split(est, split, tmp_path / "a", masks=npz, **kw)
    b = evaluate_split(est, split, tmp_path / "b", masks=tmp_path / "dets.json", **kw)
    assert b["estimator"]["masks"] == str(tmp_path / "dets.json") and b["estimator"]["instances"] > 0
    assert (tmp_path / "a" / "predictions.jsonl").read_text() == (tmp_path / "b" / "predictions.jsonl").read_text()
    assert a["mean"] == b["mean"]
    bad = [dict(d, image_id=99) if k == 0 else d for k, d in enumerate(coco_results(frames))]
    write_coco(tmp_path / "bad.json", bad)
    with pytest.raises(DetectionsError, match=r"bad\.json\[0\]: image_id 99 is not a frame of the split"):
        evaluate_split(est, split, tmp_path / "c", masks=tmp_path / "bad.json", **kw)


def test_an_image_id_two_frames_share_is_an_error(tmp_path):
    # stems 12 and 000012 both read as id 12: an integer image_id cannot say which frame it means
    coco = read_coco_detections(_file(tmp_path, [_entry(image_id=12)]), CATS)
    with pytest.raises(DetectionsError, match=r"image_id 12 names several frames \(12, 000012\); give 'file_name'"):
        coco.by_frame(["12", "000012"], [12, 12])
    (a, b, c) = coco.by_frame(["12", "000012", "000013"], [None, 12, 13])
    assert (len(a), len(b), len(c)) == (0, 1, 0)
