"""``drpose-pipeline config show`` / ``config validate`` (with KEY=VALUE overrides)."""
from __future__ import annotations

from pathlib import Path

import yaml
from typer.testing import CliRunner

from pipelines import curves
from pipelines.cli import app
from pipelines.config import load_pipeline_config

from test_pipeline_stages import _widget_meshes, tiny_config, write_config

cli = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
CI = ROOT / "configs" / "ci.yaml"


def test_show_prints_the_merged_config_with_defaults_filled():
    r = cli.invoke(app, ["config", "show", "-c", str(CI), "name=exp2", "prior.train.steps=5"])
    assert r.exit_code == 0, r.output
    shown = yaml.safe_load(r.output)
    assert shown == load_pipeline_config(CI, ["name=exp2", "prior.train.steps=5"]).model_dump(mode="json")
    assert shown["name"] == "exp2" and shown["prior"]["train"]["steps"] == 5
    # defaults the file does not state: the stage recipe's optimiser, the top-level options
    assert shown["prior"]["train"]["optimizer"] == "adam" and shown["tensorboard"] is False
    assert shown["evaluate"]["vis_worst"] == 8
    r = cli.invoke(app, ["config", "show", "-c", str(CI), "evaluate.vis_worst=-1"])
    assert r.exit_code == 2 and r.output.strip() == ("error: command line: evaluate.vis_worst: Input should be "
                                                     "greater than or equal to 0")


def test_validate_checks_keys_stages_and_meshes(tmp_path):
    r = cli.invoke(app, ["config", "validate", "-c", str(CI)])
    assert r.exit_code == 0, r.output
    assert "ci.yaml: ok, run folder runs/ci" in r.output and "meshes: mug: 4 procedural" in r.output
    for args, words in (
        (["completion.enabled_categories=[botle]"], "completion.enabled_categories"),
        (["deformation.model.overrides.hed_dims=[8]"], "deformation.model.overrides.hed_dims: unknown key"),
        (["prior.split=test"], "prior.split: split 'test' has no frames"),
        (["prior.train.lrr=1"], "error: command line: prior.train.lrr: unknown key"),
    ):
        r = cli.invoke(app, ["config", "validate", "-c", str(CI), *args])
        assert r.exit_code == 2 and words in r.output and len(r.output.strip().splitlines()) == 1, r.output
        assert r.output.startswith("error: ")


def test_validate_lists_and_reads_folder_meshes(tmp_path):
    cfg = tiny_config([{"name": "widget", "source": "folder", "folder": "meshes", "scale": [0.12, 0.2],
                        "models": 4}])
    path = write_config(tmp_path / "widgets.yaml", cfg)
    r = cli.invoke(app, ["config", "validate", "-c", str(path)])
    assert r.exit_code == 2 and "data.categories: category 'widget': mesh folder" in r.output
    assert "not found" in r.output and "Traceback" not in r.output
    _widget_meshes(tmp_path / "meshes")
    (tmp_path / "meshes" / "broken.obj").write_bytes(b"\x00\x01 not a mesh")
    r = cli.invoke(app, ["config", "validate", "-c", str(path)])
    assert r.exit_code == 0 and "meshes: widget: 4 folder (3 train, 1 held out)" in r.output, r.output
    r = cli.invoke(app, ["config", "validate", "-c", str(path), "--read-meshes"])
    assert r.exit_code == 0 and "4 folder (3 train, 1 held out), 3 read" in r.output, r.output
    assert "warning:" in r.output and "broken.obj" in r.output  # the skip is counted and named
    r = cli.invoke(app, ["config", "validate", "-c", str(path), "--read-meshes", "data.meshes.strict=true"])
    assert r.exit_code == 2 and "broken.obj" in r.output and r.output.startswith("error: ")


def test_validate_says_when_tensorboard_is_asked_for_but_missing(monkeypatch):
    monkeypatch.setattr(curves, "tensorboard_problem", lambda: "tensorboard: true, but it does not import")
    r = cli.invoke(app, ["config", "validate", "-c", str(CI), "tensorboard=true"])
    assert r.exit_code == 0
    assert r.output.strip().splitlines()[-1] == ("warning: " + str(CI) + " (with 1 override): tensorboard: true, "
                                                 "but it does not import")
    r = cli.invoke(app, ["config", "validate", "-c", str(CI)])
    assert "tensorboard" not in r.output
