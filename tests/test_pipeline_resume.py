"""Thread count and kill + resume across processes (docs/pipeline.md, "Resuming").

The runner sets torch's thread count before every stage from the config's ``threads``, so a
training stage computes the same floats after the data stage of one ``all`` process as in an
``all`` that was killed and restarted (and skipped the data stage). The tests run the real CLI
in subprocesses and SIGKILL one of them mid-stage.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from typer.testing import CliRunner

from datagen.config import DataConfig
from datagen.generate import render_split
from pipelines.cli import app
from pipelines.config import load_pipeline_config, resolve_threads
from pipelines.registry import build_registry
from pipelines.runner import read_marker, run_stages, stage_status

from test_pipeline_stages import NOCS_CATS, tiny_config, write_config

ROOT = Path(__file__).resolve().parents[1]
# Run the CLI, SIGKILLing the process right after stage KILL_STAGE logs training step KILL_STEP
# (before that step's checkpoint is written: the resume starts from the one before it).
KILLER = """
import os, signal, sys
from pipelines import runner
from pipelines.cli import app
stage, step = os.environ["KILL_STAGE"], int(os.environ["KILL_STEP"])
real = runner.JsonlLogger.__call__
def dying(self, event="info", **fields):
    real(self, event, **fields)
    if self.stage == stage and event == "train" and fields.get("step") == step:
        os.kill(os.getpid(), signal.SIGKILL)
runner.JsonlLogger.__call__ = dying
sys.argv = ["drpose-pipeline"] + sys.argv[1:]
app()
"""


def _cli(args: list[str], env: dict | None = None, script: str | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", script] if script else [sys.executable, "-m", "pipelines.cli"]
    full_env = {**os.environ, "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl"), **(env or {})}
    return subprocess.run(cmd + args, cwd=ROOT, env=full_env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def resumable(tmp_path_factory):
    """A tiny config whose registration trains 6 steps at 2 threads, checkpointing every 2."""
    d = tmp_path_factory.mktemp("resume")
    cfg = tiny_config(NOCS_CATS)
    cfg["threads"] = 2
    cfg["registration"]["train"]["steps"] = 6
    cfg["evaluate"] = {"split": "val"}
    return write_config(d / "tiny.yaml", cfg), d


def test_threads_setting_and_render_restore():
    assert resolve_threads(3) == 3
    assert resolve_threads(0) >= 1


def test_every_stage_runs_with_the_configured_threads(resumable, tmp_path):
    """The data stage renders in-process (one torch thread while rendering); the stages after
    it still get the configured count, DONE.json records it, and the caller's count is back."""
    path, _ = resumable
    cfg = load_pipeline_config(path)
    seen: dict[str, int] = {}
    registry = build_registry(progress=False)
    real_prior = registry["prior"]

    def prior(ctx):
        seen["prior"] = torch.get_num_threads()
        return real_prior(ctx)

    registry["prior"] = prior
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run_stages(cfg, tmp_path / "run", ["data", "prior"], registry=registry)
        assert torch.get_num_threads() == 1  # restored
    finally:
        torch.set_num_threads(before)
    assert seen["prior"] == 2
    for s in ("data", "prior"):
        done = read_marker(tmp_path / "run" / s / "DONE.json")
        assert done["threads"] == 2 and done["seconds_total"] == done["seconds"]
        assert len(done["invocations"]) == 1

    # a shard changed after rendering: status says so (and exits 1) instead of "done"
    shard = sorted((tmp_path / "run" / "data" / "train").glob("shard-*.h5"))[0]
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    r = CliRunner().invoke(app, ["status", str(tmp_path / "run")])
    data_line = next(line for line in r.output.splitlines() if line.strip().startswith("data"))
    assert r.exit_code == 1 and "damaged" in data_line and shard.name in data_line, r.output


def test_in_process_render_restores_the_thread_count(resumable, tmp_path):
    path, _ = resumable
    data = DataConfig.model_validate(yaml.safe_load(path.read_text())["data"])
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        render_split(data, tmp_path / "val", "val", progress=False, log=lambda *a: None)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
def test_sigkill_then_resume_in_a_new_process_gives_identical_weights(resumable):
    path, d = resumable
    straight, killed = d / "straight", d / "killed"
    r = _cli(["all", "--config", str(path), "--runs-root", str(straight), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]

    r = _cli(["all", "--config", str(path), "--runs-root", str(killed), "--no-progress"],
             env={"KILL_STAGE": "registration", "KILL_STEP": "4"}, script=KILLER)
    assert r.returncode == -signal.SIGKILL, (r.returncode, r.stderr[-3000:])
    cfg = load_pipeline_config(path)
    run = killed / "tiny"
    assert stage_status(run, cfg)["registration"] == "partial"
    assert torch.load(run / "registration" / "last.pt", weights_only=True)["state"]["step"] == 2

    r = _cli(["all", "--config", str(path), "--runs-root", str(killed), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[data] done (inputs unchanged), skipped" in r.stdout + r.stderr

    a = torch.load(straight / "tiny" / "registration" / "model.pt", weights_only=True)
    b = torch.load(run / "registration" / "model.pt", weights_only=True)
    wa, wb = a["state_dict"], b["state_dict"]
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k  # bit-identical, not merely close
    done = json.loads((run / "registration" / "DONE.json").read_text())
    assert done["threads"] == 2 and len(done["invocations"]) == 2
    assert done["seconds_total"] >= done["seconds"] + done["invocations"][0]["seconds"] - 1e-3
    assert done["invocations"][0]["seconds"] > 0  # the killed invocation counted up to its last write
    pred_a = (straight / "tiny" / "evaluate" / "predictions.jsonl").read_text()
    pred_b = (run / "evaluate" / "predictions.jsonl").read_text()
    assert pred_a == pred_b
