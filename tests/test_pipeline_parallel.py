"""pipelines.parallel (``all --parallel N``) with dummy stage bodies in real child processes:
who runs beside whom, with how many threads, what a failure stops, and that the markers are
those of a sequential run."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
import torch

from pipelines.config import PipelineConfig
from pipelines.parallel import LANE_STAGES, launch_order, run_parallel, stage_threads
from pipelines.runner import STAGES, RunnerError, stage_status

SLEEP = {"segment": 8.0, "completion": 1.0}  # seconds, the others 0.3 (a child starts in about 3 s)


def sleepy_registry(workers: int = 1, progress: bool = True):
    """Stage bodies for the children (importable by name: ``spawn`` pickles this function):
    each records its process, threads and start/end times in out.json; the stage named in
    DRPOSE_TEST_FAIL raises a ValueError."""

    def body(stage: str, ctx):
        t0 = time.time()
        if os.environ.get("DRPOSE_TEST_FAIL") == stage:
            raise ValueError(f"{stage} exploded")  # an input error: one ``error:`` line, exit code 2
        sync = os.environ.get("DRPOSE_TEST_SYNC")
        if sync:  # each stage says it started; segment lasts until deformation has (a loaded machine
            # starts a child in far more than the 3 s the sleeps allow for)
            Path(sync, f"{stage}.started").touch()
            if stage == "segment":
                end = time.time() + 120.0
                while not Path(sync, "deformation.started").exists() and time.time() < end:
                    time.sleep(0.05)
        time.sleep(SLEEP.get(stage, 0.3))
        (ctx.stage_dir / "out.json").write_text(json.dumps(
            {"pid": os.getpid(), "threads": torch.get_num_threads(), "start": t0, "end": time.time()}))
        return {"stage": stage}

    return {s: (lambda ctx, s=s: body(s, ctx)) for s in STAGES}


def config(**over) -> PipelineConfig:
    base = {"name": "unit", "seed": 1, "device": "cpu", "threads": 2}
    base.update(over)
    return PipelineConfig.model_validate(base)


def record(run_dir, stage) -> dict:
    return json.loads((run_dir / stage / "out.json").read_text())


def overlap(a: dict, b: dict) -> bool:
    return a["start"] < b["end"] and b["start"] < a["end"]


def test_thread_split_and_launch_order():
    assert [stage_threads(s, 2, 2) for s in STAGES] == [2, 2, 1, 1, 1, 2, 2]
    assert [stage_threads(s, 2, 1) for s in STAGES] == [2] * 7
    assert stage_threads("segment", 2, 4) == 1 and stage_threads("completion", 8, 2) == 4
    # the chain to registration first: prior and completion before segment
    assert launch_order(["segment", "completion", "prior"], config()) == ["prior", "completion", "segment"]
    assert set(LANE_STAGES) == {"segment", "completion", "deformation"}


def test_two_lanes_run_independent_stages_side_by_side(tmp_path, monkeypatch):
    monkeypatch.setenv("DRPOSE_TEST_SYNC", str(tmp_path))
    cfg, run_dir = config(), tmp_path / "runs" / "unit"
    lines: list[str] = []
    res = run_parallel(cfg, run_dir, STAGES, parallel=2, echo=lines.append, registry_factory=sleepy_registry,
                       poll_s=0.05, report_s=0.5)
    assert res == {s: "ran" for s in STAGES}
    assert stage_status(run_dir, cfg) == {s: "done" for s in STAGES}
    r = {s: record(run_dir, s) for s in STAGES}
    assert len({x["pid"] for x in r.values()}) == len(STAGES) and os.getpid() not in {x["pid"] for x in r.values()}
    # threads: a fixed function of the stage (1/2 in the lanes, all outside them), in the markers too
    for s in STAGES:
        want = 1 if s in LANE_STAGES else 2
        assert r[s]["threads"] == want, s
        assert json.loads((run_dir / s / "DONE.json").read_text())["threads"] == want
    # order: data, then the prior alone; then segment beside completion, and deformation in
    # completion's lane when it ends (still beside segment); registration alone, after both
    assert r["prior"]["start"] >= r["data"]["end"]
    assert min(r["segment"]["start"], r["completion"]["start"]) >= r["prior"]["end"]
    assert overlap(r["segment"], r["completion"]) and overlap(r["segment"], r["deformation"])
    assert r["deformation"]["start"] >= r["completion"]["end"]
    assert r["registration"]["start"] >= max(r["segment"]["end"], r["deformation"]["end"])
    assert r["evaluate"]["start"] >= r["registration"]["end"]
    assert any(line.startswith("[segment] started: 1 thread, console in") for line in lines)
    assert any(line.startswith("[registration] started: 2 threads") for line in lines)
    assert any(line.startswith("[parallel] ") for line in lines)  # the minute report (here every 0.5 s)
    assert "[deformation] done seconds=" in (run_dir / "logs" / "deformation.txt").read_text()  # the runner's own lines
    # a second invocation skips the done stages; --force re-runs the one named and what depends on it
    res = run_parallel(cfg, run_dir, STAGES, ["segment"], parallel=2, echo=lines.append,
                       registry_factory=sleepy_registry, poll_s=0.05)
    assert res == {**{s: "skipped" for s in STAGES}, "segment": "ran", "evaluate": "ran"}


def test_a_failed_stage_stops_new_starts_and_names_its_log(tmp_path, monkeypatch):
    monkeypatch.setenv("DRPOSE_TEST_FAIL", "completion")
    cfg, run_dir = config(), tmp_path / "runs" / "unit"
    lines: list[str] = []
    with pytest.raises(RunnerError, match=r"stage 'completion' failed: completion exploded; console: .*logs/"
                                          r"completion.txt") as e:
        run_parallel(cfg, run_dir, STAGES, parallel=2, echo=lines.append, registry_factory=sleepy_registry,
                     poll_s=0.05)
    assert "completion exploded" in str(e.value)
    st = stage_status(run_dir, cfg)
    # segment was running beside it and finished; nothing started after the failure
    assert st["data"] == st["prior"] == st["segment"] == "done" and st["completion"] == "missing"  # no output
    assert all(st[s] == "missing" for s in ("deformation", "registration", "evaluate"))
    monkeypatch.delenv("DRPOSE_TEST_FAIL")
    res = run_parallel(cfg, run_dir, STAGES, parallel=2, echo=lines.append, registry_factory=sleepy_registry,
                       poll_s=0.05)
    assert res["completion"] == "ran" and res["segment"] == "skipped" and res["evaluate"] == "ran"


def test_bad_arguments(tmp_path, monkeypatch):
    with pytest.raises(RunnerError, match="--force"):
        run_parallel(config(), tmp_path, ["data"], ["prior"], registry_factory=sleepy_registry)
    with pytest.raises(RunnerError, match="unknown stage"):
        run_parallel(config(), tmp_path, ["nope"], registry_factory=sleepy_registry)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(RunnerError, match="without torchrun"):
        run_parallel(config(), tmp_path, ["data"], registry_factory=sleepy_registry)
