"""pipelines/predict.py: one-frame prediction from files (JSON + overlay PNG) and its errors."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_estimator import K_SMALL, make_run, synthetic_frame  # noqa: E402

from drpose.inference import InferenceSpecError, read_inference_spec, write_inference_spec  # noqa: E402
from pipelines.predict import PredictInputError, parse_intrinsics, predict_frame  # noqa: E402

CATS = ["can", "camera", "mug"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from datagen.config import DataConfig

    root = tmp_path_factory.mktemp("predict")
    data_cfg = DataConfig.model_validate({
        "categories": [{"name": c, "models": 2} for c in CATS],
        "camera": {"width": 320, "height": 240, "fx": 288.75, "fy": 288.75, "cx": 159.5, "cy": 119.5},
    })
    run = make_run(root / "runs" / "tiny", CATS, ["can", "camera"], data_cfg=data_cfg)
    depth, inst = synthetic_frame([(100, 110, 0.06, 0.6), (230, 120, 0.05, 0.8), (290, 20, 0.003, 0.9)])
    paths = {"run": run, "depth": root / "depth.png", "masks": root / "masks.png", "color": root / "color.png"}
    Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(paths["depth"])
    Image.fromarray(inst).save(paths["masks"])
    rgb = np.full((*depth.shape, 3), 90, np.uint8)
    Image.fromarray(rgb).save(paths["color"])
    np.save(root / "depth_m.npy", np.round(depth * 1000) / 1000)
    paths["depth_npy"] = root / "depth_m.npy"
    return paths


def test_predict_writes_json_and_overlay(files, tmp_path):
    out_json, out_png = tmp_path / "pred.json", tmp_path / "pred.png"
    res = predict_frame(files["run"], files["depth"], files["masks"], ["can", "mug", "camera"],
                        color_path=files["color"], out_json=out_json, out_png=out_png, device="cpu")
    data = json.loads(out_json.read_text())  # strict JSON: NaN written as null
    assert data == json.loads(json.dumps(res))
    np.testing.assert_allclose(data["K"], K_SMALL)  # from the run's inference.json
    inst = data["instances"]
    assert [i["instance"] for i in inst] == [1, 2, 3]
    assert [i["category"] for i in inst] == ["can", "mug", "camera"]
    assert inst[2]["status"] == "too_few_points" and inst[2]["sRT"][0][0] is None
    for i in inst[:2]:
        assert i["status"] in ("ok", "ransac_failed") and len(i["size"]) == 3 and i["num_points"] > 100
        if i["status"] == "ok":
            sRT = np.array(i["sRT"])
            np.testing.assert_allclose(sRT[:3, :3], i["scale"] * np.array(i["R"]), atol=1e-9)
            np.testing.assert_allclose(i["metric_size"], i["scale"] * np.array(i["size"]), rtol=1e-9)
    img = np.asarray(Image.open(out_png))
    assert img.shape == (240, 320, 3) and (img != 90).any()  # something was drawn on the colour image


def test_depth_colormap_overlay_npy_depth_and_explicit_intrinsics(files, tmp_path):
    out_png = tmp_path / "o.png"
    a = predict_frame(files["run"], files["depth"], files["masks"], ["can", "mug", "camera"],
                      intrinsics="288.75,288.75,159.5,119.5", out_png=out_png, device="cpu")
    b = predict_frame(files["run"], files["depth_npy"], files["masks"], ["can", "mug", "camera"],
                      intrinsics=K_SMALL, depth_scale=1.0, device="cpu")
    assert Image.open(out_png).size == (320, 240)
    for x, y in zip(a["instances"], b["instances"]):  # same depth in mm (PNG) and metres (.npy)
        assert x["status"] == y["status"] and x["num_points"] == y["num_points"]
        np.testing.assert_allclose(np.array(x["size"], float), np.array(y["size"], float), atol=1e-5)


def test_errors_name_the_bad_file(files, tmp_path):
    run, depth, masks = files["run"], files["depth"], files["masks"]
    three = ["can", "mug", "camera"]
    with pytest.raises(PredictInputError, match="nope.png: depth file not found"):
        predict_frame(run, tmp_path / "nope.png", masks, three, device="cpu")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(PredictInputError, match="bad.png: cannot read masks"):
        predict_frame(run, depth, bad, three, device="cpu")
    small = tmp_path / "small.png"
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(small)
    with pytest.raises(PredictInputError, match="small.png: masks are 10x10 but the depth is 320x240"):
        predict_frame(run, depth, small, three, device="cpu")
    with pytest.raises(PredictInputError, match="masks.png: instance id 3 but only 2 categories"):
        predict_frame(run, depth, masks, ["can", "mug"], device="cpu")
    rgb_mask = tmp_path / "rgb_mask.png"
    Image.fromarray(np.zeros((240, 320, 3), np.uint8)).save(rgb_mask)
    with pytest.raises(PredictInputError, match="rgb_mask.png: masks must be a single-channel"):
        predict_frame(run, depth, rgb_mask, three, device="cpu")
    with pytest.raises(PredictInputError, match="small.png: color is 10x10"):
        predict_frame(run, depth, masks, three, color_path=small, device="cpu")
    with pytest.raises(PredictInputError, match=r"\['laptop'\] are not categories of the run"):
        predict_frame(run, depth, masks, ["can", "laptop", "mug"], device="cpu")
    zero = tmp_path / "zero.png"
    Image.fromarray(np.zeros((240, 320), np.uint16)).save(zero)
    with pytest.raises(PredictInputError, match="zero.png: depth has no valid"):
        predict_frame(run, zero, masks, three, device="cpu")
    with pytest.raises(PredictInputError, match="fx,fy,cx,cy"):
        parse_intrinsics("1,2,3")
    with pytest.raises(PredictInputError, match="positive focal"):
        parse_intrinsics("0,1,2,3")
    norun = tmp_path / "norun"
    norun.mkdir()
    with pytest.raises(InferenceSpecError, match=r"norun/inference\.json: missing \(not a drpose run\?\)"):
        predict_frame(norun, depth, masks, three, device="cpu")


def test_predict_sizes_boxes_with_the_runs_size_quantile(files, tmp_path):
    import shutil

    run = tmp_path / "robust"
    shutil.copytree(files["run"], run)
    spec = read_inference_spec(run)
    assert spec.size_quantile == 1.0  # the default: the reference's 2 max |S|
    write_inference_spec(run, spec.model_copy(update={"size_quantile": 0.9}))
    res = predict_frame(run, files["depth"], files["masks"], ["can", "mug", "camera"], device="cpu")
    ref = predict_frame(files["run"], files["depth"], files["masks"], ["can", "mug", "camera"], device="cpu")
    for a, b in zip(res["instances"][:2], ref["instances"][:2]):
        assert (np.array(a["size"]) < np.array(b["size"])).all()


def _one_error_line(r, expected):
    assert r.exit_code == 2, r.output
    assert r.stderr.strip().splitlines() == [f"error: {expected}"], r.stderr
    assert "Traceback" not in r.output


def test_cli_errors_are_one_line(files, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from pipelines.cli import app

    def predict(run, out):
        return CliRunner().invoke(app, ["predict", "--run", str(run), "--depth", str(files["depth"]), "--masks",
                                        str(files["masks"]), "--categories", "can,mug,camera", "--out", str(out),
                                        "--device", "cpu"])

    blocker = tmp_path / "file"
    blocker.write_text("a file where the output folder should be")
    _one_error_line(predict(files["run"], blocker / "pred.json"), f"{blocker}: not a directory")

    run = tmp_path / "corrupt"
    shutil.copytree(files["run"], run)
    model = run / "registration" / "model.pt"
    model.write_bytes(model.read_bytes()[:300])  # truncated, e.g. a copy that was cut off
    r = predict(run, tmp_path / "p.json")
    _one_error_line(r, f"{model}: cannot read checkpoint (corrupt or not a torch file): PytorchStreamReader "
                       "failed reading zip archive: failed finding central directory")
    (run / "prior" / "priors.pt").write_bytes(b"garbage")
    r = predict(run, tmp_path / "p.json")  # read first; torch's weights_only advice is dropped
    lines = r.stderr.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert lines[0].startswith(f"error: {run / 'prior' / 'priors.pt'}: cannot read priors (corrupt or not a torch file): ")
    assert "weights_only" not in r.output and "Traceback" not in r.output

    (run / "inference.json").write_bytes(b"\x89PNG\r\n")
    _one_error_line(predict(run, tmp_path / "p.json"), f"{run / 'inference.json'}: not a text file "
                                                       "(line 1, byte 0x89 is not UTF-8)")
    assert not (tmp_path / "p.json").exists()


def test_evaluate_stage_checks_the_split_like_every_stage(files, tmp_path):
    import shutil

    import torch

    from pipelines.config import PipelineConfig
    from pipelines.runner import StageContext
    from pipelines.stages.evaluate import run as evaluate_stage
    from pipelines.stages import StageError

    run = tmp_path / "nodata"
    shutil.copytree(files["run"], run)
    cfg = PipelineConfig.model_validate({"name": "nodata", "device": "cpu",
                                         "data": {"categories": [{"name": c, "models": 2} for c in CATS]}})
    ctx = StageContext(stage="evaluate", run_dir=run, stage_dir=run / "evaluate", cfg=cfg, device=torch.device("cpu"),
                       log=lambda *a, **k: None)
    with pytest.raises(StageError, match=r"nodata/data/val: no rendered dataset for split 'val'"):
        evaluate_stage(ctx, progress=False)
