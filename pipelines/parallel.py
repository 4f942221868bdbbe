"""``drpose-pipeline all --parallel N``: independent stages in processes of their own
(docs/pipeline.md, "Stages in parallel").

On a few CPU cores some training stages use a second thread poorly (their step is well under
twice as fast with two), and `segment` depends on `data` alone. So :data:`LANE_STAGES`
(`segment`, `completion`, `deformation`) run up to N at a time, each with 1/N of the run's
threads; the others (`data`, `prior`, `registration`, `evaluate`) run alone with all of them.
A stage starts once the stages it depends on have finished, those on the way to
`registration` first (the longest chain), each in a child process (``spawn``) that runs
:func:`pipelines.runner.run_stages` for that stage, so its markers, lock, resume and hashes
are those of a sequential run; a done stage is skipped without one. Its console output goes
to ``<run>/logs/<stage>.txt``; the parent prints when each starts and ends, and every minute
what the running ones are at. A child reports through its exit code, and dies with the parent.

Each stage's thread count is a fixed function of the stage and N, not of timing, so a run
gives the same numbers whichever stage finishes first (a thread count changes a training's
floats in the last bits; each marker records its ``threads``).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Mapping, Optional

from pipelines.config import PipelineConfig, resolve_threads
from pipelines.processes import console_tail, console_to, die_with_parent
from pipelines.runner import (STAGES, RunnerError, _check_stage, _dist, stage_dependencies, stage_status,
                              upstream_of, write_run_config)

__all__ = ["LANE_STAGES", "LOG_DIR", "stage_threads", "launch_order", "run_parallel"]

# the stages that gain little from a second thread (configs/small.yaml on 2 cores: segment 33.3 ->
# 26.3 min, completion 24.3 -> 22.8); the prior nearly halves its step, so it runs alone
LANE_STAGES = ("segment", "completion", "deformation")
LOG_DIR = "logs"  # <run>/logs/<stage>.txt: a child's console output


def stage_threads(stage: str, total: int, parallel: int) -> int:
    """Threads of ``stage`` when ``total`` threads are shared by ``parallel`` lanes."""
    return max(1, total // parallel) if stage in LANE_STAGES and parallel > 1 else total


def launch_order(ready: Iterable[str], cfg: PipelineConfig) -> list[str]:
    """``ready`` stages in the order they get a free lane: those `registration` depends on
    first (the longest chain of the run), then in pipeline order."""
    chain = set(upstream_of("registration", cfg))
    return sorted(ready, key=lambda s: (s not in chain, STAGES.index(s)))


_RAN, _SKIPPED, _USER_ERROR = 0, 3, 2  # a child's exit codes (any other: it crashed, traceback in its log)


def _child(stage: str, cfg: PipelineConfig, run_dir: str, force: bool, threads: int, workers: int,
           log_path: str, registry_factory: Optional[Callable[..., Mapping]]) -> None:
    """Body of a stage's process: console to ``log_path``, run the stage, exit with its result
    (:data:`_RAN`, :data:`_SKIPPED`, or :data:`_USER_ERROR` after an ``error:`` line)."""
    die_with_parent()
    console_to(log_path, f"stage {stage}, {threads} thread{'s' if threads > 1 else ''}"
                         f"{', forced' if force else ''} (all --parallel)")
    from drpose.utils.errors import error_message
    from pipelines.registry import build_registry
    from pipelines.runner import run_stages, user_errors

    registry = (registry_factory or build_registry)(workers=workers, progress=False)
    try:
        res = run_stages(cfg.model_copy(update={"threads": threads}), run_dir, [stage], [stage] if force else [],
                         registry=registry, echo=print)
    except user_errors() as e:
        print(f"error: {error_message(e)}", flush=True)
        sys.exit(_USER_ERROR)
    sys.exit(_RAN if res[stage] == "ran" else _SKIPPED)


def _why(log: Path, code: int) -> str:
    """A failed child's reason: its last ``error:`` line, else its exit code."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        lines = []
    errors = [x[len("error: "):] for x in lines if x.startswith("error: ")]
    return errors[-1] if code == _USER_ERROR and errors else f"its process ended with exit code {code}"


def _progress(run_dir: Path, stage: str, cfg: PipelineConfig) -> str:
    """What a running stage is at, from the last line of its log.jsonl."""
    try:
        with open(run_dir / stage / "log.jsonl", "rb") as f:
            f.seek(max(0, os.fstat(f.fileno()).st_size - 4096))
            last = json.loads(f.read().splitlines()[-1])
    except (OSError, ValueError, IndexError):
        return "starting"
    event, step = last.get("event", "?"), last.get("step")
    train = getattr(getattr(cfg, stage, None), "train", None)
    if step is None:
        return event
    return f"{event} step {step}" + (f"/{train.steps}" if train is not None and event == "train" else "")


def run_parallel(cfg: PipelineConfig, run_dir: str | Path, stages: Iterable[str], force: Iterable[str] = (), *,
                 parallel: int = 2, workers: int = 1, echo: Callable[[str], None] = print,
                 registry_factory: Optional[Callable[..., Mapping]] = None, poll_s: float = 0.5,
                 report_s: float = 60.0) -> dict[str, str]:
    """Run ``stages`` as :func:`~pipelines.runner.run_stages` does, :data:`LANE_STAGES` up to
    ``parallel`` at a time (module docstring); returns stage -> 'ran' | 'skipped'.

    ``registry_factory(workers=, progress=)`` builds the stage bodies in each child (default
    :func:`pipelines.registry.build_registry`; it must be importable by name, as ``spawn``
    pickles it). A stage that fails stops new starts; the running ones finish, then a
    RunnerError names the failed stage and its console log.
    """
    if parallel < 1:
        raise RunnerError(f"--parallel must be >= 1, got {parallel}")
    if _dist()[1] or int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise RunnerError("--parallel starts processes of its own: run it without torchrun")
    run_dir = Path(run_dir)
    wanted = set(stages)
    for s in wanted | set(force):
        _check_stage(s)
    force = set(force)
    if not force <= wanted:
        raise RunnerError(f"--force {sorted(force - wanted)}: not among the stages being run {sorted(wanted)}")
    order = [s for s in STAGES if s in wanted]
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_config(cfg, run_dir)
    logs = run_dir / LOG_DIR
    logs.mkdir(exist_ok=True)
    total = resolve_threads(cfg.threads)
    ctx = mp.get_context("spawn")
    running: dict[str, tuple] = {}  # stage -> (process, start time, log path)
    finished: dict[str, str] = {}
    failed: dict[str, str] = {}
    last_report = time.monotonic()

    def ready() -> list[str]:
        return [s for s in order if s not in finished and s not in running and s not in failed
                and all(d in finished for d in stage_dependencies(s, cfg) if d in wanted)]

    def launch(s: str) -> None:
        if s not in force and stage_status(run_dir, cfg)[s] == "done":  # no process to skip it
            finished[s] = "skipped"
            echo(f"[{s}] done (inputs unchanged), skipped")
            return
        t = stage_threads(s, total, parallel)
        log = logs / f"{s}.txt"
        p = ctx.Process(target=_child, name=f"drpose-{s}",
                        args=(s, cfg, str(run_dir), s in force, t, workers, str(log), registry_factory))
        p.start()
        running[s] = (p, time.monotonic(), log)
        echo(f"[{s}] started: {t} thread{'s' if t > 1 else ''}, console in {log}")

    def reap() -> None:
        for s, (p, t0, log) in list(running.items()):
            if p.is_alive():
                continue
            p.join()
            del running[s]
            if p.exitcode in (_RAN, _SKIPPED):
                finished[s] = "ran" if p.exitcode == _RAN else "skipped"
                echo(f"[{s}] done (inputs unchanged), skipped" if p.exitcode == _SKIPPED
                     else f"[{s}] ran in {(time.monotonic() - t0) / 60:.1f} min")
            else:
                failed[s] = _why(log, p.exitcode)
                echo(f"[{s}] failed: {failed[s]} (console: {log})")

    try:
        while True:
            reap()
            if not failed:
                for s in launch_order(ready(), cfg):
                    solo = s not in LANE_STAGES or parallel == 1
                    busy_solo = any(r not in LANE_STAGES for r in running)
                    if busy_solo or (solo and running) or len(running) >= parallel:
                        break
                    launch(s)
            if not running and (failed or len(finished) == len(order)):
                break
            if not running and not ready():
                raise RunnerError(f"stages {[s for s in order if s not in finished]} cannot start (no dependency "
                                  "left to wait for): a scheduling fault, please report it")
            if time.monotonic() - last_report >= report_s and running:
                echo("[parallel] " + "; ".join(f"{s}: {_progress(run_dir, s, cfg)}" for s in running))
                last_report = time.monotonic()
            time.sleep(poll_s)
    except BaseException:
        for p, _, _ in running.values():
            p.terminate()  # each resumes from its last checkpoint on the next run
        for p, _, _ in running.values():
            p.join()
        raise
    if failed:
        s, why = next(iter(failed.items()))
        tail = console_tail(logs / f"{s}.txt")
        raise RunnerError(f"stage '{s}' failed: {why}; console: {logs / f'{s}.txt'}; its last lines:\n{tail}")
    return {s: finished[s] for s in order if s in finished}
