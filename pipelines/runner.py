"""Run directory, stage registry, completion markers and staleness (docs/pipeline.md).

``runs/<name>/`` holds ``config.yaml`` (the resolved config), ``inference.json`` (the settings inference reads) and one folder per stage. A stage's
*input hash* is the hash of its own config section (plus the run seed for training stages) and
of the input hashes of the stages it depends on, so any upstream config change makes every
downstream stage stale; its *result hash* leaves out the operational keys (how often a stage
logs and checkpoints, its loader workers: :func:`pipelines.config.hash_record`), and a marker
with either counts as current. Markers inside a stage folder:

* ``STARTED.json`` — written when the stage starts: input and result hash, the upstream run ids, the
  torch thread count, and ``invocations`` (start time and seconds of each earlier invocation
  of a resumed stage).
* ``DONE.json`` — written only after the stage body returned: ``{stage, hash, result_hash, run_id,
  started_at, finished_at, seconds, seconds_total, invocations, threads, summary, upstream}``.
  ``seconds`` is the last invocation's, ``seconds_total`` the sum over all invocations (a
  killed one counts up to its last write in the stage folder). ``upstream`` maps each
  dependency to the ``run_id`` of the marker it was built on, so re-running an upstream stage
  (``--force``) also makes its dependants stale even when no config changed.

A stage runs under an exclusive lock, ``runs/<name>/.<stage>.lock`` (``flock``, held by the
main rank, released when the process ends however it ends), so two invocations cannot write one
stage folder at once; independent stages (``segment`` beside ``prior``) may run in separate
processes. The lock file records the holder's pid, host, start time and command line, which the
refused invocation's error names.

Before each stage body the runner sets torch's intra-op thread count from the config's
``threads`` (:func:`pipelines.config.resolve_threads`) — the one place that decides it — so a
stage computes the same floats whether it runs after the data stage in one ``all`` process or
alone after a restart; the caller's count is restored when :func:`run_stages` returns.

A training stage's logger also draws its curves (``curves.png``, ``metrics.csv``) while it
runs and once more when it ends, and feeds TensorBoard when the config sets ``tensorboard``
(:mod:`pipelines.curves`).

The bodies of the stages live elsewhere and are passed in as a registry
``{stage: callable(StageContext) -> dict | None}``; the returned dict is the marker's summary.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import socket
import sys
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Optional, Sequence

import torch
import yaml

from datagen.config import data_record, without_machine_keys
from drpose.utils.config import config_hash
from drpose.utils.io import write_json_atomic, write_text_if_changed
from drpose.utils.device import resolve_device
from pipelines.config import PipelineConfig, hash_record, resolve_threads

__all__ = [
    "STAGES",
    "DEPENDENCIES",
    "stage_dependencies",
    "TRAINING_STAGES",
    "RunnerError",
    "JsonlLogger",
    "StageContext",
    "StageFn",
    "run_dir_for",
    "stage_hashes",
    "upstream_of",
    "stage_status",
    "run_stages",
    "write_run_config",
    "read_marker",
    "stage_lock",
    "user_errors",
]

STAGES = ["data", "prior", "segment", "completion", "deformation", "registration", "evaluate"]
# Direct dependencies (listed before the stage in STAGES). Transitive ones follow via the hashes.
DEPENDENCIES: dict[str, tuple[str, ...]] = {
    "data": (),
    "prior": ("data",),
    "segment": ("data",),
    "completion": ("data",),
    "deformation": ("data", "prior", "completion"),
    "registration": ("data", "deformation"),
    "evaluate": ("data", "segment", "completion", "deformation", "registration"),
}
TRAINING_STAGES = ("prior", "segment", "completion", "deformation", "registration")
# Dependencies that only hold for some configs: evaluate reads the segmenter only when it
# evaluates with the run's own detections (``evaluate.masks: predicted``).
_CONDITIONAL: dict[tuple[str, str], Callable[[PipelineConfig], bool]] = {
    ("evaluate", "segment"): lambda cfg: cfg.evaluate.masks == "predicted",
}
DONE = "DONE.json"
STARTED = "STARTED.json"
LOG = "log.jsonl"
# Files that do not count as resumable output when deciding 'partial'.
_BOOKKEEPING = {STARTED, LOG}


class RunnerError(RuntimeError):
    """A stage cannot run (unknown stage, missing dependency, no registered body)."""


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors caused by the inputs (config, data, checkpoints) or the disk (read-only, full,
    permissions: any OSError): the command line reports them as one line without a traceback."""
    from datagen.meshes import BadMeshError
    from pipelines.stages import StageError
    from pipelines.training import NonFiniteLossError

    return (ValueError, OSError, RunnerError, StageError, NonFiniteLossError, BadMeshError)


@contextlib.contextmanager
def stage_lock(run_dir: Path, stage: str):
    """Hold ``run_dir/.<stage>.lock`` exclusively for the block (see the module docstring); raise
    RunnerError naming the holder when another process holds it."""
    path = Path(run_dir) / f".{stage}.lock"
    try:
        f = open(path, "a+")
    except OSError as e:
        raise RunnerError(f"{path}: cannot create the stage's lock file ({e.strerror or e}); "
                          "the run folder must be writable to run a stage") from None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise RunnerError(f"{path}: stage '{stage}' is being run by {holder}; wait for it to finish "
                              "or stop it (two invocations must not write one stage)") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()} since {_now()}: {' '.join(sys.argv)}\n")
        f.flush()
        try:
            yield
        finally:
            f.seek(0)
            f.truncate()  # an unheld lock file names nobody


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _jsonable(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.item() if x.numel() == 1 else x.tolist()
    if hasattr(x, "tolist"):  # numpy scalars/arrays
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    return str(x)


def _dist() -> tuple[int, bool]:
    """(rank, initialized) of torch.distributed."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), True
    return 0, False


def _barrier() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()


class JsonlLogger:
    """Append one JSON object per call to ``path`` (``time`` and ``stage`` added).

    Disabled loggers (non-zero ranks) accept calls and write nothing. ``echo`` (e.g. ``print``)
    also receives a one-line rendering of each record. ``mirrors`` get every record after it is
    written (``observe(event, fields)``) and :meth:`close` (the runner gives a training stage
    :class:`pipelines.curves.LiveCurves` and, when the config asks, a TensorBoard mirror).
    """

    def __init__(self, path: str | Path, *, stage: str = "", enabled: bool = True,
                 echo: Optional[Callable[[str], None]] = None, mirrors: Sequence[Any] = ()):
        self.path, self.stage, self.enabled, self.echo = Path(path), stage, enabled, echo
        self.mirrors = list(mirrors) if enabled else []

    def __call__(self, event: str = "info", **fields: Any) -> None:
        if not self.enabled:
            return
        rec = {"time": _now(), "stage": self.stage, "event": event, **fields}
        line = json.dumps(rec, default=_jsonable)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(line + "\n")
        if self.echo is not None:
            body = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())
            self.echo(f"[{self.stage}] {event} {body}".rstrip())
        for m in self.mirrors:
            m.observe(event, fields)

    def close(self) -> None:
        """Close the mirrors (the curves' final draw); the log file itself needs no closing."""
        mirrors, self.mirrors = self.mirrors, []
        for m in mirrors:
            m.close()


@dataclass
class StageContext:
    """What a stage body gets.

    ``inputs`` maps every upstream stage (direct and transitive) to its folder; ``resume`` is
    True when the folder holds partial output of an earlier run with the same inputs (a
    training body then resumes from its ``last.pt``); ``forced`` when the user asked for a
    re-run from scratch (``--force``), so a body reuses nothing of ``<stage>.prev``.
    """

    stage: str
    run_dir: Path
    stage_dir: Path
    cfg: PipelineConfig
    device: torch.device
    log: JsonlLogger
    inputs: dict[str, Path] = field(default_factory=dict)
    resume: bool = False
    rank: int = 0
    forced: bool = False

    @property
    def section(self) -> Any:
        """This stage's config section (``cfg.<stage>``)."""
        return getattr(self.cfg, self.stage)

    @property
    def is_main(self) -> bool:
        return self.rank == 0


StageFn = Callable[[StageContext], Optional[Mapping[str, Any]]]


# --------------------------------------------------------------------------- hashes
def run_dir_for(cfg: PipelineConfig, root: str | Path = "runs") -> Path:
    return Path(root) / cfg.name


def stage_dependencies(stage: str, cfg: Optional[PipelineConfig] = None) -> tuple[str, ...]:
    """Direct dependencies of ``stage`` under ``cfg``: :data:`DEPENDENCIES` less those that
    ``cfg`` does not need (evaluate needs ``segment`` only with ``evaluate.masks: predicted``).
    Without ``cfg``, all of :data:`DEPENDENCIES`."""
    _check_stage(stage)
    deps = DEPENDENCIES[stage]
    if cfg is None:
        return deps
    return tuple(d for d in deps if _CONDITIONAL.get((stage, d), lambda c: True)(cfg))


def upstream_of(stage: str, cfg: Optional[PipelineConfig] = None) -> list[str]:
    """All stages ``stage`` depends on under ``cfg`` (:func:`stage_dependencies`), directly or
    transitively, in STAGES order."""
    _check_stage(stage)
    seen: set[str] = set()
    todo = list(stage_dependencies(stage, cfg))
    while todo:
        d = todo.pop()
        if d not in seen:
            seen.add(d)
            todo.extend(stage_dependencies(d, cfg))
    return [s for s in STAGES if s in seen]


def _hashed_section(cfg: PipelineConfig, stage: str, result: bool = False) -> dict[str, Any]:
    """The part of a stage's section its hash covers: all of it, but the data section's machine
    settings (:data:`datagen.config.MACHINE_KEYS`, e.g. ``render.egl_devices``) and the options
    added later while at their earlier value; with ``result`` also without the operational keys
    (:func:`pipelines.config.hash_record`)."""
    if stage == "data":
        return data_record(cfg.data)
    return hash_record(getattr(cfg, stage), result)


def stage_hashes(cfg: PipelineConfig, result: bool = False) -> dict[str, str]:
    """Input hash of every stage: own section (+ run seed for training stages) + dependencies'.
    ``result``: the result hashes instead, which leave out the operational keys (how often a
    stage logs and checkpoints, its loader workers): a done stage whose marker holds the
    current result hash stays done when only those were edited (:func:`stage_status`)."""
    out: dict[str, str] = {}
    for s in STAGES:  # STAGES is topologically ordered
        payload: dict[str, Any] = {"stage": s, "section": _hashed_section(cfg, s, result),
                                   "deps": {d: out[d] for d in stage_dependencies(s, cfg)}}
        if s != "data":  # the data section has its own seed
            payload["seed"] = cfg.seed
        out[s] = config_hash(payload)
    return out


def marker_hashes(cfg: PipelineConfig) -> dict[str, dict[str, str]]:
    """``{"hash": stage_hashes(cfg), "result_hash": stage_hashes(cfg, result=True)}``: what a
    stage's markers record."""
    return {"hash": stage_hashes(cfg), "result_hash": stage_hashes(cfg, result=True)}


def _current(marker: dict, stage: str, hashes: dict[str, dict[str, str]]) -> bool:
    """Whether ``marker`` was written for the current inputs of ``stage``: its input hash, or
    its result hash (an edit of operational keys only). Markers written before result hashes
    existed have only ``hash``."""
    return any(k in marker and marker[k] == h[stage] for k, h in hashes.items())


def _check_stage(stage: str) -> None:
    if stage not in STAGES:
        raise RunnerError(f"unknown stage '{stage}' (stages: {', '.join(STAGES)})")


def read_marker(path: Path) -> Optional[dict]:
    """A marker's content, or None when absent or unreadable (an unreadable one counts as absent)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _has_output(stage_dir: Path) -> bool:
    if not stage_dir.is_dir():
        return False
    return any(p.name not in _BOOKKEEPING for p in stage_dir.iterdir())


def prerendered_data(data_dir: Path, cfg: PipelineConfig) -> bool:
    """Whether an unmarked ``data/`` folder holds splits rendered by ``drpose-data render`` from
    this very data config (each split folder has a dataset.json whose recorded config equals
    ``cfg.data``), so the data stage can adopt it and render only what is missing."""
    found, record = False, data_record(cfg.data)
    for entry in data_dir.iterdir():
        if entry.name in _BOOKKEEPING or entry.name.startswith("."):
            continue
        if not entry.is_dir() or entry.name not in cfg.data.frames:
            return False
        try:
            index = json.loads((entry / "dataset.json").read_text())
        except (OSError, json.JSONDecodeError):
            return False
        if not isinstance(index, dict) or index.get("split") != entry.name:
            return False
        if without_machine_keys(index.get("config")) != record:  # rendered on other GPUs: the same data
            return False
        found = True
    return found


def stage_status(run_dir: str | Path, cfg: PipelineConfig) -> dict[str, str]:
    """Status of every stage: 'done' | 'stale' | 'partial' | 'missing'.

    * done: DONE.json with the current input hash, built on the current markers of its
      dependencies, which are all done themselves.
    * stale: DONE.json (or partial output) from other inputs, or a dependency that is not
      done or was re-run since.
    * partial: no DONE.json, but STARTED.json with the current inputs and output beside it
      (a checkpoint, shards): running it resumes. Also a ``data/`` folder without markers
      rendered by ``drpose-data`` from the same data config (:func:`prerendered_data`).
    * missing: nothing usable.
    """
    run_dir = Path(run_dir)
    hashes = marker_hashes(cfg)
    status: dict[str, str] = {}
    markers: dict[str, Optional[dict]] = {}
    for s in STAGES:
        d = run_dir / s
        done = read_marker(d / DONE)
        markers[s] = done

        def upstream_ok(m: dict) -> bool:
            ups = m.get("upstream") or {}
            return all(status[dep] == "done" and markers[dep] is not None
                       and ups.get(dep) == markers[dep].get("run_id") for dep in stage_dependencies(s, cfg))

        if done is not None:
            status[s] = "done" if _current(done, s, hashes) and upstream_ok(done) else "stale"
            continue
        started = read_marker(d / STARTED)
        if not _has_output(d):
            status[s] = "missing"
        elif started is not None and _current(started, s, hashes) and upstream_ok(started):
            status[s] = "partial"
        elif started is None and s == "data" and prerendered_data(d, cfg):
            status[s] = "partial"
        else:
            status[s] = "stale"
    return status


# --------------------------------------------------------------------------- running
def write_run_config(cfg: PipelineConfig, run_dir: str | Path) -> Path:
    """Write ``run_dir/config.yaml`` (resolved, atomic) and the inference spec derived from it,
    ``run_dir/inference.json`` (:func:`pipelines.spec.inference_spec`); each is rewritten only
    when it changed. Returns the config's path."""
    from drpose.inference import write_inference_spec
    from pipelines.spec import inference_spec  # imports the stage modules, which import this one

    write_inference_spec(run_dir, inference_spec(cfg))
    path = Path(run_dir) / "config.yaml"
    write_text_if_changed(path, "# resolved drpose pipeline config (written by the runner)\n" + yaml.safe_dump(
        cfg.model_dump(mode="json"), sort_keys=False))
    return path


def prev_dir(stage_dir: Path) -> Path:
    """Where a re-run stage's previous output is kept: ``<stage>.prev`` beside ``stage_dir``."""
    return stage_dir.with_name(stage_dir.name + ".prev")


def _move_aside(stage_dir: Path) -> Optional[Path]:
    """Keep the previous output of a stage being re-run as ``<stage>.prev`` (one generation)."""
    if not stage_dir.exists():
        return None
    prev = prev_dir(stage_dir)
    if prev.exists():
        shutil.rmtree(prev)
    stage_dir.rename(prev)
    return prev


def _device_for(cfg: PipelineConfig) -> torch.device:
    dev = resolve_device(cfg.device)
    if dev.type == "cuda" and "LOCAL_RANK" in os.environ:
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return dev


def _last_write(stage_dir: Path) -> Optional[float]:
    """The newest modification time (unix s) of anything in ``stage_dir``, or None."""
    times = [p.stat().st_mtime for p in stage_dir.rglob("*") if p.is_file()] if stage_dir.is_dir() else []
    return max(times) if times else None


def _mirrors(stage: str, stage_dir: Path, tensorboard: bool) -> list[Any]:
    """What a stage's logger feeds besides log.jsonl: a training stage's live curves
    (curves.png, metrics.csv) and, when asked for and importable, TensorBoard."""
    if stage not in TRAINING_STAGES:
        return []
    from pipelines.curves import LiveCurves, TensorBoardMirror

    return [LiveCurves(stage_dir)] + ([TensorBoardMirror(stage_dir)] if tensorboard else [])


def _earlier_invocations(started: Optional[dict], stage_dir: Path) -> list[dict]:
    """``{started_at, seconds}`` of every earlier invocation of a stage being resumed.

    An invocation that failed recorded its seconds; one that was killed is counted from its
    start to the last write in the stage folder (its checkpoint or log line).
    """
    if not started:
        return []
    runs = [dict(r) for r in started.get("invocations", []) if isinstance(r, dict)]
    last = {"started_at": started.get("started_at"), "seconds": started.get("seconds")}
    if last["seconds"] is None:
        t0, t1 = started.get("started_unix"), _last_write(stage_dir)
        last["seconds"] = round(max(t1 - t0, 0.0), 3) if isinstance(t0, (int, float)) and t1 else 0.0
    return runs + [last]


def run_stages(
    cfg: PipelineConfig,
    run_dir: str | Path,
    stages: Iterable[str],
    force: Iterable[str] = (),
    registry: Optional[Mapping[str, StageFn]] = None,
    *,
    device: Optional[torch.device] = None,
    echo: Optional[Callable[[str], None]] = None,
) -> dict[str, str]:
    """Run ``stages`` (in pipeline order) in ``run_dir``; returns stage -> 'skipped' | 'ran'.

    Done stages are skipped; missing, partial (resumed) and stale ones run; ``force`` re-runs
    from scratch. A stale or forced stage's old folder is kept as ``<stage>.prev``. The DONE
    marker is written only when the body returns. A dependency outside ``stages`` must be done.
    Under torch.distributed every rank runs the bodies (they shard their work by rank), only
    rank 0 writes files here, and all ranks meet at a barrier around each stage.
    """
    run_dir = Path(run_dir)
    registry = dict(registry or {})
    wanted = set(stages)
    for s in wanted:
        _check_stage(s)
    force = set(force)
    for s in force:
        _check_stage(s)
    if not force <= wanted:
        raise RunnerError(f"--force {sorted(force - wanted)}: not among the stages being run {sorted(wanted)}")
    order = [s for s in STAGES if s in wanted]
    rank, _ = _dist()
    main = rank == 0
    device = device if device is not None else _device_for(cfg)

    status0 = stage_status(run_dir, cfg)
    unregistered = [s for s in order if s not in registry and (s in force or status0[s] != "done")]
    if unregistered:
        raise RunnerError(f"no implementation registered for stage(s) {unregistered}")
    tb_ok = False
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_run_config(cfg, run_dir)
        if cfg.tensorboard and any(s in TRAINING_STAGES for s in order):
            from pipelines.curves import tensorboard_problem

            problem = tensorboard_problem()
            if problem:
                print(f"warning: {problem}", file=sys.stderr)
            tb_ok = problem is None
    _barrier()

    hashes = marker_hashes(cfg)
    result: dict[str, str] = {}
    threads, caller_threads = resolve_threads(cfg.threads), torch.get_num_threads()
    try:
        for s in order:
            ran = _run_one(s, cfg, run_dir, registry, force, hashes, threads, rank, main, device, echo, tb_ok)
            result[s] = "ran" if ran else "skipped"
    finally:
        torch.set_num_threads(caller_threads)
    _barrier()
    return result


def _run_one(s: str, cfg: PipelineConfig, run_dir: Path, registry: Mapping[str, StageFn], force: set[str],
             hashes: dict[str, dict[str, str]], threads: int, rank: int, main: bool, device: torch.device,
             echo: Optional[Callable[[str], None]], tensorboard: bool = False) -> bool:
    """Run stage ``s`` unless it is done (then False); see :func:`run_stages`."""
    _barrier()  # every rank decides on the same state of the markers
    if stage_status(run_dir, cfg)[s] == "done" and s not in force:  # no lock: a done run may be read-only
        if echo:
            echo(f"[{s}] done (inputs unchanged), skipped")
        return False
    with stage_lock(run_dir, s) if main else contextlib.nullcontext():
        status = stage_status(run_dir, cfg)  # again under the lock: a holder may just have finished it
        if status[s] == "done" and s not in force:
            if echo:
                echo(f"[{s}] done (inputs unchanged), skipped")
            return False
        return _run_held(s, cfg, run_dir, registry, force, hashes, threads, rank, main, device, echo,
                             status, tensorboard)


def _run_held(s: str, cfg: PipelineConfig, run_dir: Path, registry: Mapping[str, StageFn], force: set[str],
                  hashes: dict[str, dict[str, str]], threads: int, rank: int, main: bool, device: torch.device,
                  echo: Optional[Callable[[str], None]], status: dict[str, str], tensorboard: bool = False) -> bool:
    """The body of :func:`_run_one` for a stage that runs, under its lock."""
    if s not in registry:
        raise RunnerError(f"no implementation registered for stage '{s}'")
    deps = stage_dependencies(s, cfg)
    for dep in deps:
        if status[dep] != "done":
            raise RunnerError(f"stage '{s}' needs '{dep}', which is {status[dep]}: "
                              f"run '{dep}' first (or run all stages)")
    stage_dir = run_dir / s
    fresh = s in force or status[s] == "stale"
    if status[s] == "missing":
        started = read_marker(stage_dir / STARTED)
        fresh = started is not None and not _current(started, s, hashes)
    resume = status[s] == "partial" and not fresh
    markers = {d: read_marker(run_dir / d / DONE) or {} for d in deps}
    upstream = {d: m.get("run_id") for d, m in markers.items()}
    earlier = _earlier_invocations(read_marker(stage_dir / STARTED), stage_dir) if resume else []
    started_at, started_unix = _now(), time.time()
    marked = {k: h[s] for k, h in hashes.items()}  # hash and result_hash
    started = {"stage": s, **marked, "started_at": started_at, "started_unix": started_unix,
               "threads": threads, "invocations": earlier, "upstream": upstream,
               "section": getattr(cfg, s).model_dump(mode="json")}
    if main:
        if fresh:
            _move_aside(stage_dir)
        stage_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(stage_dir / STARTED, started)
    _barrier()
    log = JsonlLogger(stage_dir / LOG, stage=s, enabled=main, echo=echo if main else None,
                      mirrors=_mirrors(s, stage_dir, tensorboard))
    ctx = StageContext(stage=s, run_dir=run_dir, stage_dir=stage_dir, cfg=cfg, device=device, log=log,
                       inputs={u: run_dir / u for u in upstream_of(s, cfg)}, resume=resume, rank=rank,
                       forced=s in force)
    torch.set_num_threads(threads)  # after the previous stage: rendering and bodies may change it
    log("start", hash=marked["hash"], resume=resume, fresh=fresh, threads=threads)
    t0 = time.perf_counter()
    try:
        summary = registry[s](ctx)
    except BaseException as e:
        seconds = time.perf_counter() - t0
        try:  # the next invocation adds this one's time to the stage's total
            log("failed", error=f"{type(e).__name__}: {e}", seconds=seconds)
            if main:
                write_json_atomic(stage_dir / STARTED, {**started, "seconds": round(seconds, 3)})
        except OSError:
            pass  # e.g. the disk is full: the original error is the one to report
        try:  # the curves up to the failure (a NaN stop is where they help most)
            log.close()
        except Exception:
            pass  # never mask the original error
        raise
    log.close()  # the final curves, before DONE.json: a done stage has them
    seconds = time.perf_counter() - t0
    if summary is not None and not isinstance(summary, Mapping):
        raise RunnerError(f"stage '{s}' returned {type(summary).__name__}; expected a dict summary or None")
    summary = json.loads(json.dumps(dict(summary or {}), default=_jsonable))
    _barrier()
    invocations = earlier + [{"started_at": started_at, "seconds": round(seconds, 3)}]
    if main:
        write_json_atomic(stage_dir / DONE, {
            "stage": s, **marked, "run_id": uuid.uuid4().hex, "started_at": started_at,
            "finished_at": _now(), "seconds": round(seconds, 3),
            "seconds_total": round(sum(float(r["seconds"]) for r in invocations), 3),
            "invocations": invocations, "threads": threads, "summary": summary, "upstream": upstream,
        })
    log("done", seconds=seconds)
    return True
