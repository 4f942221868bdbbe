"""The drpose-data command line: render -> validate -> inspect -> export-nocs -> import-nocs."""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from datagen.cli import app  # noqa: E402

CONFIG = """\
data:
  seed: 5
  frames: {train: 4}
  frames_per_shard: 2
  camera: {width: 320, height: 240, fx: 288.75, fy: 288.75, cx: 159.5, cy: 119.5}
  meshes: {val_fraction: 0.0}
  categories:
    - {name: bottle, symmetry: y, models: 2}
    - {name: mug, models: 2}
    - {name: laptop, models: 2}
  scene: {objects: [2, 3], distractors: [0, 0]}
"""


def test_cli_round_trip(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(CONFIG)
    ds, runner = tmp_path / "ds", CliRunner()
    r = runner.invoke(app, ["render", "--config", str(cfg), "--out", str(ds), "-q"])
    assert r.exit_code == 0, r.output
    assert "2 shard(s) written" in r.output and "skipped meshes: 0" in r.output

    r = runner.invoke(app, ["render", "--config", str(cfg), "--out", str(ds), "-q"])  # resume: nothing to do
    assert r.exit_code == 0 and "0 shard(s) written, 2 already complete" in r.output

    r = runner.invoke(app, ["validate", str(ds)])
    assert r.exit_code == 0, r.output

    r = runner.invoke(app, ["inspect", str(ds), "--max-frames", "2"])
    assert r.exit_code == 0, r.output
    assert len(list((ds / "inspect").glob("frame-*.png"))) == 2

    nocs, back = tmp_path / "nocs", tmp_path / "back"
    r = runner.invoke(app, ["export-nocs", str(ds), "--out", str(nocs), "-q"])
    assert r.exit_code == 0, r.output
    assert len(list(nocs.rglob("*_coord.png"))) == 4
    r = runner.invoke(app, ["import-nocs", "--root", str(nocs), "--split", "camera_train", "--out", str(back), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(next(back.glob("shard-*.h5")), "r") as f, h5py.File(ds / "shard-00000.h5", "r") as g:
        np.testing.assert_array_equal(f["depth"][0], g["depth"][0])


def test_cli_validate_fails_on_corruption(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(CONFIG.replace("train: 4", "train: 2"))
    ds, runner = tmp_path / "ds", CliRunner()
    assert runner.invoke(app, ["render", "--config", str(cfg), "--out", str(ds), "-q"]).exit_code == 0
    shard = ds / "shard-00000.h5"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    r = runner.invoke(app, ["validate", str(ds)])
    assert r.exit_code == 1
    assert "shard-00000.h5" in r.output


def test_cli_config_errors(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("data:\n  frames_per_shrd: 3\n")
    r = CliRunner().invoke(app, ["render", "--config", str(cfg), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2
    assert "bad.yaml: data.frames_per_shrd: unknown key" in r.output
    r = CliRunner().invoke(app, ["render", "--config", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "missing.yaml" in r.output


def _one_error_line(r, expected):
    assert r.exit_code == 2, r.output
    assert r.stderr.strip().splitlines() == [f"error: {expected}"], r.stderr
    assert "Traceback" not in r.output


def test_cli_bad_option_values_are_one_line_like_config_errors(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(CONFIG)
    base = ["render", "--config", str(cfg), "--out", str(tmp_path / "x"), "-q"]
    r = CliRunner().invoke(app, base + ["--frames", "-3"])
    _one_error_line(r, "--frames -3: split 'train': frame count must be >= 0")
    r = CliRunner().invoke(app, base + ["--frames", "2", "--split", "tset"])
    _one_error_line(r, "--frames 2: split 'tset': splits are train, val, test")
    r = CliRunner().invoke(app, base + ["--platform", "vulkan"])
    _one_error_line(r, "--platform vulkan: Input should be 'egl' or 'osmesa'")
    assert not (tmp_path / "x").exists()


def test_cli_binary_config_and_os_errors(tmp_path, monkeypatch):
    import errno

    binary = tmp_path / "cfg.yaml"
    binary.write_bytes(b"data:\n  seed: 1\n\xff\xd8\xff\xe0 JFIF")
    r = CliRunner().invoke(app, ["render", "--config", str(binary), "--out", str(tmp_path / "x")])
    _one_error_line(r, f"{binary}: not a text file (line 3, byte 0xff is not UTF-8)")
    r = CliRunner().invoke(app, ["render", "--config", str(tmp_path), "--out", str(tmp_path / "x")])
    _one_error_line(r, f"{tmp_path}: cannot read config: is a directory")

    binary.write_text(CONFIG)
    shard = tmp_path / "x" / "shard-00001.h5"

    def full(*a, **k):  # what datagen.shards raises when the disk fills during a shard
        raise OSError(errno.ENOSPC, "No space left on device", str(shard))

    monkeypatch.setattr("datagen.generate.render_split", full)
    r = CliRunner().invoke(app, ["render", "--config", str(binary), "--out", str(tmp_path / "x"), "-q"])
    _one_error_line(r, f"{shard}: no space left on device")

    def denied(root):
        raise PermissionError(errno.EACCES, "Permission denied", str(root))

    monkeypatch.setattr("datagen.validate.validate_dataset", denied)
    r = CliRunner().invoke(app, ["validate", str(tmp_path / "x")])
    _one_error_line(r, f"{tmp_path / 'x'}: permission denied")
