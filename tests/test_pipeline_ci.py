"""README's main job end to end: ``drpose-pipeline all --config configs/ci.yaml``.

Runs the console command as a user would (a fresh process), then checks the run-directory
contract every later consumer relies on (docs/pipeline.md "Stages"), the evaluation metrics,
the skip-when-done rerun and ``status``. About a minute on an idle 2-core CPU.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from drpose.inference import read_inference_spec
from drpose.models import MODEL_REGISTRY, build_from_checkpoint, load_checkpoint
from pipelines.cli import app
from pipelines.runner import STAGES, read_marker

ROOT = Path(__file__).resolve().parents[1]
CI = ROOT / "configs" / "ci.yaml"
CATS = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
KEYS = ["3D25", "3D50", "3D75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]


def _command() -> list[str]:
    script = Path(sys.executable).parent / "drpose-pipeline"
    return [str(script)] if script.exists() else [sys.executable, "-m", "pipelines.cli"]


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    proc = subprocess.run(_command() + ["all", "--config", str(CI), "--runs-root", str(root), "--no-progress"],
                          capture_output=True, text=True, timeout=900, cwd=ROOT, env=dict(os.environ))
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return root / "ci", proc.stdout


@pytest.mark.slow
def test_ci_all_stages_and_run_directory_contract(ci_run):
    run, out = ci_run
    for s in STAGES:
        m = read_marker(run / s / "DONE.json")
        assert m is not None and m["stage"] == s, s
    assert "evaluate ran" in out and "legacy:" in out and "correct:" in out

    # data: train and held-out val splits
    for split in ("train", "val"):
        meta = json.loads((run / "data" / split / "dataset.json").read_text())
        assert meta["complete"] and [c["name"] for c in meta["categories"]] == CATS
    train_models = set(json.loads((run / "data" / "train" / "dataset.json").read_text())["models"])
    val_models = set(json.loads((run / "data" / "val" / "dataset.json").read_text())["models"])
    assert not {k for k in train_models & val_models if not k.startswith("distractor")}  # held-out instances

    # prior: weights_only-loadable priors in run-category order
    pri = torch.load(run / "prior" / "priors.pt", weights_only=True)
    assert pri["categories"] == CATS and pri["priors"].dtype == torch.float32
    assert pri["priors"].shape == (6, 256, 3) and torch.isfinite(pri["priors"]).all()
    assert load_checkpoint(run / "prior" / "model.pt", kind="prior")

    # completion / deformation / registration checkpoints rebuild and carry what the estimator reads
    comp, ck = build_from_checkpoint(run / "completion" / "model.pt", MODEL_REGISTRY, kind="completion")
    assert ck["extra"]["categories"] == ["bottle", "bowl", "camera", "can"]
    _, dk = build_from_checkpoint(run / "deformation" / "model.pt", MODEL_REGISTRY, kind="deformation")
    assert dk["extra"]["completion_categories"] == ["bottle", "bowl", "camera", "can"]
    assert dk["extra"]["points"] == 256 and dk["config"]["num_categories"] == 6
    _, rk = build_from_checkpoint(run / "registration" / "model.pt", MODEL_REGISTRY, kind="registration")
    assert rk["extra"]["scaling_factors"] is True and rk["config"]["max_source_points"] == 512
    # the run's inference settings, in one typed file
    spec = read_inference_spec(run)
    assert spec.categories == CATS and spec.completion_categories == ["bottle", "bowl", "camera", "can"]
    assert spec.points == 256 and spec.scaling_factors and spec.size_quantile == 1.0
    assert (spec.camera.width, spec.camera.height) == (640, 480)
    for s in ("prior", "completion", "deformation", "registration"):
        assert (run / s / "last.pt").exists() and (run / s / "best.pt").exists(), s
        summary = read_marker(run / s / "DONE.json")["summary"]
        assert summary["weights"] == "best" and summary["steps"] > 0
    dm = json.loads((run / "deformation" / "metrics.json").read_text())
    assert set(dm["chamfer"]["per_class"]) == set(CATS)

    # evaluate: every headline metric for both IoU conventions, per class, and the CD table
    m = json.loads((run / "evaluate" / "metrics.json").read_text())
    assert m["categories"] == CATS and m["symmetric"] == ["bottle", "bowl", "can"]
    for conv in ("legacy", "correct"):
        assert list(m["mean"][conv]) == KEYS
        assert all(v is None or 0 <= v <= 100 for v in m["mean"][conv].values())
        for c in CATS:
            assert set(m["per_class"][c][conv]) == set(KEYS)
    assert m["chamfer"]["unit"] == "1e-3" and list(m["chamfer"]["per_class"]) == CATS
    assert m["chamfer"]["mean"] is not None and m["chamfer"]["mean"] > 0
    assert (run / "evaluate" / "report.md").read_text().count("|") > 20
    # the oracle (GT NOCS through the same pose fitting) isolates the fitting: near perfect
    assert m["oracle"]["mean"]["correct"]["10deg5cm"] > 90

    # segment: a checkpoint, its COCO mask AP on val and a preview
    sm = json.loads((run / "segment" / "metrics.json").read_text())
    assert set(sm["mask_ap"]["per_category"]) == set(CATS) and sm["mask_ap"]["files"] == [
        "val_gt_instances.json", "val_detections.json"]
    assert (run / "segment" / "val_preview.png").stat().st_size > 0
    assert load_checkpoint(run / "segment" / "model.pt", kind="segmentation")["extra"]["categories"] == CATS
    # evaluate with the run's own masks (the default) beside GT masks, both IoU conventions
    assert m["estimator"]["masks"] == "predicted" and "segment_seconds_per_frame" in m["estimator"]
    assert set(m["gt_masks"]["mean"]) == {"legacy", "correct"}
    gm = json.loads((run / "evaluate" / "gt_masks" / "metrics.json").read_text())
    assert gm["mean"] == m["gt_masks"]["mean"] and gm["estimator"]["masks"] == "gt"
    # on the CPU with two or more threads the GT-mask pass ran in a process of its own (tests/test_eval_vis.py)
    side = read_marker(run / "evaluate" / "DONE.json")["threads"] >= 2 and not torch.cuda.is_available()
    assert (run / "evaluate" / "gt_masks" / "console.txt").is_file() == side
    report = (run / "evaluate" / "report.md").read_text()
    assert "## Detected masks vs ground-truth masks" in report and "| gt | correct |" in report
    # the mask AP in metrics.json is pycocotools' score of exactly the two files written
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    from drpose.eval.coco import mask_ap

    gt_file, det_file = run / "evaluate" / "gt_instances.json", run / "evaluate" / "detections.json"
    assert m["segmentation"]["files"] == [gt_file.name, det_file.name]
    again = mask_ap(gt_file, det_file)
    from drpose.eval.mask_errors import mask_errors

    assert mask_errors(gt_file, det_file) == m["segmentation"]["errors"]
    assert "Where the " in report and "GT instances went at mask IoU 0.5" in report
    assert {k: again[k] for k in ("AP", "AP50", "AP75")} == {k: m["segmentation"][k] for k in ("AP", "AP50", "AP75")}
    dets = json.loads(det_file.read_text())
    if dets:  # an independent COCOeval over the same files agrees
        coco = COCO(str(gt_file))
        ev = COCOeval(coco, coco.loadRes(str(det_file)), "segm")
        ev.evaluate(), ev.accumulate(), ev.summarize()
        assert ev.stats[1] * 100 == pytest.approx(m["segmentation"]["AP50"], abs=1e-9)
        assert set(dets[0]) >= {"image_id", "category_id", "score", "segmentation"}


@pytest.mark.slow
def test_ci_rerun_skips_everything_and_status(ci_run):
    run, _ = ci_run
    cli = CliRunner()
    r = cli.invoke(app, ["all", "--config", str(CI), "--runs-root", str(run.parent), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert all(f"[{s}] done (inputs unchanged), skipped" in r.output for s in STAGES)
    r = cli.invoke(app, ["status", str(run)])
    assert r.exit_code == 0, r.output
    lines = {ln.split()[0]: ln.split()[1] for ln in r.output.splitlines()[1:] if ln.strip()}
    assert lines == {s: "done" for s in STAGES}


@pytest.mark.slow
def test_ci_predict_and_evaluate_stage_commands(ci_run, tmp_path):
    import h5py
    import numpy as np
    from PIL import Image

    run, _ = ci_run
    with h5py.File(run / "data" / "val" / "shard-00000.h5", "r") as f:
        depth, mask, color = f["depth"][0], f["mask"][0], f["color"][0]
        g = f["instances"]
        rows = np.flatnonzero((g["frame"][...] == 0) & (g["category"][...] > 0))
        ks, cids = g["index"][...][rows], g["category"][...][rows]
    ids = np.zeros_like(mask)
    for j, k in enumerate(ks, 1):
        ids[mask == k] = j
    Image.fromarray(depth.astype(np.uint16)).save(tmp_path / "depth.png")
    Image.fromarray(ids).save(tmp_path / "masks.png")
    cats = ",".join(CATS[c - 1] for c in cids)
    cli = CliRunner()
    r = cli.invoke(app, ["predict", "--run", str(run), "--depth", str(tmp_path / "depth.png"), "--masks",
                         str(tmp_path / "masks.png"), "--categories", cats, "--out", str(tmp_path / "p.json"),
                         "--png", str(tmp_path / "p.png"), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "p.json").read_text())
    assert [i["category"] for i in res["instances"]] == cats.split(",")
    assert (tmp_path / "p.png").stat().st_size > 0
    # without masks: the run's segmenter finds the instances (colour needed), the overlay shows them
    Image.fromarray(color).save(tmp_path / "color.png")
    r = cli.invoke(app, ["predict", "--run", str(run), "--depth", str(tmp_path / "depth.png"), "--color",
                         str(tmp_path / "color.png"), "--out", str(tmp_path / "auto.json"), "--png",
                         str(tmp_path / "auto.png"), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    auto = json.loads((tmp_path / "auto.json").read_text())
    assert auto["mask_source"] == "segmenter" and auto["masks"] is None
    assert all(i["category"] in CATS and 0 <= i["score"] <= 1 for i in auto["instances"])
    assert np.asarray(Image.open(tmp_path / "auto.png")).shape == (480, 640, 3)
    r = cli.invoke(app, ["predict", "--run", str(run), "--depth", str(tmp_path / "depth.png"), "--out",
                         str(tmp_path / "x.json"), "--device", "cpu"])
    assert r.exit_code == 2 and "--color is required without --masks" in r.output, r.output
    r = cli.invoke(app, ["predict", "--run", str(run), "--depth", str(tmp_path / "depth.png"), "--masks",
                         str(tmp_path / "masks.png"), "--out", str(tmp_path / "x.json"), "--device", "cpu"])
    assert r.exit_code == 2 and "give --masks and --categories together" in r.output, r.output
    # the evaluate command's stage mode (done: skipped) and its error when both modes are given
    r = cli.invoke(app, ["evaluate", "--run", str(run), "--no-progress"])
    assert r.exit_code == 0 and "[evaluate] done (inputs unchanged), skipped" in r.output, r.output
    r = cli.invoke(app, ["evaluate", "--run", str(run), "--predictions", str(run / "evaluate" / "predictions.jsonl")])
    assert r.exit_code == 2 and "not both" in r.output


@pytest.mark.slow
def test_ci_mask_misses_benchmark(ci_run):
    """benchmarks/bench_mask_misses.py on the ci run: counts add up, shares are shares."""
    from benchmarks.bench_mask_misses import BANDS, HEIGHT_EDGES, measure, report

    run, _ = ci_run
    res = measure(run, "val", frames=3)
    assert res["frames"] == 3
    table = res["semantic"]["(no object)"]
    assert table.shape == (2, len(HEIGHT_EDGES) + 1) and table[1].sum() > 0
    for c, a in res["semantic"].items():
        assert c == "(no object)" or c in CATS
        assert np.all(a[0] <= a[1]) and np.all(a >= 0)
    for kind in ("proposal", "output"):
        for c, m in res["miss"][kind].items():
            f = res["found"][kind][c]
            assert m.shape == (2, BANDS) and np.all(m[0] <= m[1]) and 0 < f[0] <= f[1]
    text = report(res, run, "val")
    assert "| (no object) |" in text and "matched |" in text


@pytest.mark.slow
def test_ci_classifier_border_benchmark(ci_run, tmp_path, capsys):
    """benchmarks/bench_classifier_border.py on the ci run: every GT crop counted once, the
    accuracies are the classifier's, the wrong crops are drawn; a run without a classifier,
    a split not rendered and an unknown category are named."""
    from PIL import Image

    from benchmarks.bench_classifier_border import border_table, classify, draw_wrong, main, report, touches_border

    run, _ = ci_run
    assert main(["--run", str(tmp_path / "none")]) == 2
    assert main(["--run", str(run), "--split", "test"]) == 2
    assert main(["--run", str(run), "--category", "cup"]) == 2
    err = capsys.readouterr().err
    assert "none: no segment/classifier.pt (run the segment stage" in err and "no split 'test' under data/" in err
    assert "--category cup: not one of the run's" in err

    edge, inside = np.zeros((4, 5), bool), np.zeros((4, 5), bool)
    edge[1, 4], inside[1:3, 1:4] = True, True
    assert touches_border(edge) and not touches_border(inside)
    res = classify(run, "val")
    try:
        n = len(res["label"])
        assert n > 0 and res["pred"].shape == res["border"].shape == res["area"].shape == (n,)
        assert np.all(res["area"] > 0)
        t = border_table(res)
        assert sum(r["border"]["n"] + r["inside"]["n"] for r in t.values()) == n
        right = sum(round((r[w]["accuracy"] or 0) * r[w]["n"]) for r in t.values() for w in ("border", "inside"))
        assert right == int((res["pred"] == res["label"]).sum())
        assert "| category | at the border: n |" in report(res, run, "val")
        cat = res["categories"][int(np.bincount(res["label"]).argmax())]
        drawn = draw_wrong(res, cat, tmp_path / "w.png")
        j = res["categories"].index(cat)
        assert drawn == min(24, int(((res["label"] == j) & (res["pred"] != j)).sum()))
        assert not drawn or Image.open(tmp_path / "w.png").size[0] == 4 * 2 * 2 * res["net"].config.crop_size
    finally:
        res["ds"].close()


@pytest.mark.slow
def test_ci_mask_cleanup_benchmark(ci_run, tmp_path):
    """benchmarks/bench_mask_cleanup.py on the ci run: the stage's own setting reproduces the
    stage's detected-mask figures; a setting's folder is reused; bad settings are named."""
    from benchmarks.bench_mask_cleanup import evaluate_setting, parse_settings, report, setting_dir

    run, _ = ci_run
    spec = read_inference_spec(run)
    h, e = spec.detected_mask_min_height, spec.detected_mask_erosion
    out = setting_dir(tmp_path, h, e)
    before = torch.get_num_threads()
    torch.set_num_threads(read_marker(run / "evaluate" / "DONE.json")["threads"])  # the stage's floats
    try:
        m = evaluate_setting(run, "val", out, h, e)
    finally:
        torch.set_num_threads(before)
    stage = json.loads((run / "evaluate" / "metrics.json").read_text())
    assert m["mean"]["legacy"] == pytest.approx(stage["mean"]["legacy"])
    assert evaluate_setting(run, "val", out, h, e)["mean"] == m["mean"]  # read back, not re-run
    text = report([(h, e, m)])
    assert "| min height (m) | erosion (px) | 10deg5cm |" in text and f"| {h:g} | {e} |" in text
    assert parse_settings("0.004:1,0:2") == [(0.004, 1), (0.0, 2)]
    with pytest.raises(SystemExit, match="'0.004' is not MIN_HEIGHT:EROSION"):
        parse_settings("0.004")


@pytest.mark.slow
def test_ci_segment_benchmark_scores_more_val_frames(ci_run, tmp_path):
    """bench_segment.py --val-frames on the ci run: the run's segmenter through the stage's own
    report; with the stage's frame count it reproduces the stage's mask AP, and the files it
    writes re-score (pycocotools) to the figures it reports."""
    from benchmarks.bench_segment import score_val
    from drpose.eval.coco import mask_ap

    run, _ = ci_run
    stage = json.loads((run / "segment" / "metrics.json").read_text())["mask_ap"]
    n = len(json.loads((run / "segment" / "val_gt_instances.json").read_text())["images"])
    ap = score_val(run, n, tmp_path / "scores", torch.device("cpu"))
    assert ap["frames"] == n and ap["machine"]
    for k in ("AP", "AP50", "AP75"):
        assert ap[k] == pytest.approx(stage[k], abs=1e-9)
    written = json.loads((tmp_path / "scores" / "mask_ap.json").read_text())
    assert written["AP50"] == pytest.approx(ap["AP50"])
    rescored = mask_ap(tmp_path / "scores" / "val_gt_instances.json", tmp_path / "scores" / "val_detections.json")
    assert rescored["AP"] == pytest.approx(ap["AP"], abs=1e-6)
    fewer = score_val(run, n - 3, tmp_path / "fewer", torch.device("cpu"))  # the count is the one asked for
    assert len(json.loads((tmp_path / "fewer" / "val_gt_instances.json").read_text())["images"]) == n - 3
    assert fewer["frames"] == n - 3 and 0.0 <= fewer["AP"] <= 100.0
