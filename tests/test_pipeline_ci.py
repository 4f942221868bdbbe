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

import pytest
import torch
from typer.testing import CliRunner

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
    assert rk["extra"]["scaling_factors"] is True and rk["extra"]["full_points"] == 512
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
        depth, mask = f["depth"][0], f["mask"][0]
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
    # the evaluate command's stage mode (done: skipped) and its error when both modes are given
    r = cli.invoke(app, ["evaluate", "--run", str(run), "--no-progress"])
    assert r.exit_code == 0 and "[evaluate] done (inputs unchanged), skipped" in r.output, r.output
    r = cli.invoke(app, ["evaluate", "--run", str(run), "--predictions", str(run / "evaluate" / "predictions.jsonl")])
    assert r.exit_code == 2 and "not both" in r.output
