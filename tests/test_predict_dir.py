"""pipelines/predict.py on real-camera inputs: folders of frames (predict_folder, `predict --input-dir`),
camera files, COCO detections, and the one-line errors of each."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_estimator import make_run, synthetic_frame  # noqa: E402

from drpose.camera import CameraError  # noqa: E402
from drpose.eval.coco import coco_results, DetFrame, write_coco  # noqa: E402
from drpose.eval.detections import DetectionsError  # noqa: E402
from drpose.eval.predictions import validate_record  # noqa: E402
from pipelines.predict import PredictInputError, find_frames, predict_folder, predict_frame  # noqa: E402

CATS = ["can", "camera", "mug"]
H, W = 120, 160
K = np.array([[144.4, 0.0, 79.5], [0.0, 144.4, 59.5], [0.0, 0.0, 1.0]])
OBJECTS = [[(50, 60, 0.05, 0.6), (115, 55, 0.045, 0.7)], [(40, 70, 0.04, 0.55), (120, 50, 0.05, 0.65)]]


@pytest.fixture(scope="module")
def run(tmp_path_factory, one_thread):
    cam = SimpleNamespace(camera=SimpleNamespace(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=W, height=H))
    return make_run(tmp_path_factory.mktemp("pdir") / "runs" / "cam", CATS, [], data_cfg=cam, with_completion=False)


@pytest.fixture(scope="module")
def est(run):
    from drpose.estimator import PoseEstimator

    return PoseEstimator.from_run(run, device="cpu", max_source_points=300)


def _frame_files(d: Path, stem: str, objects, flat: bool = False, depth_scale: float = 0.001) -> dict[str, Path]:
    depth, inst = synthetic_frame(objects, h=H, w=W, K=K)
    rgb = np.full((H, W, 3), 70, np.uint8)
    rgb[inst > 0] = 200
    paths = {k: (d / f"{stem}_{k}.png" if flat else d / ("masks" if k == "mask" else k) / f"{stem}.png")
             for k in ("color", "depth", "mask")}
    for p in paths.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(depth / depth_scale).astype(np.uint16)).save(paths["depth"])
    Image.fromarray(rgb).save(paths["color"])
    Image.fromarray(inst).save(paths["mask"])
    return paths


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    files = [_frame_files(d, f"{i:06d}", OBJECTS[i]) for i in range(2)]
    Image.fromarray(np.zeros((H, W), np.uint16)).save(d / "depth" / "000002.png")  # no valid depth
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(d / "color" / "000002.png")
    Image.fromarray(np.zeros((H, W), np.uint8)).save(d / "masks" / "000002.png")
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(d / "color" / "000003.png")  # colour without depth
    (d / "color" / "notes.txt").write_text("ignored")
    return d, files


def test_find_frames_pairs_by_stem(folder, tmp_path):
    d, _ = folder
    frames = find_frames(d)
    assert [f.stem for f in frames] == ["000000", "000001", "000002", "000003"]
    assert frames[0].color[0].name == frames[0].depth[0].name == frames[0].masks[0].name == "000000.png"
    assert frames[3].depth == [] and frames[3].color
    for i, stem in enumerate(["f10", "f2"]):  # flat NOCS-style names, natural order
        _frame_files(tmp_path, stem, OBJECTS[i], flat=True)
    flat = find_frames(tmp_path)
    assert [f.stem for f in flat] == ["f2", "f10"] and flat[0].masks[0].name == "f2_mask.png"


def test_find_frames_reads_the_export_coco_layout(tmp_path):
    """images/ stands for color/ (what `drpose-data export-coco --depth` writes); color/ wins when both exist."""
    for kind in ("images", "depth"):
        (tmp_path / kind).mkdir()
        for stem in ("000001", "000000"):
            Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / kind / f"{stem}.png")
    frames = find_frames(tmp_path)
    assert [(f.stem, f.color[0].parent.name, f.depth[0].parent.name) for f in frames] == [
        ("000000", "images", "depth"), ("000001", "images", "depth")]
    (tmp_path / "color").mkdir()
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "color" / "000000.png")
    assert [(f.stem, [p.parent.name for p in f.color]) for f in find_frames(tmp_path)] == [
        ("000000", ["color"]), ("000001", [])]


def test_folder_loads_once_skips_bad_frames_and_writes_evaluate_records(run, folder, tmp_path, monkeypatch):
    from drpose.estimator import PoseEstimator

    d, files = folder
    loads = []
    real = PoseEstimator.from_run.__func__

    def counting(cls, *a, **k):
        loads.append(a)
        return real(cls, *a, **k)

    monkeypatch.setattr(PoseEstimator, "from_run", classmethod(counting))
    warned: list[str] = []
    out = tmp_path / "out"
    s = predict_folder(run, d, out, categories=["can", "mug"], progress=False, device="cpu", warn=warned.append)
    assert len(loads) == 1  # the networks load once for the folder
    assert (s["frames"], s["predicted"], s["failed"]) == (4, 2, 2) and s["instances"] == 4
    assert [f["frame"] for f in s["failures"]] == ["000002", "000003"]
    assert "000002.png: depth has no valid (> 0) pixel" in s["failures"][0]["error"]
    assert "no depth file for frame '000003'" in s["failures"][1]["error"]
    assert len(warned) == 2 and warned[0].startswith("skipped frame '000002': ")
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(s))
    assert s["frames_per_second"] > 0 and s["mask_source"] == ["user"]
    assert list(s["step_seconds"]) == ["reading", "points", "networks", "fitting", "writing", "other"]
    assert all(v >= 0 for v in s["step_seconds"].values())
    assert sum(s["step_seconds"].values()) == pytest.approx(s["seconds"], rel=1e-6)
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["000000.png", "000001.png"]

    lines = [json.loads(x) for x in (out / "predictions.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in lines] == ["000000", "000001"]
    rec = lines[0]
    assert rec["pred_categories"] == ["can", "mug"] and rec["pred_class_ids"] == [1, 3]
    assert not any(k.startswith("gt_") for k in rec)  # no ground truth for real frames
    assert len(rec["pred_RTs"]) == len(rec["pred_scales"]) == len(rec["pred_scores"]) == 2
    # with a frame's GT added, it is a record `evaluate --predictions` reads
    gt = {"gt_class_ids": [1], "gt_RTs": [np.eye(4).tolist()], "gt_scales": [[0.1, 0.1, 0.1]],
          "gt_handle_visibility": [1]}
    r = validate_record({**rec, **gt}, "line 1", num_categories=3)
    assert r.pred_RTs.shape == (2, 4, 4) and r.pred_class_ids.tolist() == [1, 3]
    # frame 0 of the folder (seed 0) is exactly predict_frame on its files
    one = predict_frame(run, files[0]["depth"], files[0]["mask"], ["can", "mug"], device="cpu")
    assert [i["sRT"] for i in one["instances"]] == rec["pred_RTs"]
    assert [i["size"] for i in one["instances"]] == rec["pred_scales"]


class _StubSegmenter:
    """Stands in for segment/model.pt: the frame's objects from their depth (every blob one 'camera')."""

    inputs = "rgbd"

    def __call__(self, color, depth):
        from scipy import ndimage

        from drpose.models.segmentation import Detections

        lab, n = ndimage.label(np.asarray(depth) > 0)
        masks = lab[None] == np.arange(1, n + 1)[:, None, None]
        masks = masks[np.argsort([np.nonzero(m)[1].mean() for m in masks])]  # left to right, as OBJECTS
        return Detections(masks, np.full(n, 2, np.int64), np.full(n, 0.7))


def test_folder_with_the_segmenter_and_with_coco_detections(run, est, tmp_path, monkeypatch):
    d = tmp_path / "flat"
    files = [_frame_files(d, f"{i:06d}", OBJECTS[i], flat=True) for i in range(2)]
    monkeypatch.setattr(est, "segmenter", _StubSegmenter())
    s = predict_folder(run, d, tmp_path / "seg", estimator=est, progress=False, overlays=False)
    assert s["predicted"] == 2 and s["instances"] == 4 and s["mask_source"] == ["segmenter"]
    assert "segmentation" in s["step_seconds"] and not (tmp_path / "seg" / "overlays").exists()
    # the same masks from a detector's COCO results, frames named by file name
    dets = []
    for f in files:
        inst = np.asarray(Image.open(f["mask"]))
        m = inst[None] == np.arange(1, 3)[:, None, None]
        dets += [dict(e, file_name=f["color"].name) for e in coco_results([DetFrame(0, m, np.array([2, 2]),
                                                                                     np.array([0.7, 0.7]))])]
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    c = predict_folder(run, d, tmp_path / "coco", estimator=est, detections=tmp_path / "dets.json", progress=False)
    assert c["mask_source"] == ["detections"] and "segmentation" not in c["step_seconds"]
    seg_lines = (tmp_path / "seg" / "predictions.jsonl").read_text().splitlines()
    coco_lines = (tmp_path / "coco" / "predictions.jsonl").read_text().splitlines()
    for a, b in zip(seg_lines, coco_lines):
        a, b = json.loads(a), json.loads(b)
        assert a["pred_RTs"] == b["pred_RTs"] and a["pred_scores"] == b["pred_scores"]
    # a per-frame folder of detections: a missing file skips that frame only
    per = tmp_path / "per"
    per.mkdir()
    (per / "000000.json").write_text(json.dumps([x for x in dets if x["file_name"].startswith("000000")]))
    p = predict_folder(run, d, tmp_path / "per_out", estimator=est, detections=per, progress=False)
    assert p["predicted"] == 1 and "000001.json: no detections file" in p["failures"][0]["error"]
    # a detections file naming a frame the folder does not have stops before any frame is predicted
    (tmp_path / "other.json").write_text(json.dumps([dict(dets[0], file_name="000009_color.png")]))
    with pytest.raises(DetectionsError, match=r"other\.json\[0\]: file_name '000009' is not a frame of"):
        predict_folder(run, d, tmp_path / "x", estimator=est, detections=tmp_path / "other.json", progress=False)


def test_camera_file_depth_unit_and_distortion(run, est, tmp_path):
    f = _frame_files(tmp_path / "f", "a", OBJECTS[0], depth_scale=0.0001)  # 0.1 mm units, as some sensors write
    cam = tmp_path / "cam.yaml"
    cam.write_text(f"width: {W}\nheight: {H}\nfx: {K[0, 0]}\nfy: {K[1, 1]}\ncx: {K[0, 2]}\ncy: {K[1, 2]}\n"
                   "depth_scale: 0.0001\n")
    a = predict_frame(run, f["depth"], f["mask"], ["can", "mug"], camera=cam, estimator=est)
    assert a["depth_scale"] == 0.0001 and a["camera"]["source"] == str(cam)
    ref = predict_frame(run, f["depth"], f["mask"], ["can", "mug"], depth_scale=0.0001, estimator=est)
    assert [i["sRT"] for i in a["instances"]] == [i["sRT"] for i in ref["instances"]]  # same camera as the run's
    with pytest.raises(PredictInputError, match=r"cam\.yaml: depth_scale is 0\.0001 but a depth scale of 0\.001"):
        predict_frame(run, f["depth"], f["mask"], ["can", "mug"], camera=cam, depth_scale=0.001, estimator=est)
    lens = tmp_path / "lens.yaml"
    lens.write_text(cam.read_text() + "distortion: {model: opencv, coefficients: [-0.3, 0.1, 0, 0, 0]}\n")
    b = predict_frame(run, f["depth"], f["mask"], ["can", "mug"], camera=lens, estimator=est)
    assert b["camera"]["distortion"]["model"] == "opencv"
    assert [i["num_points"] for i in b["instances"]] == [i["num_points"] for i in a["instances"]]  # same pixels,
    assert [i["sRT"] for i in b["instances"]] != [i["sRT"] for i in a["instances"]]  # other rays
    big = tmp_path / "big.yaml"
    big.write_text(cam.read_text().replace(f"width: {W}", "width: 320").replace(f"height: {H}", "height: 240"))
    with pytest.raises(CameraError, match=rf"depth/a\.png: depth is {W}x{H} but the camera \(.*big\.yaml\) is 320x240"):
        predict_frame(run, f["depth"], f["mask"], ["can", "mug"], camera=big, estimator=est)


# ------------------------------------------------------------------------------- the command line
def _cli(*args: str):
    from typer.testing import CliRunner

    from pipelines.cli import app

    return CliRunner().invoke(app, ["predict", *map(str, args), "--device", "cpu", "--no-progress"])


def _one_error_line(r, expected: str) -> None:
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.output, r.stderr
    assert expected in lines[0], lines[0]


def test_cli_folder_run_and_its_errors(run, folder, tmp_path):
    d, files = folder
    r = _cli("--run", run, "--input-dir", d, "--categories", "can,mug", "--out", tmp_path / "o")
    assert r.exit_code == 0, r.output
    assert "predicted 2 of 4 frames (2 failed)" in r.stdout and "frames/s" in r.stdout and "networks" in r.stdout
    assert "warning: skipped frame '000002'" in r.stderr
    assert (tmp_path / "o" / "predictions.jsonl").is_file()

    empty = tmp_path / "empty"
    (empty / "color").mkdir(parents=True)
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(empty / "color" / "x.png")
    _one_error_line(_cli("--run", run, "--input-dir", empty, "--out", tmp_path / "e"),
                    f"error: {empty}: no frames: no file stem has both a colour and a depth file")
    _one_error_line(_cli("--run", run, "--input-dir", d), "--out DIR is required with --input-dir")
    _one_error_line(_cli("--run", run, "--input-dir", d, "--out", tmp_path / "i", "--intrinsics", "144,144"),
                    "error: intrinsics '144,144': expected 4 numbers 'fx,fy,cx,cy', got 2")  # once, not per frame
    assert not (tmp_path / "i").exists()
    bad_cam = tmp_path / "bad.yaml"
    bad_cam.write_text(f"width: {W}\nheight: {H}\nfx: {K[0, 0]}\nfy: {K[1, 1]}\ncx: {K[0, 2]}\ncy: 0\n"
                       "depth_scale: 0.001\n")
    _one_error_line(_cli("--run", run, "--input-dir", d, "--out", tmp_path / "c", "--camera", bad_cam),
                    f"error: {bad_cam}: cy: Input should be greater than 0")
    odd = tmp_path / "odd.json"
    odd.write_text(json.dumps({"resolution": [W, H]}))
    _one_error_line(_cli("--run", run, "--depth", files[0]["depth"], "--color", files[0]["color"], "--camera", odd),
                    f"error: {odd}: unknown camera file layout")
    dets = [dict(e, score=1.5) for e in coco_results([DetFrame(0, np.ones((1, H, W), bool), np.array([1]),
                                                               np.array([1.0]))])]
    write_coco(tmp_path / "d.json", dets)
    _one_error_line(_cli("--run", run, "--input-dir", d, "--out", tmp_path / "c", "--detections", tmp_path / "d.json"),
                    f"error: {tmp_path / 'd.json'}[0]: score 1.5 is outside [0, 1]")
    dets = [dict(e, image_id=0) for e in coco_results([DetFrame(0, np.ones((1, 10, 10), bool), np.array([1]),
                                                                np.array([0.5]))])]
    write_coco(tmp_path / "s.json", dets)
    _one_error_line(_cli("--run", run, "--input-dir", d, "--out", tmp_path / "c", "--detections", tmp_path / "s.json"),
                    f"error: {tmp_path / 's.json'}[0]: mask is 10x10 (RLE size [10, 10]) but the frame "
                    f"{files[0]['depth']} is {W}x{H}")
    only_bad = tmp_path / "bad_frames"
    (only_bad / "depth").mkdir(parents=True)
    (only_bad / "color").mkdir()
    Image.fromarray(np.zeros((H, W), np.uint16)).save(only_bad / "depth" / "z.png")
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(only_bad / "color" / "z.png")
    (only_bad / "masks").mkdir()
    Image.fromarray(np.zeros((H, W), np.uint8)).save(only_bad / "masks" / "z.png")
    r = _cli("--run", run, "--input-dir", only_bad, "--categories", "can", "--out", tmp_path / "z")
    assert r.exit_code == 2 and "Traceback" not in r.output  # each skipped frame's warning, then the verdict
    assert r.stderr.strip().splitlines() == [
        f"warning: skipped frame 'z': {only_bad / 'depth' / 'z.png'}: depth has no valid (> 0) pixel",
        f"error: {only_bad}: no frame could be predicted (1 failed; first: {only_bad / 'depth' / 'z.png'}: depth has "
        "no valid (> 0) pixel)"]


def test_cli_folder_reports_and_skips_corrupt_depth_files(run, folder, tmp_path):
    d, files = folder
    bad = tmp_path / "corrupt"
    for k in ("color", "depth", "masks"):
        (bad / k).mkdir(parents=True)
    for stem in ("a", "b", "c"):
        for k, key in (("color", "color"), ("depth", "depth"), ("masks", "mask")):
            (bad / k / f"{stem}.png").write_bytes(files[0][key].read_bytes())
    raw = (bad / "depth" / "b.png").read_bytes()
    (bad / "depth" / "b.png").write_bytes(raw[: len(raw) // 2])  # truncated mid-stream
    (bad / "depth" / "c.png").write_bytes(b"not a png at all")
    r = _cli("--run", run, "--input-dir", bad, "--categories", "can,mug", "--out", tmp_path / "o")
    assert r.exit_code == 0, r.output
    assert "predicted 1 of 3 frames (2 failed)" in r.stdout and "frames/s" in r.stdout
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert warnings[0].startswith(f"warning: skipped frame 'b': {bad / 'depth' / 'b.png'}: cannot read depth (")
    assert warnings[1] == (f"warning: skipped frame 'c': {bad / 'depth' / 'c.png'}: cannot read depth (not an image "
                           "file PIL can decode)")
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert (s["predicted"], s["failed"], [f["frame"] for f in s["failures"]]) == (1, 2, ["b", "c"])
    assert [json.loads(x)["frame"] for x in (tmp_path / "o" / "predictions.jsonl").read_text().splitlines()] == ["a"]


def test_cli_single_frame_of_another_size_is_an_error_not_a_guess(run, tmp_path):
    depth, inst = synthetic_frame(OBJECTS[0], h=100, w=200, K=K)
    Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(tmp_path / "d.png")
    Image.fromarray(inst).save(tmp_path / "m.png")
    r = _cli("--run", run, "--depth", tmp_path / "d.png", "--masks", tmp_path / "m.png", "--categories", "can,mug",
             "--out", tmp_path / "p.json")
    _one_error_line(r, f"error: {tmp_path / 'd.png'}: depth is 200x100 but the camera (the run's camera, "
                       f"{run / 'inference.json'}) is {W}x{H}: give this camera's intrinsics")
    r = _cli("--run", run, "--depth", tmp_path / "d.png", "--masks", tmp_path / "m.png", "--categories", "can,mug",
             "--intrinsics", "144.4,144.4,99.5,49.5", "--out", tmp_path / "p.json")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "p.json").read_text())["camera"]["width"] == 200


def test_the_docs_python_api_example_runs(run, folder, tmp_path, monkeypatch):
    """docs/inference.md's Python API block, run as written on a tiny random-weight run (the
    segmenter stubbed), with the file names it uses."""
    import re
    import shutil

    from drpose.estimator import PoseEstimator

    d, files = folder
    text = (Path(__file__).resolve().parents[1] / "docs" / "inference.md").read_text()
    code = [b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "PoseEstimator.from_run" in b][0]
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "small").symlink_to(run)
    (tmp_path / "realsense.json").write_text(json.dumps(
        {"width": W, "height": H, "ppx": K[0, 2], "ppy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
         "model": "distortion.inverse_brown_conrady", "coeffs": [0.02, 0, 0, 0, 0], "depth_scale": 0.001}))
    shutil.copyfile(files[0]["color"], tmp_path / "color.png")
    shutil.copyfile(files[0]["depth"], tmp_path / "depth.png")
    inst = np.asarray(Image.open(files[0]["mask"]))
    write_coco(tmp_path / "maskrcnn.json", coco_results([DetFrame(0, inst[None] == np.array([1, 2])[:, None, None],
                                                                  np.array([1, 3]), np.array([0.9, 0.4]))]))
    for k in ("color", "depth"):
        (tmp_path / "frames" / k).mkdir(parents=True)
        for f in files:
            shutil.copyfile(f[k], tmp_path / "frames" / k / f[k].name)
    real = PoseEstimator.from_run.__func__

    def with_stub(cls, *a, **kw):
        est = real(cls, *a, **{**kw, "device": "cpu"})
        est.segmenter = _StubSegmenter()
        return est

    monkeypatch.setattr(PoseEstimator, "from_run", classmethod(with_stub))
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "docs/inference.md", "exec"), scope)  # noqa: S102 - the docs' own example
    assert len(scope["poses"]) == 1 and scope["poses"][0].category == "can"  # min_score 0.5 drops the mug
    assert scope["summary"]["predicted"] == 2 and scope["summary"]["frames_per_second"] > 0
    assert (tmp_path / "pred" / "predictions.jsonl").is_file()
