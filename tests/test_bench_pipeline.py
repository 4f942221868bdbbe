"""The pure parts of benchmarks/bench_pipeline.py: reading an evaluation, the README block, the
committed result files."""
from __future__ import annotations

import gzip
import json

from benchmarks import bench_pipeline as bp
from pipelines.runner import STAGES

KEYS = ("3D25", "3D50", "3D75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")


def _metrics(base: float, **extra) -> dict:
    mean = {conv: {k: base + i for i, k in enumerate(KEYS)} for conv in ("legacy", "correct")}
    per = {c: {conv: {k: base + j for k in KEYS} for conv in ("legacy", "correct")} for j, c in enumerate(("mug", "can"))}
    return {"iou_conventions": ["legacy", "correct"], "mean": mean, "per_class": per,
            "estimator": {"instances": 7}, **extra}


def _write_eval(tmp_path, detected: bool):
    ev = tmp_path / "run" / "evaluate"
    (ev / "gt_masks").mkdir(parents=True)
    oracle = {"mean": {conv: {k: 100.0 for k in KEYS} for conv in ("legacy", "correct")}}
    if detected:
        top = _metrics(10.0, oracle=oracle, chamfer={"mean": 1.5}, gt_masks={"mean": {}},
                       segmentation={"AP": 40.0, "AP50": 60.0, "AP75": 30.0})
        (ev / "gt_masks" / "metrics.json").write_text(json.dumps(_metrics(50.0)))
        (ev / "gt_masks" / "predictions.jsonl").write_text("{}\n")
        (ev / "detections.json").write_text("[]")
    else:
        top = _metrics(50.0, oracle=oracle, chamfer={"mean": 1.5})
    (ev / "metrics.json").write_text(json.dumps(top))
    (ev / "predictions.jsonl").write_text("x" * 20000)
    return ev


def test_accuracy_takes_the_gt_mask_figures_from_gt_masks_beside_a_detected_mask_evaluation(tmp_path):
    a = bp.accuracy(_write_eval(tmp_path, detected=True))
    assert a["metrics"]["legacy"]["10deg5cm"] == 56.0 and a["metrics_detected"]["legacy"]["10deg5cm"] == 16.0
    assert a["metrics"]["legacy"]["3D75"] == 52.0
    assert a["per_class"]["can"]["legacy"]["10deg5cm"] == 51.0
    assert a["per_class_detected"]["mug"]["legacy"]["3D50"] == 10.0
    assert a["mask_ap"] == {"AP": 40.0, "AP50": 60.0, "AP75": 30.0} and a["instances"] == 7
    text = bp.render([{"config": "small", "stage_s": {}, "timed_out": False, **a}])
    assert "| `small` | gt | legacy | 56.0 | 53.0 | 51.0 | 52.0 | 100.0 | 1.50 |" in text
    assert "| `small` | detected | legacy | 16.0 | 13.0 | 11.0 | 12.0 | n/a | n/a |" in text
    assert "| gt | 50.0 / 50.0 / 50.0 | 51.0 / 51.0 / 51.0 |" in text
    assert "| detected | 10.0 / 10.0 / 10.0 | 11.0 / 11.0 / 11.0 |" in text
    assert "AP 40.0, AP50 60.0, AP75 30.0" in text


def test_accuracy_of_a_gt_mask_evaluation_has_no_detected_rows(tmp_path):
    a = bp.accuracy(_write_eval(tmp_path, detected=False))
    assert a["metrics"]["legacy"]["10deg5cm"] == 56.0 and "metrics_detected" not in a and "mask_ap" not in a
    assert bp.accuracy(tmp_path / "nothing") == {}


def test_publish_results_copies_both_evaluations_and_gzips_large_files(tmp_path, monkeypatch):
    ev = _write_eval(tmp_path, detected=True)
    dest = tmp_path / "results"
    monkeypatch.setattr(bp, "GZIP_OVER", 10000)  # the metrics files stay under it
    dest.mkdir()
    (dest / "predictions.jsonl").write_text("stale")  # replaced by its .gz twin
    written = bp.publish_results(ev.parent, dest)
    names = sorted(str(p.relative_to(dest)) for p in written)
    assert names == ["detections.json", "gt_masks/metrics.json", "gt_masks/predictions.jsonl", "metrics.json",
                     "predictions.jsonl.gz"]
    assert gzip.decompress((dest / "predictions.jsonl.gz").read_bytes()) == b"x" * 20000
    assert not (dest / "predictions.jsonl").exists()
    assert json.loads((dest / "gt_masks" / "metrics.json").read_text())["mean"]["legacy"]["10deg5cm"] == 56.0
    # a later GT-mask evaluation of the run leaves none of the detected-mask files behind
    (ev / "detections.json").unlink()
    (ev / "gt_masks" / "metrics.json").unlink()
    bp.publish_results(ev.parent, dest)
    assert not (dest / "detections.json").exists() and not (dest / "gt_masks" / "metrics.json").exists()
    assert (dest / "predictions.jsonl.gz").exists()


def test_run_config_without_running_collects_the_run_as_it_is(tmp_path, monkeypatch):
    from pipelines.config import load_pipeline_config

    monkeypatch.setattr(bp, "_invoke", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran a command")))
    name = load_pipeline_config(bp.ROOT / "configs" / "ci.yaml").name
    ev = _write_eval(tmp_path, detected=False)
    ev.parent.rename(tmp_path / name)
    r = bp.run_config("ci", tmp_path, ablate=True, max_minutes=None, dry_run=False, workers=1, run=False)
    assert r["exit_code"] == 0 and r["metrics"]["legacy"]["10deg5cm"] == 56.0
    assert set(r["status"].values()) <= {"missing", "partial", "done", "stale"}


def _finish_stages(run, when: str) -> None:
    for s in STAGES:
        (run / s).mkdir(parents=True, exist_ok=True)
        (run / s / "DONE.json").write_text(json.dumps({"stage": s, "finished_at": when}))


def test_run_config_passes_parallel_and_render_shows_the_wall_clock(tmp_path, monkeypatch):
    from datetime import datetime, timezone

    calls, run = [], tmp_path / "ci"

    def timed_all(args, deadline):  # every stage runs and finishes now
        calls.append(args)
        _finish_stages(run, datetime.now(timezone.utc).isoformat(timespec="seconds"))
        return 0, 3600.0, False

    monkeypatch.setattr(bp, "_invoke", timed_all)
    r = bp.run_config("ci", tmp_path, ablate=False, max_minutes=None, dry_run=False, workers=2, parallel=2)
    assert calls[0][0] == "all" and calls[0][-2:] == ["--parallel", "2"] and r["parallel"] == 2
    assert "| wall clock of this `all` | 3600.0 (`--parallel 2`) |" in bp.render([r])
    rec = json.loads((run / bp.WALL_FILE).read_text())
    assert rec["wall_s"] == 3600.0 and rec["parallel"] == 2 and rec["exit_code"] == 0
    # its stages all finished before the timed `all` ended: --no-run reports that `all`'s wall clock
    collected = bp.run_config("ci", tmp_path, ablate=False, max_minutes=None, dry_run=False, workers=2, run=False)
    assert "| wall clock of this `all` | 3600.0 (`--parallel 2`) |" in bp.render([collected])
    # an `all` with nothing left to do (e.g. before an ablation) keeps and reports the timed one
    monkeypatch.setattr(bp, "_invoke", lambda args, deadline: (0, 4.0, False))
    again = bp.run_config("ci", tmp_path, ablate=False, max_minutes=None, dry_run=False, workers=2, parallel=1)
    assert json.loads((run / bp.WALL_FILE).read_text()) == rec
    assert "| wall clock of this `all` | 3600.0 (`--parallel 2`) |" in bp.render([again])
    # a stage finished after it (re-run by hand): that wall clock no longer describes the run
    later = {"stage": "evaluate", "finished_at": "2999-01-01T00:00:00+00:00"}
    (run / "evaluate" / "DONE.json").write_text(json.dumps(later))
    collected = bp.run_config("ci", tmp_path, ablate=False, max_minutes=None, dry_run=False, workers=2, run=False)
    assert "| wall clock of this `all` | n/a |" in bp.render([collected])
    # a segment stage re-run with its network reused timed the classifier alone, and says so
    (run / "segment" / "DONE.json").write_text(json.dumps({"stage": "segment", "seconds": 800.0, "finished_at": later[
        "finished_at"], "summary": {"network_reused": True}}))
    collected = bp.run_config("ci", tmp_path, ablate=False, max_minutes=None, dry_run=False, workers=2, run=False)
    assert "| segment | 800.0 (network reused, not timed) |" in bp.render([collected])
    # no stage finished at all: n/a
    _finish_stages(run, "2000-01-01T00:00:00+00:00")
    (run / bp.WALL_FILE).unlink()
    collected = bp.run_config("ci", tmp_path, ablate=False, max_minutes=None, dry_run=False, workers=2, run=False)
    assert "| wall clock of this `all` | n/a |" in bp.render([collected])


def test_the_machine_line_names_the_vector_instruction_set():
    from benchmarks.readme import machine_line, vector_isa

    assert vector_isa({"sse2", "avx", "avx2", "fma"}) == "AVX2 only"
    assert vector_isa({"avx2", "avx512f", "avx512bw"}) == "AVX-512" and vector_isa({"sse2"}) == ""
    line = machine_line()
    assert " cores" in line and "Machine: " + line in bp.render([{"config": "ci", "stage_s": {}, "timed_out": False}])


def test_ablation_seconds_counts_every_seed_s_own_stages(tmp_path):
    abl = tmp_path / "small-ablate"

    def row(path, **stages):
        (path / "data").mkdir(parents=True)  # every row has its data stage (linked or not)
        for s, secs in stages.items():
            (path / s).mkdir()
            (path / s / "DONE.json").write_text(json.dumps({"stage": s, "seconds": secs}))

    row(abl / "base", completion=10.0, registration=30.0)
    row(abl / "no_scaling", registration=5.0)
    (abl / "no_scaling" / "completion").symlink_to(abl / "base" / "completion")  # shared: counted once
    row(abl / "seed1" / "base", prior=100.0, registration=20.0)
    row(abl / "seed1" / "no_scaling", registration=7.0)
    assert bp.ablation_seconds(abl) == 172.0
    assert bp.ablation_seconds(tmp_path / "none") == 0.0


def test_render_names_the_study_rows_not_run_and_the_stale_ones():
    r = {"config": "small", "stage_s": {}, "wall_s": None, "timed_out": False, "ablation_md": "# t\n\n## rows\n| a |",
         "ablation_train_s": 60.0, "ablation_stale": {"base (seed 1)": "missing", "joint": "stale"}}
    text = bp.render([r])
    assert "stale rows: joint" in text and "rows the config asks for and the study has not run**: base (seed 1)" in text
    r["ablation_stale"] = {"base (seed 1)": "missing"}
    text = bp.render([r])
    assert "stale rows" not in text and "(training and evaluation 60 s) — **rows the config asks for" in text
