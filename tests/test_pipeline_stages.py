"""Pipeline stages on a tiny run: resume after a kill, staleness after a config edit, ``status``,
config and shard errors, a custom category from a folder of meshes end to end, ablations, and
the pure helpers of the stage bodies."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from drpose.utils.config import ConfigError, validate_config
from pipelines import ablate
from pipelines.cli import app
from pipelines.config import PipelineConfig, load_pipeline_config
from pipelines.registry import build_registry
from pipelines.runner import STAGES, read_marker, run_stages, stage_hashes, stage_status
from pipelines.stages import evenly_spaced, model_config, select_categories, validate_pipeline
from pipelines.stages import prior as prior_stage
from pipelines.stages.deformation import completion_categories, instance_points

cli = CliRunner()
CI = Path(__file__).resolve().parents[1] / "configs" / "ci.yaml"
TINY_TRAIN = {"batch_size": 4, "checkpoint_every": 2, "log_every": 2, "num_workers": 0}


def tiny_config(categories: list[dict], steps: int = 3) -> dict:
    """ci.yaml's tiny networks on a few 320x240 frames, ``steps`` per training stage."""
    base = yaml.safe_load(CI.read_text())
    cfg = {k: base[k] for k in ("prior", "segment", "completion", "deformation", "registration")}
    for k in ("prior", "segment", "completion", "deformation", "registration"):
        cfg[k]["train"] = {**cfg[k]["train"], **TINY_TRAIN, "steps": steps}
    cfg["prior"]["train"]["steps"] = 2 * steps
    cfg["segment"]["crop"] = [48, 64]  # of the 80x60 frames at scale 0.25
    cfg["data"] = {"seed": 1, "frames": {"train": 6, "val": 3}, "frames_per_shard": 3, "categories": categories,
                   "camera": {"width": 320, "height": 240, "fx": 288.75, "fy": 288.75, "cx": 159.5, "cy": 119.5,
                              "distance": [0.45, 0.7]},
                   "scene": {"objects": [2, 3], "distractors": [0, 0]}}
    cfg["seed"] = 0
    cfg["device"] = "cpu"
    return cfg


NOCS_CATS = [{"name": "bottle", "symmetry": "y", "models": 3}, {"name": "camera", "models": 3},
             {"name": "mug", "models": 3}]


def write_config(path: Path, cfg: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny run with data and prior done: (config path, runs root, run dir)."""
    d = tmp_path_factory.mktemp("tiny")
    path = write_config(d / "tiny.yaml", tiny_config(NOCS_CATS))
    cfg = load_pipeline_config(path)
    run_stages(cfg, d / "runs" / "tiny", ["data", "prior"], registry=build_registry(progress=False))
    return path, d / "runs", d / "runs" / "tiny"


# ----------------------------------------------------------------------------- resume
class Killed(BaseException):
    """Stands in for SIGKILL: not an Exception, so nothing on the way catches it."""


def kill_at_call(monkeypatch, module, name: str, n: int):
    """Make ``module.name`` raise :class:`Killed` on its ``n``-th call; returns the original."""
    real = getattr(module, name)
    calls = {"n": 0}

    def dying(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == n:
            raise Killed
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, dying)
    return real


def test_killed_training_stage_resumes_to_the_same_result(tiny, monkeypatch):
    path, _, run = tiny
    cfg = load_pipeline_config(path)
    straight = torch.load(run / "prior" / "priors.pt", weights_only=True)["priors"]
    # mid-run, after the step-2 checkpoint, before the step-4 one
    real = kill_at_call(monkeypatch, prior_stage, "prior_loss", 4)
    with pytest.raises(Killed):
        run_stages(cfg, run, ["prior"], force=["prior"], registry=build_registry(progress=False))
    assert stage_status(run, cfg)["prior"] == "partial"
    ck = torch.load(run / "prior" / "last.pt", weights_only=True)
    assert ck["state"]["step"] == 2
    r = cli.invoke(app, ["status", "--config", str(path), "--runs-root", str(run.parent)])
    assert "prior         partial  resumes from step 2" in r.output, r.output

    monkeypatch.setattr(prior_stage, "prior_loss", real)
    assert run_stages(cfg, run, ["prior"], registry=build_registry(progress=False)) == {"prior": "ran"}
    events = [json.loads(x) for x in (run / "prior" / "log.jsonl").read_text().splitlines()]
    assert any(e["event"] == "resume" and e["step"] == 2 for e in events)
    metrics = json.loads((run / "prior" / "metrics.json").read_text())
    assert metrics["train"]["resumed_from"] == 2 and metrics["train"]["step"] == 6
    resumed = torch.load(run / "prior" / "priors.pt", weights_only=True)["priors"]
    assert torch.equal(straight, resumed)  # CPU, no workers: identical to the uninterrupted run


# ----------------------------------------------------------------------------- status / stale
def test_config_edit_makes_stages_stale_and_status_reports_it(tiny, tmp_path):
    path, root, run = tiny
    edited = tmp_path / "tiny.yaml"  # same name -> same run directory
    cfg = yaml.safe_load(path.read_text())
    cfg["prior"]["train"]["lr"] = 5e-4
    write_config(edited, cfg)
    r = cli.invoke(app, ["status", "--config", str(edited), "--runs-root", str(root)])
    assert r.exit_code == 0, r.output
    st = {ln.split()[0]: ln.split()[1] for ln in r.output.splitlines()[1:]}
    assert st == {"data": "done", "prior": "stale", "segment": "missing", "completion": "missing",
                  "deformation": "missing", "registration": "missing", "evaluate": "missing"}
    assert "inputs changed" in r.output
    # the run's own recorded config is unchanged: by it, prior is done
    r = cli.invoke(app, ["status", "tiny", "--runs-root", str(root)])
    assert r.exit_code == 0 and "prior         done" in r.output, r.output
    # a data edit makes everything downstream stale
    cfg["data"]["frames"]["train"] = 7
    write_config(edited, cfg)
    st = stage_status(run, load_pipeline_config(edited))
    assert st["data"] == "stale" and st["prior"] == "stale"
    # a stage whose dependency is not done is refused, naming it
    r = cli.invoke(app, ["deformation", "--config", str(path), "--runs-root", str(root)])
    assert r.exit_code == 2 and "needs 'completion', which is missing" in r.output, r.output


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize("name", sorted(p.stem for p in CI.parent.glob("*.yaml")))
def test_shipped_configs_validate(name):
    """Every config in configs/ loads, resolves its categories and passes the pipeline checks."""
    cfg = load_pipeline_config(CI.parent / f"{name}.yaml")
    validate_pipeline(cfg, f"configs/{name}.yaml")
    for row in ablate.study_rows(cfg):  # the study's rows are valid configs too
        validate_pipeline(row.cfg, f"configs/{name}.yaml")


def test_misspelled_keys_fail_naming_key_and_file(tmp_path):
    cfg = tiny_config(NOCS_CATS)
    cfg["prior"]["train"]["lrr"] = 0.1
    bad = write_config(tmp_path / "typo.yaml", cfg)
    r = cli.invoke(app, ["all", "--config", str(bad), "--runs-root", str(tmp_path / "runs")])
    assert r.exit_code == 2 and "typo.yaml: prior.train.lrr: unknown key" in r.output, r.output
    cfg = tiny_config(NOCS_CATS)
    cfg["deformation"]["model"]["overrides"]["hed_dims"] = [8]
    write_config(bad, cfg)
    r = cli.invoke(app, ["all", "--config", str(bad), "--runs-root", str(tmp_path / "runs")])
    assert r.exit_code == 2 and "typo.yaml: deformation.model.overrides.hed_dims: unknown key" in r.output, r.output
    cfg = tiny_config(NOCS_CATS)
    cfg["completion"]["enabled_categories"] = ["botle"]
    write_config(bad, cfg)
    r = cli.invoke(app, ["all", "--config", str(bad), "--runs-root", str(tmp_path / "runs")])
    assert r.exit_code == 2 and "completion.enabled_categories" in r.output and "botle" in r.output, r.output
    assert not (tmp_path / "runs").exists()  # nothing ran: the checks come first
    r = cli.invoke(app, ["prior"])
    assert r.exit_code == 2 and "exactly one of --config" in r.output
    r = cli.invoke(app, ["evaluate"])
    assert r.exit_code == 2 and "exactly one" in r.output


@pytest.mark.parametrize("damage", ["empty", "garbage"])
def test_damaged_shard_fails_naming_the_shard(tiny, tmp_path, damage):
    path, _, run = tiny
    copy = tmp_path / "runs" / "tiny"
    shutil.copytree(run, copy, symlinks=True)
    shard = copy / "data" / "train" / "shard-00000.h5"
    shard.write_bytes(b"" if damage == "empty" else np.random.default_rng(0).bytes(4096))
    r = cli.invoke(app, ["prior", "--config", str(path), "--runs-root", str(tmp_path / "runs"), "--force", "prior",
                         "--no-progress"])
    assert r.exit_code == 2, r.output
    assert f"{shard}: not a valid shard" in r.output, r.output


# ----------------------------------------------------------------------------- custom category
def _widget_meshes(folder: Path, n: int = 3) -> None:
    import trimesh

    folder.mkdir(parents=True)
    for i in range(n):
        body = trimesh.creation.box(extents=(0.6 + 0.1 * i, 0.3, 0.4))
        knob = trimesh.creation.cylinder(radius=0.08, height=0.3, sections=16)
        knob.apply_translation((0.0, 0.25, 0.0))
        trimesh.util.concatenate([body, knob]).export(folder / f"widget_{i}.obj")


@pytest.mark.slow
def test_custom_category_from_a_mesh_folder_end_to_end(tmp_path):
    _widget_meshes(tmp_path / "cfg" / "meshes")
    cfg = tiny_config([{"name": "widget", "source": "folder", "folder": "meshes", "scale": [0.12, 0.2],
                        "models": 3}], steps=2)
    path = write_config(tmp_path / "cfg" / "widgets.yaml", cfg)  # the folder is relative to this file
    root = tmp_path / "runs"
    r = cli.invoke(app, ["all", "--config", str(path), "--runs-root", str(root), "--no-progress"])
    assert r.exit_code == 0, r.output
    run = root / "widgets"
    assert stage_status(run, load_pipeline_config(path)) == {s: "done" for s in STAGES}
    recorded = yaml.safe_load((run / "config.yaml").read_text())
    assert recorded["data"]["categories"][0]["folder"] == str((tmp_path / "cfg" / "meshes").resolve())
    assert torch.load(run / "prior" / "priors.pt", weights_only=True)["categories"] == ["widget"]
    assert (run / "completion" / "disabled.json").exists() and not (run / "completion" / "model.pt").exists()
    assert read_marker(run / "deformation" / "DONE.json")["summary"]["completion_categories"] == []
    m = json.loads((run / "evaluate" / "metrics.json").read_text())
    assert m["categories"] == ["widget"] and set(m["per_class"]) == {"widget"}
    assert m["oracle"]["mean"]["correct"]["10deg5cm"] > 50


# ----------------------------------------------------------------------------- ablations
@pytest.mark.slow
def test_ablation_variants_share_upstream_and_write_the_table(tiny, tmp_path):
    path, _, run = tiny
    root = tmp_path / "runs"
    shutil.copytree(run, root / "tiny")  # reuse the fixture's data and prior (a copy: the base run grows)
    cfg = load_pipeline_config(path)
    res = ablate.run_ablation(cfg, root, ["no_completion", "no_scaling", "joint"], progress=False)
    out = root / "tiny-ablate"
    assert set(res["variants"]) == {"base", "no_completion", "no_scaling", "joint"}
    for v in ("no_completion", "no_scaling", "joint"):
        assert (out / v / "data").is_symlink() and (out / v / "prior").is_symlink()
        assert stage_status(out / v, ablate.variant_config(cfg, v)) == {s: "done" for s in STAGES}
    assert (out / "no_scaling" / "deformation").is_symlink()  # only registration + evaluate retrain
    assert not (out / "no_completion" / "deformation").is_symlink()
    assert not (out / "joint" / "deformation").is_symlink() and (out / "joint" / "completion").is_symlink()
    from drpose.models import load_checkpoint

    assert load_checkpoint(out / "no_scaling" / "registration" / "model.pt")["extra"]["scaling_factors"] is False
    assert load_checkpoint(out / "no_scaling" / "registration" / "model.pt")["config"]["scale_clamp"] == 0.0
    assert load_checkpoint(out / "joint" / "registration" / "model.pt")["extra"]["joint"] is True
    assert load_checkpoint(out / "no_completion" / "deformation" / "model.pt")["extra"]["completion_categories"] == []
    table = (out / "ablation.md").read_text()
    for label in ("two-stage (configured)", "w/o completion", "w/o scaling factors", "joint single-stage"):
        assert table.count(f"| {label} |") == 4, label  # change list, CD table, two pose tables
    assert "| variant | bottle | camera | mug | mean |" in table and "5°2cm" in table
    js = json.loads((out / "ablation.json").read_text())
    assert js["variants"]["joint"]["pose"]["correct"]["10deg5cm"] is not None
    assert set(js["variants"]["no_scaling"]["chamfer"]["per_class"]) == {"bottle", "camera", "mug"}


def test_joint_baseline_backpropagates_registration_into_deformation():
    from drpose.models import DeformationConfig, DeformationNet, RegistrationConfig, RegistrationNet
    from drpose.models import coarse_nocs_targets, registration_loss
    from pipelines.stages.joint import JointNet

    torch.manual_seed(0)
    net = JointNet(DeformationNet(DeformationConfig.preset("small", num_categories=1)),
                          RegistrationNet(RegistrationConfig.preset("small")))
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(2, 128, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, 0.7])
    prior = torch.rand(2, 256, 3, generator=g) - 0.5
    _, r = net(pts - pts.mean(1, keepdim=True), prior, torch.zeros(2, dtype=torch.long), pts)  # dense sources
    loss = registration_loss(r, coarse_nocs_targets(r, torch.rand(2, 128, 3, generator=g) - 0.5))["loss"]
    loss.backward()
    grads = [p.grad for p in net.deformation.parameters() if p.requires_grad]
    assert sum(float(gr.abs().sum()) for gr in grads if gr is not None) > 0  # the coupling exists


def test_docs_table_lists_every_ablation_variant():
    """docs/pipeline.md's variant table is the one in pipelines.config, row for row."""
    from pipelines.config import ABLATION_VARIANTS, ABLATIONS

    docs = (CI.parents[1] / "docs" / "pipeline.md").read_text()
    rows = [ln for ln in docs.splitlines() if ln.startswith("| `") and ln.split("`")[1] in ABLATION_VARIANTS]
    assert rows == [f"| `{v.name}` | {v.description} | {v.paper} |" for v in ABLATIONS]


def test_scaled_ablation_config_shortens_training_only():
    cfg = PipelineConfig.model_validate({"name": "x", "ablate": {"train_scale": 0.25},
                                         "registration": {"train": {"steps": 400, "val_every": 100}}})
    ref = ablate.scaled_config(cfg)
    assert ref.name == "x-base" and ref.registration.train.steps == 100 and ref.registration.train.val_every == 25
    assert ref.deformation.train.steps == cfg.deformation.train.steps // 4
    assert ref.prior == cfg.prior and ref.data == cfg.data  # shared with the base run
    assert ref.registration.train.optimizer == cfg.registration.train.optimizer
    assert ref.ablate.joint_train_config(ref.deformation.train).steps == cfg.deformation.train.steps // 4
    hb, hr = stage_hashes(cfg), stage_hashes(ref)
    assert hb["data"] == hr["data"] and hb["prior"] == hr["prior"] and hb["registration"] != hr["registration"]
    full = PipelineConfig.model_validate({"name": "x"})
    assert ablate.scaled_config(full) is full
    with pytest.raises(ConfigError, match="train_scale"):
        validate_config(PipelineConfig, {"name": "x", "ablate": {"train_scale": 0}}, "x.yaml")


def test_study_rows_place_each_row_where_the_study_runs_it(tmp_path):
    cats = [{"name": "bottle"}, {"name": "mug"}]
    cfg = PipelineConfig.model_validate({"name": "x", "data": {"categories": cats},
                                         "ablate": {"train_scale": 0.5, "variants": ["no_scaling", "joint"]}})
    rows = ablate.study_rows(cfg, tmp_path)
    assert [r.name for r in rows] == ["base", "no_scaling", "joint"]
    assert rows[0].run_dir == tmp_path / "x-ablate" / "base" and rows[0].cfg == ablate.scaled_config(cfg)
    assert rows[1].run_dir == tmp_path / "x-ablate" / "no_scaling" and rows[1].cfg.registration.scaling_factors is False
    assert rows[1].cfg.registration.train.steps == rows[0].cfg.registration.train.steps  # derived from the short base
    assert not any(r.identical for r in rows)
    full = cfg.model_copy(deep=True)
    full.ablate.train_scale = 1.0
    full.completion.enabled_categories = full.deformation.completion_categories = ["bottle", "mug"]
    rows = ablate.study_rows(full, tmp_path, ["completion_all", "joint"])
    assert rows[0].run_dir == tmp_path / "x" and rows[0].cfg is full
    assert rows[1].identical and rows[1].run_dir == tmp_path / "x"  # nothing to change: reported from the base
    assert not rows[2].identical  # the joint row always trains
    with pytest.raises(ValueError, match="unknown ablation variant 'no_prior'"):
        ablate.study_rows(full, tmp_path, ["no_prior"])


def _ablate_tiny(tiny, tmp_path, variants, **ablate_keys):
    """The ablation of the tiny run (a copy of it) with ``ablate_keys`` set: (config, result, study folder)."""
    path, _, run = tiny
    root = tmp_path / "runs"
    shutil.copytree(run, root / "tiny")
    cfg = load_pipeline_config(path)
    for k, v in ablate_keys.items():
        setattr(cfg.ablate, k, v)
    return cfg, ablate.run_ablation(cfg, root, variants, progress=False), root / "tiny-ablate"


@pytest.mark.slow
def test_scaled_ablation_retrains_the_base_on_the_short_schedule(tiny, tmp_path):
    # ablate.masks gt on a run scored with its own masks: no row trains or runs a segmenter
    cfg, res, out = _ablate_tiny(tiny, tmp_path, ["no_scaling"], train_scale=0.5, masks="gt")
    assert res["train_scale"] == 0.5 and set(res["variants"]) == {"base", "no_scaling"}
    assert (out / "base" / "data").is_symlink() and (out / "base" / "prior").is_symlink()
    assert not (out / "base" / "registration").is_symlink()
    assert (out / "no_scaling" / "deformation").resolve() == (out / "base" / "deformation").resolve()
    ref = ablate.masked_config(ablate.scaled_config(cfg), "gt")
    assert stage_status(out / "base", ref) == {s: "missing" if s == "segment" else "done" for s in STAGES}
    assert not (tmp_path / "runs" / "tiny" / "segment").exists() and not (out / "base" / "segment").exists()
    assert res["masks"] == "gt" and all(r["masks"] == "gt" for v in res["variants"].values() for r in v["runs"])
    for row in ("base", "no_scaling"):
        assert json.loads((out / row / "evaluate" / "metrics.json").read_text())["estimator"]["masks"] == "gt"
    table = (out / "ablation.md").read_text()
    assert "steps x 0.5" in table and "0.5 of the configured steps" in table
    assert "Pose scored with ground-truth masks in every row" in table
    # bench_pipeline's stale rows: a GT-mask row does not go stale when only the segmenter changes
    from benchmarks.bench_pipeline import stale_ablation_rows

    cfg.ablate.variants = ["no_scaling"]
    assert stale_ablation_rows(cfg, tmp_path / "runs") == {}
    cfg.segment.classifier.truncate = 0.3
    assert stale_ablation_rows(cfg, tmp_path / "runs") == {}
    other = cfg.seed + 1
    cfg.ablate.seeds = [cfg.seed, other]  # a seed the study has not run
    assert stale_ablation_rows(cfg, tmp_path / "runs") == {f"base (seed {other})": "missing",
                                                           f"no_scaling (seed {other})": "missing"}
    cfg.ablate.seeds = []
    cfg.registration.train.steps *= 4  # (x 0.5 in the study: one step more may round away)
    assert stale_ablation_rows(cfg, tmp_path / "runs") == {"base": "stale", "no_scaling": "stale"}


def test_study_seeds_rows_and_claims(tmp_path):
    cfg = PipelineConfig.model_validate({"name": "x", "seed": 3, "ablate": {"seeds": [1, 3], "variants": ["joint"]}})
    assert ablate.study_seeds(cfg) == [3, 1]  # the run's own seed first
    rows = ablate.study_rows(cfg, tmp_path, seed=1)
    assert [r.run_dir for r in rows] == [tmp_path / "x-ablate" / "seed1" / "base", tmp_path / "x-ablate" / "seed1" / "joint"]
    assert rows[0].cfg.seed == 1 and rows[1].cfg.seed == 1 and rows[0].cfg.name == "x-seed1"
    hb, h1 = stage_hashes(cfg), stage_hashes(rows[0].cfg)
    assert hb["data"] == h1["data"] and hb["prior"] != h1["prior"]  # same data, retrained networks
    assert ablate.study_rows(cfg, tmp_path, seed=3)[0].run_dir == tmp_path / "x"
    assert "segment" in ablate.study_stages(cfg)  # detected masks (the default): rows train their segmenter
    # ablate.masks: every row but the run itself is scored with those masks
    cfg.ablate.masks = "gt"
    rows = ablate.study_rows(cfg, tmp_path, seed=1)
    assert [r.cfg.evaluate.masks for r in rows] == ["gt", "gt"] and "segment" not in ablate.study_stages(rows[0].cfg)
    own = ablate.study_rows(cfg, tmp_path)
    assert own[0].cfg is cfg and own[0].cfg.evaluate.masks == "predicted" and own[1].cfg.evaluate.masks == "gt"
    cfg.ablate.masks, cfg.evaluate.masks = "predicted", "gt"
    with pytest.raises(ValueError, match="ablate.masks: predicted: with ablate.train_scale 1 the base row is the run"):
        ablate.study_rows(cfg, tmp_path)  # the run was not scored with its own masks
    assert ablate.study_rows(cfg, tmp_path, seed=1)[0].cfg.evaluate.masks == "predicted"
    cfg.ablate.masks = None
    assert "segment" not in ablate.study_stages(cfg)
    # a run scored with its own masks gives its GT-mask pass's figures to a GT-mask study
    ev = tmp_path / "run" / "evaluate"
    (ev / "gt_masks").mkdir(parents=True)
    (ev / "metrics.json").write_text(json.dumps({"mean": {"legacy": {"10deg5cm": 30.0}},
                                                 "estimator": {"masks": "predicted"}, "chamfer": {"mean": 1.0}}))
    (ev / "gt_masks" / "metrics.json").write_text(json.dumps({"mean": {"legacy": {"10deg5cm": 50.0}}}))
    got = ablate.collect_results(tmp_path / "run", "gt")
    assert got["pose"]["legacy"]["10deg5cm"] == 50.0 and got["masks"] == "gt" and got["chamfer"]["mean"] == 1.0
    got = ablate.collect_results(tmp_path / "run")
    assert got["pose"]["legacy"]["10deg5cm"] == 30.0 and got["masks"] == "predicted"
    with pytest.raises(ConfigError, match="seeds"):
        validate_config(PipelineConfig, {"name": "x", "ablate": {"seeds": [1, 1]}}, "x.yaml")

    def run(cd, ten):
        return {"chamfer": {"mean": cd, "per_class": {"mug": cd}},
                "pose": {"legacy": {k: ten for k in ablate.POSE_KEYS}}, "seconds": {}}

    base = ablate.aggregate_runs([run(1.0, 40.0), run(1.2, 44.0)])
    assert base["pose"]["legacy"]["10deg5cm"] == 42.0 and base["pose_spread"]["legacy"]["10deg5cm"] == 4.0
    assert base["chamfer"]["per_class"]["mug"] == pytest.approx(1.1) and base["chamfer_spread"] == pytest.approx(0.2)
    near = ablate.aggregate_runs([run(1.0, 38.0), run(1.0, 39.0)])
    far = ablate.aggregate_runs([run(1.0, 30.0), run(1.0, 31.0)])
    claims = {c["variant"]: c for c in ablate.paper_claims({"base": base, "no_scaling": near, "joint": far})}
    assert set(claims) == {"no_scaling", "joint"}
    assert claims["no_scaling"]["difference"] == 3.5 and claims["no_scaling"]["spread"] == 4.0
    assert claims["no_scaling"]["exceeds_spread"] is False and claims["joint"]["exceeds_spread"] is True
    one = ablate.paper_claims({"base": ablate.aggregate_runs([run(1.0, 40.0)]),
                               "joint": ablate.aggregate_runs([run(1.0, 30.0)])})
    assert one[0]["difference"] == 10.0 and one[0]["spread"] is None and one[0]["exceeds_spread"] is None


@pytest.mark.slow
def test_ablation_with_two_seeds_reports_mean_spread_and_claims(tiny, tmp_path):
    cfg, res, out = _ablate_tiny(tiny, tmp_path, ["no_scaling"], seeds=[0, 1])
    assert res["seeds"] == [0, 1]
    seeded = ablate.seeded_config(cfg, 1)
    assert (out / "seed1" / "base" / "data").is_symlink() and not (out / "seed1" / "base" / "prior").is_symlink()
    assert (out / "seed1" / "no_scaling" / "deformation").resolve() == (out / "seed1" / "base" / "deformation").resolve()
    assert stage_status(out / "seed1" / "base", seeded)["evaluate"] == "done"
    base = res["variants"]["base"]
    assert [r["seed"] for r in base["runs"]] == [0, 1]
    vals = [r["pose"]["legacy"]["3D50"] for r in base["runs"]]
    assert base["pose"]["legacy"]["3D50"] == pytest.approx(np.mean(vals))
    assert base["pose_spread"]["legacy"]["3D50"] == pytest.approx(max(vals) - min(vals))
    assert [c["variant"] for c in res["claims"]] == ["no_scaling"] and res["claims"][0]["spread"] is not None
    table = (out / "ablation.md").read_text()
    assert "seeds 0, 1" in table and "## The paper's claims" in table and "**scaling factors help**" in table
    assert json.loads((out / "ablation.json").read_text())["claims"] == res["claims"]


# ----------------------------------------------------------------------------- helpers
def test_category_selection_and_model_config_rules():
    cfg = PipelineConfig.model_validate({"name": "x", "data": {"categories": [{"name": "mug"}, {"name": "bowl"}]}})
    # built-in names the run lacks are dropped (the defaults), other unknown names are errors
    assert select_categories(cfg.completion.enabled_categories, ["mug", "bowl"], "k") == ["bowl"]
    with pytest.raises(ConfigError, match="k: categories \\['cup'\\]"):
        select_categories(["mug", "cup"], ["mug", "bowl"], "k")
    assert completion_categories(cfg, ["bowl"]) == ["bowl"]
    cfg.deformation.completion_categories = ["mug"]
    with pytest.raises(ConfigError, match="not completed by the completion net"):
        completion_categories(cfg, ["bowl"])
    from drpose.models import DeformationConfig

    c = model_config(DeformationConfig, cfg.deformation.model, "deformation.model", {"num_categories": 2})
    assert c.num_categories == 2 and c.global_dims == (64, 256)  # small preset
    cfg.deformation.model.overrides = {"num_categories": 6}
    with pytest.raises(ConfigError, match="deformation.model.overrides.num_categories"):
        model_config(DeformationConfig, cfg.deformation.model, "deformation.model", {"num_categories": 2})
    cfg.deformation.model.preset = "huge"
    with pytest.raises(ConfigError, match="deformation.model.preset: unknown preset 'huge'"):
        model_config(DeformationConfig, cfg.deformation.model, "deformation.model")
    assert evenly_spaced(3, 5) == [0, 1, 2] and evenly_spaced(10, 3) == [0, 4, 9]


def test_partial_train_section_keeps_the_stage_recipe():
    cfg = PipelineConfig.model_validate({"name": "x", "registration": {"train": {"steps": 7}}})
    t = cfg.registration.train
    assert t.steps == 7 and t.optimizer == "sgd" and t.momentum == 0.93 and t.schedule.kind == "lambda"
    validate_pipeline(cfg)
    assert cfg.ablate.joint_train_config(cfg.deformation.train).optimizer == "adam"


def test_instance_points_completes_only_the_completion_categories():
    class Fake(torch.nn.Module):  # "completion": 5 predicted points at the centre, then the input copy
        def forward(self, p):
            from drpose.models import CompletionOutput

            pred = torch.zeros(p.shape[0], 5, 3)
            return CompletionOutput(pred[:, :1], pred, torch.cat([pred, p], 1))

    pts = torch.rand(3, 4, 3)
    center, scale = pts.mean(1), torch.full((3,), 2.0)
    cat = torch.tensor([0, 1, 0])
    out = instance_points(pts, cat, center, scale, Fake(), torch.tensor([1]))
    assert out.shape == (3, 9, 3)
    assert torch.allclose(out[1, :5], center[1].expand(5, 3)) and torch.allclose(out[1, 5:], pts[1], atol=1e-6)
    assert torch.equal(out[0], pts[0][torch.arange(9) % 4])  # raw points, wrap-padded
    assert instance_points(pts, torch.tensor([0, 0, 0]), center, scale, Fake(), torch.tensor([1])) is pts


def test_cached_targets_are_computed_once_per_sample_from_unaugmented_points(tiny):
    from drpose.data import InstanceDataset, collate_instances
    from pipelines.stages.registration import CachedTargets

    _, _, run = tiny
    opts = dict(categories=["bottle", "camera", "mug"], n_points=64, n_model_points=16, max_source_points=128)
    plain = InstanceDataset([run / "data" / "train"], augment=False, **opts)
    augmented = InstanceDataset([run / "data" / "train"], augment=True, **opts)
    augmented.set_epoch(3)  # later epoch: other resampling and jitter than the cache's source

    class Upstream(torch.nn.Module):  # stands in for completion + deformation: a function of the points
        calls = 0

        def forward(self, batch):
            Upstream.calls += len(batch["sample"])
            return batch["points"][:, :8] * 2.0

    cached = CachedTargets(Upstream(), plain, batch_size=2)
    idx = [2, 0, 3]
    first = cached(collate_instances([augmented[i] for i in idx]))
    expect = Upstream()(collate_instances([plain[i] for i in idx]))
    assert torch.equal(first, expect) and Upstream.calls == 6  # 3 computed (+3 for `expect`)
    again = cached(collate_instances([augmented[i] for i in (3, 2, 1)]))
    assert Upstream.calls == 7  # only sample 1 was new
    assert torch.equal(again[0], first[2]) and torch.equal(again[1], first[0])
    assert not torch.equal(collate_instances([augmented[0]])["points"][:, :8] * 2.0, first[1:2])


def test_cached_targets_keep_each_targets_pyramid(tiny):
    from drpose.data import InstanceDataset, collate_instances
    from drpose.models import RegistrationConfig
    from drpose.models.registration import target_pyramid
    from pipelines.stages.registration import CachedTargets

    _, _, run = tiny
    opts = dict(categories=["bottle", "camera", "mug"], n_points=64, n_model_points=16, max_source_points=128)
    plain = InstanceDataset([run / "data" / "train"], augment=False, **opts)

    class Upstream(torch.nn.Module):
        def forward(self, batch):
            return batch["points"][:, :40] / batch["points"][:, :40].abs().amax()

    net = RegistrationConfig.preset("small")
    cached = CachedTargets(Upstream(), plain, batch_size=2, network=net)
    batch = collate_instances([plain[i] for i in (2, 0, 3)])
    targets, pyr = cached.lookup(batch)
    whole = target_pyramid(targets, net)
    for name in ("points", "lengths", "clouds", "neighbors", "pools"):
        for x, y in zip(getattr(pyr, name), getattr(whole, name)):
            assert x.dtype == y.dtype and torch.equal(x, y), name
    assert sorted(cached.pyramids) == [0, 2, 3]
    assert CachedTargets(Upstream(), plain, batch_size=2).lookup(batch)[1] is None  # without a network: none


def test_registration_stage_trains_with_cached_targets(tiny, tmp_path):
    path, _, run = tiny
    root = tmp_path / "runs"
    shutil.copytree(run, root / "tiny")
    raw = yaml.safe_load(path.read_text())
    raw["registration"]["cache_targets"] = True
    cfg = load_pipeline_config(write_config(tmp_path / "cached.yaml", raw))
    done = run_stages(cfg, root / "tiny", ["completion", "deformation", "registration"],
                      registry=build_registry(progress=False))
    assert done["registration"] == "ran"
    metrics = json.loads((root / "tiny" / "registration" / "metrics.json").read_text())
    assert metrics["train"]["step"] == 3 and np.isfinite(metrics["val"]["nocs_error"])


def test_variant_configs_change_one_thing():
    cfg = PipelineConfig.model_validate({"name": "x"})
    assert ablate.variant_config(cfg, "no_completion").deformation.completion_categories == []
    assert ablate.variant_config(cfg, "no_scaling").registration.scaling_factors is False
    allc = ablate.variant_config(cfg, "completion_all")
    assert allc.completion.enabled_categories == cfg.data.category_names() == allc.deformation.completion_categories
    j = ablate.variant_config(cfg, "joint")
    assert j.name == "x-joint" and j.deformation == cfg.deformation  # joint_train empty: the deformation recipe
    cfg.ablate.joint_train = {"steps": 33, "lr": 1e-3}
    j2 = ablate.variant_config(cfg, "joint")
    assert (j2.deformation.train.steps, j2.deformation.train.lr) == (33, 1e-3)
    assert j2.deformation.train == cfg.ablate.joint_train_config(cfg.deformation.train)
    assert stage_hashes(j2)["deformation"] != stage_hashes(j)["deformation"]  # editing joint_train re-runs the row
    with pytest.raises(ValueError, match="unknown ablation variant"):
        ablate.variant_config(cfg, "nope")


# ----------------------------------------------------------------------------- pre-rendered data
def test_data_rendered_with_drpose_data_is_adopted(tmp_path):
    from datagen.cli import app as data_app

    path = write_config(tmp_path / "pre.yaml", tiny_config(NOCS_CATS))
    cfg = load_pipeline_config(path)
    run = tmp_path / "runs" / cfg.name
    res = CliRunner().invoke(data_app, ["render", "--config", str(path), "--out", str(run / "data" / "train"),
                                        "--split", "train", "--quiet"])
    assert res.exit_code == 0, res.output
    before = {p.name: p.stat().st_mtime_ns for p in (run / "data" / "train").glob("shard-*.h5")}
    assert stage_status(run, cfg)["data"] == "partial"
    run_stages(cfg, run, ["data"], registry=build_registry(progress=False))
    summary = read_marker(run / "data" / "DONE.json")["summary"]
    assert summary["train"]["shards_resumed"] == len(before) == 2 and summary["train"]["shards_written"] == 0
    assert summary["val"]["shards_written"] == 1  # the missing split is rendered
    assert {p.name: p.stat().st_mtime_ns for p in (run / "data" / "train").glob("shard-*.h5")} == before
    assert not (run / "data.prev").exists()
