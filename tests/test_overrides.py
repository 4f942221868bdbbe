"""Command-line config overrides (drpose.utils.overrides): KEY=VALUE merged before validation, the
same errors as in a file, recorded in the run's config.yaml and seen by the stage hashes."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from drpose.utils.config import ConfigError
from pipelines.cli import app
from pipelines.config import load_pipeline_config
from drpose.utils.overrides import apply_overrides, override_source, parse_data_override, parse_override
from pipelines.runner import STAGES, run_stages, stage_hashes

cli = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "configs" / "small.yaml"


def test_values_are_yaml_and_replace_what_the_key_held():
    data = {"prior": {"train": {"steps": 5, "lr": 0.1}}, "data": {"categories": [{"name": "mug", "models": 2}]}}
    out = apply_overrides(data, ["prior.train.steps=2000", "prior.train.grad_clip=", "data.categories.0.models=8",
                                 "segment.crop=[16, 32]", "registration.train={steps: 3}", "name=exp2",
                                 "evaluate.symmetric=null", "prior.points=7", "prior.points=9"])
    assert out["prior"]["train"] == {"steps": 2000, "lr": 0.1, "grad_clip": None}  # other keys stay
    assert out["data"]["categories"][0] == {"name": "mug", "models": 8}
    assert out["segment"] == {"crop": [16, 32]} and out["registration"] == {"train": {"steps": 3}}
    assert out["name"] == "exp2" and out["evaluate"] == {"symmetric": None} and out["prior"]["points"] == 9
    assert data["prior"]["train"] == {"steps": 5, "lr": 0.1}  # the input is not modified
    assert apply_overrides({"name": "x"}, ["name.sub=1"]) == {"name": {"sub": 1}}  # validation judges it


def test_path_overrides_are_relative_to_the_current_directory(tmp_path):
    ov = parse_override("data.scene.background=bg/", cwd=tmp_path)
    assert ov.value == str(tmp_path / "bg")
    assert parse_override("evaluate.masks=gt", cwd=tmp_path).value == "gt"
    assert parse_override("data.categories.2.folder=m", cwd=tmp_path).value == str(tmp_path / "m")
    assert parse_override("data.meshes.shapenet_root=/abs", cwd=tmp_path).value == "/abs"


def test_data_overrides_may_leave_out_the_data_prefix(tmp_path):
    """drpose-data render's overrides: keys into the data section, ``data.`` optional."""
    assert parse_data_override("render.egl_devices=[0, 1]").key == "data.render.egl_devices"
    assert parse_data_override("data.frames.train=5").key == "data.frames.train"
    assert parse_data_override("scene.background=bg", cwd=tmp_path).value == str(tmp_path / "bg")  # a path key


@pytest.mark.parametrize("text, words", [
    ("prior.train.steps", "an override is KEY=VALUE"),
    ("=3", "an override is KEY=VALUE"),
    ("prior..steps=3", "prior..steps: not a dotted key"),
    ("0.x=1", "the top level is a mapping"),
    ("prior.train=[1,", "prior.train: value '[1,' is not valid YAML"),
])
def test_malformed_overrides(text, words):
    with pytest.raises(ConfigError, match=r"^command line: ") as e:
        parse_override(text)
    assert words in str(e.value)


def test_list_indices_need_a_list_in_range():
    with pytest.raises(ConfigError, match="index 3 is out of range .data.categories has 1 items"):
        apply_overrides({"data": {"categories": [{}]}}, ["data.categories.3.models=1"])
    with pytest.raises(ConfigError, match="data.categories is not a list in the config file"):
        apply_overrides({"data": {}}, ["data.categories.0.models=1"])
    with pytest.raises(ConfigError, match="data.categories is a list; index it with a number"):
        apply_overrides({"data": {"categories": [{}]}}, ["data.categories.name=x"])


def test_validation_errors_name_the_command_line_and_the_key(tmp_path):
    cases = {"prior.train.lrr=1": "command line: prior.train.lrr: unknown key (misspelled?)",
             "registration.train.steps=-1": "command line: registration.train.steps: Input should be greater than or "
                                            "equal to 1",
             "registration.train.steps=many": "command line: registration.train.steps: Input should be a valid integer, "
                                              "unable to parse string as an integer",
             "priors.train.steps=3": "command line: priors: unknown key (misspelled?)",
             "device=tpu": "command line: device: Input should be 'auto', 'cpu' or 'cuda'"}
    for text, message in cases.items():
        with pytest.raises(ConfigError) as e:
            load_pipeline_config(SMALL, [text])
        assert str(e.value) == message
    bad = tmp_path / "bad.yaml"
    bad.write_text("prior: {points: 2}\n")  # an error of the file still names the file
    with pytest.raises(ConfigError, match=r"^.*bad.yaml: prior.points: Input should be greater"):
        load_pipeline_config(bad, ["prior.train.steps=3"])
    assert override_source("prior.train", [parse_override("prior.train.steps=1")], "f.yaml") == "command line"
    assert override_source("prior.points", [parse_override("prior.train.steps=1")], "f.yaml") == "f.yaml"


def test_overrides_reach_the_run_config_and_the_stage_hashes(tmp_path):
    base = load_pipeline_config(SMALL)
    cfg = load_pipeline_config(SMALL, ["registration.train.steps=2000", "name=exp2", "tensorboard=false"])
    assert cfg.name == "exp2" and cfg.registration.train.steps == 2000
    assert cfg.registration.train.lr == base.registration.train.lr  # the rest of the file's recipe stays
    h0, h1 = stage_hashes(base), stage_hashes(cfg)
    assert [s for s in STAGES if h0[s] != h1[s]] == ["registration", "evaluate"]
    run_stages(cfg, tmp_path / cfg.name, ["data"], registry={"data": lambda ctx: {}})
    recorded = yaml.safe_load((tmp_path / "exp2" / "config.yaml").read_text())
    assert recorded["name"] == "exp2" and recorded["registration"]["train"]["steps"] == 2000
    assert stage_hashes(load_pipeline_config(tmp_path / "exp2" / "config.yaml")) == h1


def test_every_config_command_takes_overrides(tmp_path):
    runs = tmp_path / "runs"
    r = cli.invoke(app, ["status", "-c", str(SMALL), "name=exp2", "--runs-root", str(runs)])
    assert r.exit_code == 0 and f"{runs / 'exp2'} (exp2)" in r.output, r.output
    for cmd in (["all"], ["data"], ["prior"], ["registration"], ["evaluate"], ["ablate"], ["status"]):
        r = cli.invoke(app, cmd + ["-c", str(SMALL), "registration.train.stepz=3", "--runs-root", str(runs)])
        assert r.exit_code == 2, (cmd, r.output)
        assert r.output.strip() == "error: command line: registration.train.stepz: unknown key (misspelled?)"
    r = cli.invoke(app, ["prior", "--run", "runs/x", "prior.train.steps=3"])
    assert r.exit_code == 2 and "overrides go with --config" in r.output
    r = cli.invoke(app, ["evaluate", "--predictions", "p.jsonl", "--out", "o", "prior.train.steps=3"])
    assert r.exit_code == 2 and "overrides belong to --config" in r.output
    assert not runs.exists()  # nothing ran
