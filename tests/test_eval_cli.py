"""`drpose-pipeline evaluate` end to end on a small predictions.jsonl, and report helpers."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from typer.testing import CliRunner

from drpose.eval.predictions import synthetic_predictions, write_predictions
from drpose.eval.report import chamfer_table, render_chamfer_markdown, render_report
from pipelines.cli import app
from pipelines.scoring import run_evaluate
from test_eval_predictions import RunsCode  # tests/ is on sys.path

runner = CliRunner()


@pytest.fixture(scope="module")
def pred_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cli") / "predictions.jsonl"
    write_predictions(p, synthetic_predictions(40, seed=11, nan_prob=0.05))
    return p


def test_cli_writes_metrics_report_and_plots(pred_file, tmp_path):
    out = tmp_path / "eval"
    r = runner.invoke(app, ["evaluate", "--predictions", str(pred_file), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "legacy:" in r.output and "correct:" in r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["categories"] == ["bottle", "bowl", "camera", "can", "laptop", "mug"]
    assert m["symmetric"] == ["bottle", "bowl", "can"]
    assert set(m["mean"]) == {"legacy", "correct"}
    keys = ["3D25", "3D50", "3D75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
    for conv in ("legacy", "correct"):
        assert list(m["mean"][conv]) == keys
        assert all(0 <= v <= 100 for v in m["mean"][conv].values())
        assert set(m["per_class"]["mug"][conv]) == set(keys)
    assert len(m["curves"]["legacy"]["iou"]["mean"]) == 101
    assert len(m["curves"]["correct"]["degree"]["bottle"]) == 61
    assert len(m["curves"]["correct"]["shift"]["bottle"]) == 21
    # the curve point at IoU 0.25 is the table's 3D25
    assert m["curves"]["legacy"]["iou"]["mean"][25] == pytest.approx(m["mean"]["legacy"]["3D25"])
    for conv in ("legacy", "correct"):
        png = out / f"ap_curves_{conv}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    rep = (out / "report.md").read_text()
    assert "| category | 3D25 | 3D50 | 3D75 | 5°2cm | 5°5cm | 10°2cm | 10°5cm |" in rep
    assert rep.count("| **mean** |") == 2 and "legacy IoU" in rep and "correct IoU" in rep
    assert "axis-0 quirk" in rep
    assert not list(out.glob(".tmp-*"))


def test_cli_options_and_errors(pred_file, tmp_path):
    out = tmp_path / "e2"
    r = runner.invoke(app, ["evaluate", "--predictions", str(pred_file), "--out", str(out), "--symmetric", "",
                            "--handle-symmetric", "", "--no-plots", "--iou-conventions", "correct"])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["symmetric"] == [] and m["handle_symmetric"] == [] and list(m["mean"]) == ["correct"]
    assert not list(out.glob("*.png"))
    # class ids beyond a shorter category list: clear error, exit 2, no metrics written
    bad = tmp_path / "bad"
    r = runner.invoke(app, ["evaluate", "--predictions", str(pred_file), "--out", str(bad),
                            "--categories", "bottle,bowl"])
    assert r.exit_code == 2 and "outside 1..2" in r.output
    assert not (bad / "metrics.json").exists()
    r = runner.invoke(app, ["evaluate", "--predictions", str(pred_file), "--out", str(bad), "--symmetric", "cup"])
    assert r.exit_code == 2 and "cup" in r.output
    r = runner.invoke(app, ["evaluate", "--out", str(bad)])
    assert r.exit_code == 2 and "exactly one" in r.output
    r = runner.invoke(app, [])
    assert "evaluate" in r.output  # no_args_is_help lists the command


def test_cli_pickles_need_trust(tmp_path):
    d = tmp_path / "pk"
    d.mkdir()
    eye = np.eye(4)
    eye[2, 3] = 1.0  # 1 m in front of the camera
    res = {"gt_class_ids": np.array([1]), "gt_RTs": eye[None], "gt_scales": np.full((1, 3), 0.5),
           "gt_handle_visibility": np.array([1]), "pred_class_ids": np.array([1]), "pred_RTs": eye[None],
           "pred_scales": np.full((1, 3), 0.5), "pred_scores": np.array([0.9])}
    (d / "results_0000.pkl").write_bytes(pickle.dumps(res))
    out = tmp_path / "o"
    r = runner.invoke(app, ["evaluate", "--pickles", str(d), "--out", str(out), "--no-plots"])
    assert r.exit_code == 2 and "trust" in r.output and not out.exists()
    r = runner.invoke(app, ["evaluate", "--pickles", str(d), "--out", str(out), "--no-plots", "--trust-pickles"])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["per_class"]["bottle"]["legacy"]["3D75"] == pytest.approx(100.0)
    assert m["per_class"]["bowl"]["legacy"]["3D75"] is None  # no GT


def test_run_evaluate_returns_metrics_and_chamfer_section(pred_file, tmp_path):
    cd = chamfer_table([0.001, 0.003, 0.002], [1, 1, 3], ["bottle", "bowl", "camera"])
    assert cd["per_class"] == {"bottle": pytest.approx(2.0), "bowl": None, "camera": pytest.approx(2.0)}
    assert cd["mean"] == pytest.approx(2.0) and cd["count"] == {"bottle": 2, "bowl": 0, "camera": 1}
    md = render_chamfer_markdown(cd)
    assert "| CD | 2.00 | n/a | 2.00 | 2.00 |" in md
    m = run_evaluate(pred_file, tmp_path / "r", plots=False, chamfer=cd)
    rep = (tmp_path / "r" / "report.md").read_text()
    assert "Chamfer distance" in rep and m["num_frames"] == 40
    assert render_report(m).startswith("# Evaluation report")
    with pytest.raises(ValueError, match="class ids"):
        chamfer_table([0.1], [4], ["a"])


def _one_error_line(r, *needles):
    """Exit 2, exactly one ``error:`` line on stderr naming ``needles``, no traceback."""
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.output and all(n in lines[0] for n in needles), lines
    return lines[0]


def test_cli_trusted_pickle_that_would_run_code_is_refused(tmp_path):
    d, marker = tmp_path / "pk", tmp_path / "ran"
    d.mkdir()
    (d / "results_0000.pkl").write_bytes(pickle.dumps({"gt_class_ids": np.array([1]), "x": RunsCode(marker)}))
    r = runner.invoke(app, ["evaluate", "--pickles", str(d), "--out", str(tmp_path / "o"), "--trust-pickles"])
    _one_error_line(r, "results_0000.pkl: refused", "system")
    assert not marker.exists() and not (tmp_path / "o").exists()


def test_cli_empty_predictions_warn_in_one_line(tmp_path):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n")
    r = runner.invoke(app, ["evaluate", "--predictions", str(empty), "--out", str(tmp_path / "o"), "--no-plots"])
    assert r.exit_code == 0, r.output  # valid input; metrics.json (all n/a) is written
    assert r.stderr.strip().splitlines() == [f"warning: {empty}: no predictions; every metric is n/a"]
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["num_frames"] == 0


def test_cli_binary_predictions_file(tmp_path):
    binary = tmp_path / "preds.jsonl"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    r = runner.invoke(app, ["evaluate", "--predictions", str(binary), "--out", str(tmp_path / "o")])
    _one_error_line(r, f"{binary}: not a text file (line 1, byte 0x89 is not UTF-8)")


def test_cli_disk_full_while_writing_keeps_the_old_results(pred_file, tmp_path, monkeypatch):
    import errno
    import os

    out = tmp_path / "eval"
    assert runner.invoke(app, ["evaluate", "--predictions", str(pred_file), "--out", str(out), "--no-plots"]
                         ).exit_code == 0
    before = (out / "metrics.json").read_bytes()

    def full(fd):  # what a full disk (or quota) reports at fsync on delayed-allocation filesystems
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    r = runner.invoke(app, ["evaluate", "--predictions", str(pred_file), "--out", str(out), "--no-plots",
                            "--symmetric", ""])
    _one_error_line(r, f"error: {out / 'report.md'}: no space left on device")
    assert (out / "metrics.json").read_bytes() == before and not list(out.glob(".tmp-*"))


def test_cli_frames_without_ground_truth_warn_too(tmp_path):
    recs = synthetic_predictions(2, seed=3)
    for r in recs:  # frames with predictions but no GT
        r.gt_class_ids, r.gt_RTs, r.gt_scales = r.gt_class_ids[:0], r.gt_RTs[:0], r.gt_scales[:0]
        r.gt_handle_visibility = r.gt_handle_visibility[:0]
    p = tmp_path / "nogt.jsonl"
    write_predictions(p, recs)
    r = runner.invoke(app, ["evaluate", "--predictions", str(p), "--out", str(tmp_path / "o"), "--no-plots"])
    assert r.exit_code == 0, r.output
    assert r.stderr.strip().splitlines() == [f"warning: {p}: no ground-truth instance of the categories; "
                                             "every metric is n/a"]
