"""pipelines.runner (skip / stale / force / partial / status) with dummy stages, and the config."""
from __future__ import annotations

import json
import os

import pytest
import torch

from drpose.utils.config import ConfigError
from pipelines.config import PipelineConfig, ScheduleConfig, hash_record, load_pipeline_config, lr_factor
from pipelines.runner import (
    DEPENDENCIES,
    STAGES,
    RunnerError,
    read_marker,
    run_stages,
    stage_dependencies,
    stage_hashes,
    stage_lock,
    stage_status,
    upstream_of,
)


class Recorder:
    """Dummy stage bodies: record calls and contexts, write an output file."""

    def __init__(self, fail: set[str] | None = None, checkpoint: set[str] | None = None):
        self.calls: list[str] = []
        self.ctx: dict = {}
        self.fail = fail or set()
        self.checkpoint = checkpoint or set()

    def registry(self):
        return {s: (lambda ctx, s=s: self.body(s, ctx)) for s in STAGES}

    def body(self, stage, ctx):
        self.calls.append(stage)
        self.ctx[stage] = ctx
        assert ctx.stage == stage and ctx.stage_dir.is_dir()
        if stage in self.checkpoint:
            (ctx.stage_dir / "last.pt").write_bytes(b"ckpt")
        if stage in self.fail:
            raise RuntimeError(f"{stage} exploded")
        (ctx.stage_dir / "out.txt").write_text(stage)
        ctx.log("work", value=1.5)
        return {"stage": stage, "metric": torch.tensor(0.25)}


def config(**over) -> PipelineConfig:
    base = {"name": "unit", "seed": 1, "device": "cpu"}
    base.update(over)
    return PipelineConfig.model_validate(base)


def test_first_run_then_everything_skipped(tmp_path):
    cfg, rec = config(), Recorder()
    run_dir = tmp_path / "runs" / "unit"
    assert set(stage_status(run_dir, cfg).values()) == {"missing"}
    res = run_stages(cfg, run_dir, STAGES, registry=rec.registry())
    assert res == {s: "ran" for s in STAGES} and rec.calls == STAGES
    assert stage_status(run_dir, cfg) == {s: "done" for s in STAGES}
    hashes = stage_hashes(cfg)
    for s in STAGES:
        m = read_marker(run_dir / s / "DONE.json")
        assert m["hash"] == hashes[s] and m["summary"] == {"stage": s, "metric": 0.25} and m["seconds"] >= 0
        assert set(m["upstream"]) == set(DEPENDENCIES[s])
        events = [json.loads(x)["event"] for x in (run_dir / s / "log.jsonl").read_text().splitlines()]
        assert events == ["start", "work", "done"]
    # the resolved config round-trips through the loader
    again = load_pipeline_config(run_dir / "config.yaml")
    assert again == cfg
    # context: transitive upstream folders, device
    ctx = rec.ctx["evaluate"]
    assert set(ctx.inputs) == {"data", "prior", "segment", "completion", "deformation", "registration"}
    assert ctx.inputs["prior"] == run_dir / "prior" and ctx.device == torch.device("cpu")
    assert ctx.section == cfg.evaluate and not ctx.resume

    rec2 = Recorder()
    assert run_stages(cfg, run_dir, STAGES, registry=rec2.registry()) == {s: "skipped" for s in STAGES}
    assert rec2.calls == []


def test_a_stage_being_run_elsewhere_is_refused_by_name(tmp_path):
    cfg, rec = config(), Recorder()
    run_dir = tmp_path / "unit"
    run_stages(cfg, run_dir, ["data"], registry=rec.registry())
    with stage_lock(run_dir, "prior"):  # as another process would hold it (flock: per open file)
        holder = (run_dir / ".prior.lock").read_text()
        assert f"pid {os.getpid()}" in holder
        with pytest.raises(RunnerError, match=r"\.prior\.lock: stage 'prior' is being run by pid \d+"):
            run_stages(cfg, run_dir, ["prior"], registry=rec.registry())
        assert stage_status(run_dir, cfg)["prior"] == "missing" and "prior" not in rec.calls
        # an independent stage runs beside it
        assert run_stages(cfg, run_dir, ["segment"], registry=rec.registry()) == {"segment": "ran"}
    assert (run_dir / ".prior.lock").read_text() == ""  # released, and names nobody
    assert run_stages(cfg, run_dir, ["prior"], registry=rec.registry()) == {"prior": "ran"}
    with stage_lock(run_dir, "prior"):  # a done stage is skipped without the lock
        assert run_stages(cfg, run_dir, ["prior"], registry=rec.registry()) == {"prior": "skipped"}
        with pytest.raises(RunnerError, match="being run"):  # but not re-run beside its holder
            run_stages(cfg, run_dir, ["prior"], registry=rec.registry(), force=["prior"])


def test_upstream_change_makes_downstream_stale(tmp_path):
    cfg, rec = config(), Recorder()
    run_stages(cfg, tmp_path, STAGES, registry=rec.registry())
    changed = config(prior={"train": {"lr": 3e-4}})
    st = stage_status(tmp_path, changed)
    assert st == {"data": "done", "prior": "stale", "segment": "done", "completion": "done", "deformation": "stale",
                  "registration": "stale", "evaluate": "stale"}
    rec2 = Recorder()
    res = run_stages(changed, tmp_path, STAGES, registry=rec2.registry())
    assert rec2.calls == ["prior", "deformation", "registration", "evaluate"]
    assert res["data"] == res["segment"] == res["completion"] == "skipped"
    assert (tmp_path / "prior.prev" / "out.txt").exists()  # the old output is kept, one generation
    assert stage_status(tmp_path, changed) == {s: "done" for s in STAGES}
    # seed affects training stages, not data; device affects nothing
    assert stage_status(tmp_path, changed.model_copy(update={"device": "auto"})) == {s: "done" for s in STAGES}
    st = stage_status(tmp_path, config(prior={"train": {"lr": 3e-4}}, seed=2))
    assert st["data"] == "done" and all(st[s] == "stale" for s in STAGES[1:])


def test_operational_edits_leave_stages_done(tmp_path):
    """log_every / checkpoint_every / num_workers / segment.cache_mb / segment.classifier.cache_mb
    change no weight: the result hash keeps the stages done; val_every does change one (best.pt)."""
    cfg, rec = config(), Recorder()
    run_stages(cfg, tmp_path, STAGES, registry=rec.registry())
    ops = config(prior={"train": {"log_every": 7, "checkpoint_every": 3, "num_workers": 0}},
                 registration={"train": {"log_every": 9}}, segment={"cache_mb": 512, "classifier": {"cache_mb": 64}})
    assert stage_hashes(ops) != stage_hashes(cfg)  # the input hash still records them
    assert stage_hashes(ops, result=True) == stage_hashes(cfg, result=True)
    assert stage_status(tmp_path, ops) == {s: "done" for s in STAGES}
    rec2 = Recorder()
    assert run_stages(ops, tmp_path, STAGES, registry=rec2.registry()) == {s: "skipped" for s in STAGES}
    assert rec2.calls == []
    m = read_marker(tmp_path / "prior" / "DONE.json")
    assert m["result_hash"] == stage_hashes(cfg, result=True)["prior"] and m["hash"] == stage_hashes(cfg)["prior"]
    st = stage_status(tmp_path, config(prior={"train": {"val_every": 5}}))
    assert st["prior"] == st["deformation"] == "stale" and st["segment"] == "done"


def test_an_option_added_later_leaves_old_runs_done_at_its_earlier_value():
    """segment.distractors came after runs existed: at 'background' it is not hashed, so those
    runs' hashes are unchanged; 'other' is a new input."""
    cfg = config()
    assert "distractors" not in hash_record(cfg.segment)
    assert "distractors" not in hash_record(cfg.segment, result=True)
    other = config(segment={"distractors": "other", "classifier": {"background": True}})
    assert hash_record(other.segment)["distractors"] == "other"
    assert stage_hashes(other)["segment"] != stage_hashes(config(segment={"classifier": {"background": True}}))["segment"]
    # segment.cache_mb too (at 0)
    assert "cache_mb" not in hash_record(cfg.segment) and hash_record(config(segment={"cache_mb": 8}).segment)["cache_mb"] == 8


def test_markers_without_result_hash_match_on_the_input_hash_only(tmp_path):
    """A run written before result hashes: done as it is, stale after an operational edit."""
    cfg = config()
    run_stages(cfg, tmp_path, STAGES, registry=Recorder().registry())
    for s in STAGES:
        for name in ("DONE.json", "STARTED.json"):
            m = read_marker(tmp_path / s / name)
            del m["result_hash"]
            (tmp_path / s / name).write_text(json.dumps(m))
    assert stage_status(tmp_path, cfg) == {s: "done" for s in STAGES}
    st = stage_status(tmp_path, config(prior={"train": {"log_every": 7}}))
    assert st["prior"] == "stale" and st["segment"] == "done"


def test_partial_stage_resumes_after_an_operational_edit(tmp_path):
    cfg = config()
    with pytest.raises(RuntimeError):
        run_stages(cfg, tmp_path, ["data", "prior"], registry=Recorder(fail={"prior"}, checkpoint={"prior"}).registry())
    ops = config(prior={"train": {"checkpoint_every": 10}})
    assert stage_status(tmp_path, ops)["prior"] == "partial"
    rec = Recorder()
    run_stages(ops, tmp_path, ["data", "prior"], registry=rec.registry())
    assert rec.calls == ["prior"] and rec.ctx["prior"].resume
    assert read_marker(tmp_path / "prior" / "DONE.json")["hash"] == stage_hashes(ops)["prior"]


def test_force_reruns_stage_and_its_dependants(tmp_path):
    cfg = config()
    run_stages(cfg, tmp_path, STAGES, registry=Recorder().registry())
    rec = Recorder()
    res = run_stages(cfg, tmp_path, STAGES, force={"completion"}, registry=rec.registry())
    # same config, but a re-run upstream result invalidates what was built on it
    assert rec.calls == ["completion", "deformation", "registration", "evaluate"]
    assert res["prior"] == "skipped"
    rec = Recorder()
    run_stages(cfg, tmp_path, ["prior"], force={"prior"}, registry=rec.registry())
    assert rec.calls == ["prior"]
    st = stage_status(tmp_path, cfg)
    assert st["prior"] == "done" and st["deformation"] == st["registration"] == st["evaluate"] == "stale"


def test_failed_stage_is_partial_and_resumes(tmp_path):
    cfg = config()
    rec = Recorder(fail={"prior"}, checkpoint={"prior"})
    with pytest.raises(RuntimeError, match="prior exploded"):
        run_stages(cfg, tmp_path, STAGES, registry=rec.registry())
    assert rec.calls == ["data", "prior"]
    assert not (tmp_path / "prior" / "DONE.json").exists()
    st = stage_status(tmp_path, cfg)
    assert st["data"] == "done" and st["prior"] == "partial" and st["deformation"] == "missing"
    log = [json.loads(x) for x in (tmp_path / "prior" / "log.jsonl").read_text().splitlines()]
    assert log[-1]["event"] == "failed" and "exploded" in log[-1]["error"]

    rec = Recorder()
    run_stages(cfg, tmp_path, STAGES, registry=rec.registry())
    assert rec.calls == STAGES[1:]
    assert rec.ctx["prior"].resume and (tmp_path / "prior" / "last.pt").exists()  # kept for resuming
    assert not rec.ctx["completion"].resume


def test_partial_with_changed_config_starts_fresh(tmp_path):
    cfg = config()
    with pytest.raises(RuntimeError):
        run_stages(cfg, tmp_path, ["data", "prior"], registry=Recorder(fail={"prior"}, checkpoint={"prior"}).registry())
    changed = config(prior={"points": 512})
    assert stage_status(tmp_path, changed)["prior"] == "stale"
    rec = Recorder()
    run_stages(changed, tmp_path, ["data", "prior"], registry=rec.registry())
    assert rec.calls == ["prior"] and not rec.ctx["prior"].resume
    assert not (tmp_path / "prior" / "last.pt").exists() and (tmp_path / "prior.prev" / "last.pt").exists()


def test_errors(tmp_path):
    cfg = config()
    with pytest.raises(RunnerError, match="stage 'deformation' needs 'data', which is missing"):
        run_stages(cfg, tmp_path, ["deformation"], registry=Recorder().registry())
    with pytest.raises(RunnerError, match="unknown stage 'trian'"):
        run_stages(cfg, tmp_path, ["trian"], registry=Recorder().registry())
    with pytest.raises(RunnerError, match="not among the stages being run"):
        run_stages(cfg, tmp_path, ["data"], force={"prior"}, registry=Recorder().registry())
    rec = Recorder()
    with pytest.raises(RunnerError, match=r"no implementation registered for stage\(s\) \['evaluate'\]"):
        run_stages(cfg, tmp_path, STAGES, registry={k: v for k, v in rec.registry().items() if k != "evaluate"})
    assert rec.calls == []  # nothing ran before the check
    bad = {s: (lambda ctx: 42) for s in STAGES}
    with pytest.raises(RunnerError, match="returned int"):
        run_stages(cfg, tmp_path, ["data"], registry=bad)
    assert stage_status(tmp_path, cfg)["data"] != "done"


def test_evaluate_needs_segment_only_with_predicted_masks(tmp_path):
    """evaluate.masks gt (or a folder) runs, hashes and stays done without the segment stage;
    with predicted masks it refuses to run before segment and goes stale when segment re-runs."""
    gt, predicted = config(evaluate={"masks": "gt"}), config()
    assert "segment" not in stage_dependencies("evaluate", gt) and "segment" not in upstream_of("evaluate", gt)
    assert stage_dependencies("evaluate", predicted) == DEPENDENCIES["evaluate"]
    assert stage_dependencies("evaluate") == DEPENDENCIES["evaluate"]
    # a segment section edit changes the evaluate hash only where evaluate reads the segmenter
    seg = {"segment": {"score_threshold": 0.3}}
    assert stage_hashes(config(evaluate={"masks": "gt"}, **seg))["evaluate"] == stage_hashes(gt)["evaluate"]
    assert stage_hashes(config(**seg))["evaluate"] != stage_hashes(predicted)["evaluate"]

    run_dir = tmp_path / "gt"
    no_segment = [s for s in STAGES if s != "segment"]
    rec = Recorder()
    assert run_stages(gt, run_dir, no_segment, registry=rec.registry()) == {s: "ran" for s in no_segment}
    assert "segment" not in rec.ctx["evaluate"].inputs
    status = stage_status(run_dir, gt)
    assert status["evaluate"] == "done" and status["segment"] == "missing"
    assert set(read_marker(run_dir / "evaluate" / "DONE.json")["upstream"]) == set(DEPENDENCIES["evaluate"]) - {"segment"}
    # training the segmenter afterwards leaves the GT-mask evaluation done
    run_stages(gt, run_dir, ["segment"], registry=Recorder().registry())
    assert stage_status(run_dir, gt)["evaluate"] == "done"
    # the same folder under masks: predicted: evaluate's inputs changed, so it is stale
    assert stage_status(run_dir, predicted)["evaluate"] == "stale"

    run_dir = tmp_path / "predicted"
    with pytest.raises(RunnerError, match="stage 'evaluate' needs 'segment', which is missing"):
        run_stages(predicted, run_dir, no_segment, registry=Recorder().registry())


def test_dependency_graph():
    assert upstream_of("evaluate") == ["data", "prior", "segment", "completion", "deformation", "registration"]
    assert upstream_of("completion") == ["data"] and upstream_of("segment") == ["data"]
    for s, deps in DEPENDENCIES.items():
        assert all(STAGES.index(d) < STAGES.index(s) for d in deps)


# ---------------------------------------------------------------------------- config
def test_config_file_errors_and_defaults(tmp_path):
    p = tmp_path / "exp1.yaml"
    p.write_text("seed: 3\nprior:\n  train:\n    lrr: 0.1\n")
    with pytest.raises(ConfigError, match=r"exp1.yaml: prior.train.lrr: unknown key"):
        load_pipeline_config(p)
    p.write_text("seed: 3\ndeformation: {train: {steps: 10, schedule: {kind: step, milestones: [0.5], factors: []}}}\n")
    with pytest.raises(ConfigError, match=r"exp1.yaml: deformation.train.schedule"):
        load_pipeline_config(p)
    p.write_text("seed: 3\ndata: {frames: {train: 4}}\nregistration: {scaling_factors: false}\n")
    cfg = load_pipeline_config(p)
    assert cfg.name == "exp1" and cfg.data.frames == {"train": 4} and not cfg.registration.scaling_factors
    # reference optimisers (docs/pipeline.md)
    assert cfg.deformation.train.optimizer == "adam" and cfg.deformation.train.batch_size == 24
    assert cfg.completion.train.optimizer == "adamw" and cfg.completion.train.lr == 5e-4
    assert cfg.registration.train.optimizer == "sgd" and cfg.registration.train.momentum == 0.93
    assert cfg.deformation.completion_categories == ["bottle", "bowl", "camera", "can"]
    assert cfg.evaluate.masks == "predicted"
    assert cfg.segment.distractors == "background"
    # distractors as proposals need a classifier that can call them background
    p.write_text("seed: 3\nsegment: {distractors: other}\n")
    with pytest.raises(ConfigError, match=r"exp1.yaml: segment.*classifier.background: true"):
        load_pipeline_config(p)
    p.write_text("seed: 3\nsegment: {distractors: other, classifier: {background: true}}\n")
    assert load_pipeline_config(p).segment.distractors == "other"
    p.write_text("seed: 3\nsegment: {distractors: other, classifier: {enabled: false}}\n")
    assert load_pipeline_config(p).segment.classifier.enabled is False


def test_lr_factor_kinds():
    step = ScheduleConfig(kind="step", milestones=[0.0, 1 / 3, 2 / 3], factors=[1.0, 0.6, 0.3])
    assert [lr_factor(k, step, 90) for k in (0, 29, 30, 59, 60, 89)] == [1.0, 1.0, 0.6, 0.6, 0.3, 0.3]
    lam = ScheduleConfig(kind="lambda", gamma=0.5, every=0.1, min_factor=0.2)
    assert [lr_factor(k, lam, 100) for k in (0, 9, 10, 25, 99)] == [1.0, 1.0, 0.5, 0.25, 0.2]
    exp = ScheduleConfig(kind="exp", gamma=0.5, every=0.5)
    assert lr_factor(25, exp, 100) == pytest.approx(0.5**0.5)
    assert lr_factor(7, ScheduleConfig(), 10) == 1.0


def _prerender(run, cfg, split="train", **change):
    d = run / "data" / split
    d.mkdir(parents=True)
    (d / "shard-00000.h5").write_bytes(b"x")
    rec = cfg.data.model_dump(mode="json")
    rec.update(change)
    (d / "dataset.json").write_text(json.dumps({"split": split, "config": rec}))


def test_prerendered_data_with_the_same_config_is_adopted(tmp_path):
    cfg, rec = config(), Recorder()
    _prerender(tmp_path / "run", cfg)
    assert stage_status(tmp_path / "run", cfg)["data"] == "partial"
    run_stages(cfg, tmp_path / "run", ["data"], registry=rec.registry())
    assert rec.ctx["data"].resume and not (tmp_path / "run" / "data.prev").exists()
    assert (tmp_path / "run" / "data" / "train" / "shard-00000.h5").exists()
    # another config's rendering is not adopted: it is set aside and rendered anew
    other, rec2 = config(), Recorder()
    _prerender(tmp_path / "b", other, seed=99)
    assert stage_status(tmp_path / "b", other)["data"] == "stale"
    run_stages(other, tmp_path / "b", ["data"], registry=rec2.registry())
    assert not rec2.ctx["data"].resume and (tmp_path / "b" / "data.prev" / "train" / "dataset.json").exists()
    # an unknown folder or a split without its index is not a drpose-data rendering either
    _prerender(tmp_path / "c", cfg)
    (tmp_path / "c" / "data" / "notes").mkdir()
    assert stage_status(tmp_path / "c", cfg)["data"] == "stale"
    _prerender(tmp_path / "d", cfg)
    (tmp_path / "d" / "data" / "train" / "dataset.json").unlink()
    assert stage_status(tmp_path / "d", cfg)["data"] == "stale"


def test_a_done_run_on_read_only_media_skips_and_a_due_stage_says_why(read_only):
    src, ro = read_only
    cfg, rec = config(), Recorder()
    run_stages(cfg, src / "unit", ["data", "prior"], registry=rec.registry())
    assert run_stages(cfg, ro / "unit", ["data", "prior"], registry=rec.registry()) == {
        "data": "skipped", "prior": "skipped"}
    with pytest.raises(RunnerError, match=r"\.segment\.lock: cannot create the stage's lock file"):
        run_stages(cfg, ro / "unit", ["segment"], registry=rec.registry())
