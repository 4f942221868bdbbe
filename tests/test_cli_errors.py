"""OS and input errors at the command lines: one line ``error: <path>: <what>``, exit 2, and
nothing finished destroyed (issue: OS errors print tracebacks).

As root, chmod does not stop writes, so read-only folders are read-only bind mounts and a full
disk is a small tmpfs; those tests are skipped (with the reason) where mounting is not
permitted. The others simulate the OSError and always run.
"""
from __future__ import annotations

import errno
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from drpose.utils.config import ConfigError, StrictModel, read_yaml
from drpose.utils.errors import describe_oserror, error_message, strip_torch_advice, torch_load_reason
from drpose.utils.io import atomic_path, torch_save_atomic, write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
CI_CONFIG = ROOT / "configs" / "ci.yaml"
TINY_DATA = """\
data:
  seed: 5
  frames: {train: 4}
  frames_per_shard: 2
  camera: {width: 160, height: 120, fx: 144.4, fy: 144.4, cx: 79.5, cy: 59.5}
  meshes: {val_fraction: 0.0}
  categories:
    - {name: bottle, symmetry: y, models: 2}
    - {name: mug, models: 2}
  scene: {objects: [1, 2], distractors: [0, 0]}
"""


def one_error_line(r, *needles: str) -> str:
    """Exit 2 and exactly one ``error:`` line on stderr containing ``needles``, no traceback.

    ``r``: a CliRunner result or a finished subprocess.
    """
    if isinstance(r, subprocess.CompletedProcess):
        code, stderr, output = r.returncode, r.stderr, r.stdout + r.stderr
    else:
        code, stderr, output = r.exit_code, r.stderr, r.output
    assert code == 2, output
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in output and "Errno" not in output, output
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def invoke(app, args):
    return CliRunner().invoke(app, [str(a) for a in args])


# ------------------------------------------------------------------ the shared message
@pytest.mark.parametrize("code, words", [
    (errno.EROFS, "read-only file system"), (errno.ENOSPC, "no space left on device"),
    (errno.EDQUOT, "disk quota exceeded"), (errno.EACCES, "permission denied"), (errno.EPERM, "permission denied"),
    (errno.ENOENT, "no such file or directory"), (errno.EISDIR, "is a directory"),
    (errno.ENOTDIR, "not a directory"), (errno.EXDEV, os.strerror(errno.EXDEV).lower()),
])
def test_oserror_in_plain_words(code, words):
    e = OSError(code, os.strerror(code), "/data/run/x.json")
    assert describe_oserror(e) == f"/data/run/x.json: {words}" == error_message(e)
    assert describe_oserror(OSError(code, os.strerror(code)), path="out.h5") == f"out.h5: {words}"
    assert error_message(PermissionError("refusing to unpickle x")) == "refusing to unpickle x"  # no errno: as raised


def test_torch_advice_is_stripped_from_embedded_load_errors(tmp_path):
    bad = tmp_path / "priors.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(Exception) as ei:
        torch.load(bad, weights_only=True)
    assert "weights_only" in str(ei.value)  # what torch says ...
    msg = strip_torch_advice(f"{bad}: cannot read priors ({type(ei.value).__name__}: {ei.value})")
    assert msg == f"{bad}: cannot read priors (UnpicklingError: {torch_load_reason(ei.value)})"  # ... and we say
    assert "weights_only" not in msg and "\n" not in msg
    assert strip_torch_advice("x.pt: something else") == "x.pt: something else"


def test_yaml_errors_are_one_line(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("data:\n  frames: {train: 4\n  seed: 1\n")
    with pytest.raises(ConfigError) as ei:
        read_yaml(p)
    assert str(ei.value).startswith(f"{p}: invalid YAML: ") and "(line 3, column" in str(ei.value)
    assert "\n" not in str(ei.value)


# ------------------------------------------------------------------ atomic writes
def test_failed_atomic_writes_keep_the_old_file_and_leave_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "metrics.json"
    write_text_atomic(path, "old")
    with pytest.raises(OSError) as ei:  # a write's own error names no file: the target is named
        with atomic_path(path) as tmp:
            tmp.write_text("partial")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert ei.value.errno == errno.ENOSPC and ei.value.filename == str(path)
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(path) as tmp:
            tmp.write_text("partial")
            raise KeyboardInterrupt
    import tempfile

    def read_only(*a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp_path / ".tmp-metrics.json.abc"))

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    with pytest.raises(OSError) as ei:
        write_text_atomic(path, "new")
    assert describe_oserror(ei.value) == f"{path}: read-only file system"  # not the temporary name
    monkeypatch.undo()
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
    with pytest.raises(NotADirectoryError):  # a file where the folder should be
        write_text_atomic(path / "x.json", "new")


# ------------------------------------------------------------------ drpose-pipeline (simulated)
def test_pipeline_commands_report_os_errors_in_one_line(tmp_path, monkeypatch):
    import pipelines.runner
    from pipelines.cli import app

    stage_dir = tmp_path / "runs" / "ci" / "prior"

    def denied(*a, **k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(stage_dir))

    monkeypatch.setattr(pipelines.runner, "run_stages", denied)
    for cmd in ("all", "prior"):
        one_error_line(invoke(app, [cmd, "--config", CI_CONFIG, "--runs-root", tmp_path / "runs", "--no-progress"]),
                       f"error: {stage_dir}: permission denied")
    monkeypatch.setenv("DRPOSE_TRACEBACK", "1")
    r = invoke(app, ["all", "--config", CI_CONFIG, "--runs-root", tmp_path / "runs"])
    assert isinstance(r.exception, PermissionError)  # the traceback on request


def test_pipeline_binary_config(tmp_path):
    from pipelines.cli import app

    binary = tmp_path / "model.yaml"
    binary.write_bytes(b"PK\x03\x04\x14\x00\x00\x00\x08\x00\xa4\x81")  # e.g. a checkpoint given by mistake
    for args in (["all", "--config", binary], ["status", "--config", binary]):
        one_error_line(invoke(app, args), f"error: {binary}: not a text file (line 1, byte 0xa4 is not UTF-8)")
    run = tmp_path / "runs" / "x"
    run.mkdir(parents=True)
    (run / "config.yaml").write_bytes(b"\xff\xfe\x00")
    one_error_line(invoke(app, ["status", "x", "--runs-root", tmp_path / "runs"]),
                   f"error: {run / 'config.yaml'}: not a text file")


# ------------------------------------------------------------------ real read-only folders and full disks
# (fixtures read_only and small_disk: tests/conftest.py)


def _run_cli(module: str, *args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl")}
    env.pop("DRPOSE_TRACEBACK", None)
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


def test_read_only_runs_root_and_dataset_folder(read_only):
    src, ro = read_only
    (src / "ci").mkdir()
    (src / "ci" / "keep.txt").write_text("finished")
    p = _run_cli("pipelines.cli", "all", "--config", CI_CONFIG, "--runs-root", ro, "--no-progress")
    one_error_line(p, f"error: {ro / 'ci'}", "read-only file system")
    data = src / "data.yaml"
    data.write_text(TINY_DATA)
    p = _run_cli("datagen.cli", "render", "--config", data, "--out", ro / "ds", "-q")
    one_error_line(p, f"error: {ro / 'ds'}: read-only file system")
    assert (src / "ci" / "keep.txt").read_text() == "finished" and sorted(os.listdir(src)) == ["ci", "data.yaml"]


def test_evaluate_into_a_read_only_folder(read_only, tmp_path):
    from drpose.eval.predictions import synthetic_predictions, write_predictions
    from pipelines.cli import app

    src, ro = read_only
    preds = tmp_path / "predictions.jsonl"
    write_predictions(preds, synthetic_predictions(3, seed=1))
    one_error_line(invoke(app, ["evaluate", "--predictions", preds, "--out", ro / "eval", "--no-plots"]),
                   f"error: {ro / 'eval'}: read-only file system")
    # an existing output folder: the earlier results stay as they were
    r = invoke(app, ["evaluate", "--predictions", preds, "--out", src / "eval", "--no-plots"])
    assert r.exit_code == 0, r.output
    before = (src / "eval" / "metrics.json").read_bytes()
    one_error_line(invoke(app, ["evaluate", "--predictions", preds, "--out", ro / "eval", "--no-plots"]),
                   f"error: {ro / 'eval' / 'report.md'}: read-only file system")
    assert (src / "eval" / "metrics.json").read_bytes() == before
    assert sorted(p.name for p in (src / "eval").iterdir()) == ["metrics.json", "report.md"]


def _pages(path: Path) -> int:
    return math.ceil(path.stat().st_size / 4096)


def test_disk_full_while_rendering_keeps_finished_shards_and_resumes(small_disk, tmp_path):
    from datagen.cli import app

    cfg = tmp_path / "data.yaml"
    cfg.write_text(TINY_DATA)
    ref = tmp_path / "ref"
    r = invoke(app, ["render", "--config", cfg, "--out", ref / "ds", "-q"])
    assert r.exit_code == 0, r.output
    files = [p for p in ref.rglob("*") if p.is_file()]
    second = ref / "ds" / "shard-00001.h5"
    # room for everything but half of the second shard
    disk = small_disk(4096 * (sum(_pages(p) for p in files) - _pages(second) // 2))
    out = disk / "ds"
    one_error_line(invoke(app, ["render", "--config", cfg, "--out", out, "-q"]), "no space left on device", str(out))
    assert (out / "shard-00000.h5").read_bytes() == (ref / "ds" / "shard-00000.h5").read_bytes()
    assert not (out / "shard-00001.h5").exists() and not list(out.glob(".tmp-*"))

    small_disk(64 << 20)  # space freed: the rerun resumes after the finished shard
    r = invoke(app, ["render", "--config", cfg, "--out", out, "-q"])
    assert r.exit_code == 0 and "1 shard(s) written, 1 already complete" in r.output, r.output
    for name in ("shard-00000.h5", "shard-00001.h5"):
        assert (out / name).read_bytes() == (ref / "ds" / name).read_bytes()


class _Cfg(StrictModel):
    n: int = 1


def test_disk_full_while_saving_a_checkpoint(small_disk):
    from drpose.models import load_checkpoint, save_checkpoint

    disk = small_disk(64 << 10)
    path = disk / "model.pt"
    save_checkpoint(path, torch.nn.Linear(4, 4), _Cfg(), "tiny", extra={"step": 1})
    with pytest.raises(OSError) as ei:  # torch itself would say "unexpected pos"
        save_checkpoint(path, torch.nn.Linear(256, 256), _Cfg(), "tiny", extra={"step": 2})
    assert describe_oserror(ei.value) == f"{path}: no space left on device"
    assert load_checkpoint(path)["extra"]["step"] == 1 and os.listdir(disk) == ["model.pt"]
    with pytest.raises(OSError, match="No space left"):
        torch_save_atomic(disk / "other.pt", {"w": torch.zeros(1 << 16)})
    assert os.listdir(disk) == ["model.pt"]


def test_atomic_writes_get_the_mode_of_a_plain_open(tmp_path):
    from drpose.utils.io import write_text_atomic

    old = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
        (tmp_path / "b.txt").write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o644
