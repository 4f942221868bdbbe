"""Cluster rendering: Slurm job-array partitions, one EGL device per render worker (datagen.cluster)."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from datagen.cli import app  # noqa: E402
from pipelines.cli import app as pipeline_app  # noqa: E402
from datagen.cluster import (  # noqa: E402
    DevicePlan, egl_device_plan, nvidia_device_minors, resolve_partition, visible_gpus,
)
from datagen.config import DataConfig, data_record  # noqa: E402
from datagen.generate import RenderSummary, device_plan  # noqa: E402

ARRAY = {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "8"}


# ----------------------------------------------------------------------------- partitions
def _ic(p) -> tuple[int, int]:
    return p.index, p.count


def test_partition_defaults_options_and_slurm_fallback():
    p = resolve_partition(None, None, {})
    assert (p.index, p.count, p.source) == (0, 1, "")
    p = resolve_partition(2, 4, ARRAY)  # options win over the array
    assert (p.index, p.count, p.source) == (2, 4, "")
    p = resolve_partition(None, None, ARRAY)
    assert (p.index, p.count) == (3, 8)
    assert p.source == "SLURM_ARRAY_TASK_ID=3, SLURM_ARRAY_TASK_COUNT=8"
    p = resolve_partition(None, 16, ARRAY)  # one option given: the other still comes from the array
    assert (p.index, p.count, p.source) == (3, 16, "SLURM_ARRAY_TASK_ID=3")
    p = resolve_partition(1, None, ARRAY)
    assert (p.index, p.count, p.source) == (1, 8, "SLURM_ARRAY_TASK_COUNT=8")


def test_partition_normalises_arrays_that_do_not_start_at_zero():
    # sbatch --array=1-8: ids 1..8 are partitions 0..7; --array=10-24:2 steps by 2
    env = {"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "8", "SLURM_ARRAY_TASK_MIN": "1"}
    assert _ic(resolve_partition(None, None, env)) == (0, 8)
    env = {"SLURM_ARRAY_TASK_ID": "8", "SLURM_ARRAY_TASK_COUNT": "8", "SLURM_ARRAY_TASK_MIN": "1"}
    assert _ic(resolve_partition(None, None, env)) == (7, 8)
    env = {"SLURM_ARRAY_TASK_ID": "16", "SLURM_ARRAY_TASK_COUNT": "8", "SLURM_ARRAY_TASK_MIN": "10",
           "SLURM_ARRAY_TASK_STEP": "2"}
    assert _ic(resolve_partition(None, None, env)) == (3, 8)


@pytest.mark.parametrize("args, env, message", [
    ((None, None), {"SLURM_ARRAY_TASK_ID": "x", "SLURM_ARRAY_TASK_COUNT": "2"},
     "SLURM_ARRAY_TASK_ID: 'x' is not an integer"),
    ((None, None), {"SLURM_ARRAY_TASK_ID": "9", "SLURM_ARRAY_TASK_COUNT": "8"},
     "SLURM_ARRAY_TASK_ID=9: partition 9 is outside [0, 8) (SLURM_ARRAY_TASK_COUNT=8)"),
    ((None, 4), ARRAY | {"SLURM_ARRAY_TASK_ID": "5"},
     "SLURM_ARRAY_TASK_ID=5: partition 5 is outside [0, 4) (--num-shards 4)"),
    ((3, None), {}, "--shard-index 3: partition 3 is outside [0, 1) (no --num-shards)"),
    ((None, 0), {}, "--num-shards 0: the number of partitions must be >= 1"),
    ((None, None), {"SLURM_ARRAY_TASK_ID": "4", "SLURM_ARRAY_TASK_COUNT": "3", "SLURM_ARRAY_TASK_MIN": "1",
                    "SLURM_ARRAY_TASK_STEP": "2"},
     "SLURM_ARRAY_TASK_ID: task 4 is not min 1 + k x step 2; pass --shard-index and --num-shards"),
])
def test_partition_errors_name_the_option_or_variable(args, env, message):
    with pytest.raises(ValueError) as e:
        resolve_partition(*args, env)
    assert str(e.value) == message


def test_render_cli_says_which_partition_the_array_gave(tmp_path, monkeypatch):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("data:\n  frames: {train: 4}\n")
    seen = {}

    def fake(cfg, out, split, **kw):
        seen.update(kw)
        return RenderSummary(out=out, split=split, frames=4, shards_total=8, shards_written=1, shards_skipped=0)

    monkeypatch.setattr("datagen.generate.render_split", fake)
    base = ["render", "--config", str(cfg), "--out", str(tmp_path / "ds"), "-q"]
    r = CliRunner().invoke(app, base, env=ARRAY)
    assert r.exit_code == 0, r.output
    assert (seen["shard_index"], seen["num_shards"]) == (3, 8)
    assert "partition 3 of 8 (from SLURM_ARRAY_TASK_ID=3, SLURM_ARRAY_TASK_COUNT=8)" in r.stderr
    assert "other partitions pending" in r.stdout

    r = CliRunner().invoke(app, base + ["--shard-index", "0", "--num-shards", "1"], env=ARRAY)
    assert r.exit_code == 0 and (seen["shard_index"], seen["num_shards"]) == (0, 1)
    assert "partition" not in r.stderr  # given on the command line: nothing to say

    r = CliRunner().invoke(app, base, env={"SLURM_ARRAY_TASK_ID": "8", "SLURM_ARRAY_TASK_COUNT": "8"})
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.stderr.strip().splitlines() == [
        "error: SLURM_ARRAY_TASK_ID=8: partition 8 is outside [0, 8) (SLURM_ARRAY_TASK_COUNT=8)"]


def test_render_cli_takes_overrides_of_the_data_section(tmp_path, monkeypatch):
    """`drpose-data render -c X KEY=VALUE`: keys into the data section, with or without `data.`,
    for a pipeline config and for a data-only file; errors name the command line."""
    seen = {}

    def fake(cfg, out, split, **kw):
        seen["cfg"] = cfg
        return RenderSummary(out=out, split=split, frames=8, frames_written=2, shards_total=4, shards_written=1,
                             shards_skipped=0, seconds=2.0)

    monkeypatch.setattr("datagen.generate.render_split", fake)
    pipeline, data_only = tmp_path / "pipeline.yaml", tmp_path / "data.yaml"
    pipeline.write_text("data:\n  frames: {train: 8}\n")
    data_only.write_text("frames: {train: 8}\n")
    for path in (pipeline, data_only):
        base = ["render", "-c", str(path), "-o", str(tmp_path / "ds"), "-q"]
        r = CliRunner().invoke(app, base + ["render.egl_devices=[1, 0]", "data.frames.train=6",
                                            "scene.background=bg"], env={})
        assert r.exit_code == 0, r.output
        cfg = seen["cfg"]
        assert cfg.render.egl_devices == [1, 0] and cfg.frames == {"train": 6}
        assert cfg.scene.background == Path.cwd() / "bg"  # an override's path: from the current directory
        assert "1.0 frames/s" in r.stdout  # the 2 frames rendered, not the split's 8
        r = CliRunner().invoke(app, base + ["render.egl_devices=[-1]"], env={})
        assert r.exit_code == 2 and "Traceback" not in r.output
        key = "data.render.egl_devices.0" if path == pipeline else "render.egl_devices.0"
        assert r.stderr.strip() == f"error: command line: {key}: Input should be greater than or equal to 0"
        r = CliRunner().invoke(app, base + ["render.egl_device=[0]"], env={})
        assert r.exit_code == 2 and "command line" in r.stderr and "unknown key" in r.stderr


# ----------------------------------------------------------------------------- EGL devices
def test_visible_gpus_from_cuda_visible_devices_or_the_driver():
    assert visible_gpus({}, [1, 0]) == ([0, 1], "")
    assert visible_gpus({"CUDA_VISIBLE_DEVICES": "2,3"}, [0, 1, 2, 3]) == ([2, 3], "CUDA_VISIBLE_DEVICES=2,3")
    assert visible_gpus({"CUDA_VISIBLE_DEVICES": ""}, [0, 1])[0] == []
    assert visible_gpus({"CUDA_VISIBLE_DEVICES": "-1"}, [0, 1])[0] == []
    assert visible_gpus({"CUDA_VISIBLE_DEVICES": "1,-1,0"}, [0, 1])[0] == [1]  # CUDA stops at -1
    assert visible_gpus({"CUDA_VISIBLE_DEVICES": "GPU-8a1c,GPU-77f0"}, [0, 1])[0] is None


def test_nvidia_device_minors_counts_only_gpu_device_files(tmp_path):
    for name in ("nvidia0", "nvidia3", "nvidia1", "nvidiactl", "nvidia-uvm", "nvidia-modeset", "null"):
        (tmp_path / name).touch()
    assert nvidia_device_minors(tmp_path) == [0, 1, 3]
    assert nvidia_device_minors(tmp_path / "missing") == []


def test_device_plan_round_robin_over_visible_gpus():
    # two workers on a 2-GPU node: one each (today's bug: both on GPU 0)
    assert egl_device_plan(2, env={}, nvidia_minors=[0, 1]).devices == (0, 1)
    assert egl_device_plan(5, env={}, nvidia_minors=[0, 1]).devices == (0, 1, 0, 1, 0)
    plan = egl_device_plan(3, env={"CUDA_VISIBLE_DEVICES": "2,3"}, nvidia_minors=[0, 1, 2, 3])
    assert plan.devices == (2, 3, 2)
    assert plan.describe() == ("EGL devices per render worker: 0->2, 1->3, 2->2 "
                               "(round-robin over CUDA_VISIBLE_DEVICES=2,3)")
    # torchrun: local rank 1 of a 4-GPU node with 2 workers per rank owns slots 2, 3
    assert egl_device_plan(2, first_slot=2, env={}, nvidia_minors=[0, 1, 2, 3]).devices == (2, 3)
    assert egl_device_plan(1, first_slot=3, env={}, nvidia_minors=[0, 1]).devices == (1,)


def test_device_plan_precedence_config_then_env_then_none():
    env = {"CUDA_VISIBLE_DEVICES": "0,1", "EGL_DEVICE_ID": "1"}
    plan = egl_device_plan(3, configured=[4, 6], env=env, nvidia_minors=[0, 1])
    assert plan.devices == (4, 6, 4) and plan.source == "render.egl_devices [4, 6]"
    assert egl_device_plan(3, first_slot=1, configured=[4, 6], env={}).devices == (6, 4, 6)
    plan = egl_device_plan(2, env=env, nvidia_minors=[0, 1])  # the user's own EGL_DEVICE_ID is kept
    assert plan.devices == (1, 1) and "EGL_DEVICE_ID=1" in plan.source
    # no GPU (this CPU machine): pyrender's default device, nothing to log
    assert egl_device_plan(2, env={}, nvidia_minors=[]) == DevicePlan((None, None), "")
    plan = egl_device_plan(2, env={"CUDA_VISIBLE_DEVICES": "GPU-8a1c"}, nvidia_minors=[0])
    assert plan.devices == (None, None) and "render.egl_devices" in plan.source
    with pytest.raises(ValueError, match="EGL_DEVICE_ID: 'gpu1' is not an integer"):
        egl_device_plan(1, env={"EGL_DEVICE_ID": "gpu1"})
    with pytest.raises(ValueError, match="render.egl_devices"):
        egl_device_plan(1, configured=[-1], env={})


def test_egl_devices_config_key_is_checked_and_left_out_of_the_data_record():
    cfg = DataConfig.model_validate({"render": {"egl_devices": [0, 2]}})
    assert cfg.render.egl_devices == [0, 2]
    assert cfg.model_dump(mode="json")["render"]["egl_devices"] == [0, 2]  # recorded with the config
    # the GPU changes no pixel: what identifies the data (dataset.json, the hash) is without it
    assert data_record(cfg) == data_record(DataConfig())
    assert "egl_devices" not in data_record(cfg)["render"]
    for bad in ([-1], []):
        with pytest.raises(ValueError):
            DataConfig.model_validate({"render": {"egl_devices": bad}})
    assert device_plan(DataConfig.model_validate({"render": {"platform": "osmesa", "egl_devices": [1]}}),
                       2).devices == (None, None)  # OSMesa has no devices
    assert device_plan(cfg, 3, first_slot=1).devices == (2, 0, 2)


def test_egl_devices_survive_the_run_config_round_trip_without_changing_a_hash(tmp_path):
    """Kept in config.yaml (a run resumed with --run renders on the same devices) and in
    ``config show``, but no stage hash and no adopted dataset.json sees it."""
    from pipelines.config import PipelineConfig, load_pipeline_config
    from pipelines.runner import prerendered_data, stage_hashes, write_run_config

    base = PipelineConfig.model_validate({"name": "r"})
    cfg = PipelineConfig.model_validate({"name": "r", "data": {"render": {"egl_devices": [1, 0]}}})
    assert stage_hashes(cfg) == stage_hashes(base)
    write_run_config(cfg, tmp_path)
    again = load_pipeline_config(tmp_path / "config.yaml")
    assert again.data.render.egl_devices == [1, 0]
    assert stage_hashes(again) == stage_hashes(base)
    # a split rendered without the key (drpose-data render) is adopted by a run that sets it
    split = tmp_path / "data" / "train"
    split.mkdir(parents=True)
    (split / "dataset.json").write_text(json.dumps({"split": "train", "config": data_record(base.data)}))
    assert prerendered_data(tmp_path / "data", cfg)
    other_gpus = base.data.model_dump(mode="json")
    other_gpus["render"]["egl_devices"] = [7]  # a record that kept the key: still the same data
    (split / "dataset.json").write_text(json.dumps({"split": "train", "config": other_gpus}))
    assert prerendered_data(tmp_path / "data", cfg)

    out = CliRunner().invoke(pipeline_app, ["config", "show", "-c", str(tmp_path / "config.yaml"),
                                            "data.render.egl_devices=[3]"])
    assert out.exit_code == 0, out.output
    assert "egl_devices:\n    - 3" in out.output


def test_scene_renderer_sets_egl_device_id_while_the_context_is_made(monkeypatch):
    import pyrender

    from datagen.render import SceneRenderer

    seen = []

    class Offscreen:  # stands in for pyrender's: records what its EGL platform would read
        def __init__(self, w, h):
            seen.append(os.environ.get("EGL_DEVICE_ID"))

        def delete(self):
            pass

    monkeypatch.setattr(pyrender, "OffscreenRenderer", Offscreen)
    monkeypatch.setenv("EGL_DEVICE_ID", "7")
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    SceneRenderer(32, 24, K, "egl", egl_device=3).close()
    SceneRenderer(32, 24, K, "egl").close()  # None: the environment as it is
    monkeypatch.delenv("EGL_DEVICE_ID")
    SceneRenderer(32, 24, K, "egl", egl_device=1).close()
    assert seen == ["3", "7", "1"]
    assert "EGL_DEVICE_ID" not in os.environ  # restored after the context was made


def test_each_pool_worker_takes_its_own_plan_entry(monkeypatch):
    """render_split's pool initialiser: the k-th worker to start renders on plan entry k."""
    import datagen.generate as gen

    made = []

    class FakeRenderer:
        def __init__(self, cfg, split, models, egl_device=None):
            made.append(egl_device)

    monkeypatch.setattr(gen, "FrameRenderer", FakeRenderer)
    started = mp.get_context("spawn").Value("i", 0)
    cfg_json = DataConfig().model_dump_json()
    for _ in range(5):  # what five worker processes do, one after the other
        gen._worker_init(cfg_json, "train", [], None, 0, (0, 1, 2), started)
    assert made == [0, 1, 2, 0, 1]
    gen._WORKER.clear()


def test_a_partition_removes_only_its_own_shards_leftovers(tmp_path):
    """Array tasks share one folder: a starting task must not delete another's shard in flight."""
    from datagen.shards import remove_leftovers

    names = [".tmp-shard-00000.h5.k2j1.h5", ".tmp-shard-00000.h5.sha256.a9x", ".tmp-shard-00001.h5.p0q.h5",
             ".tmp-shard-00010.h5.zz.h5", ".tmp-dataset.json.r4"]
    for n in names:
        (tmp_path / n).touch()
    removed = remove_leftovers(tmp_path, ["shard-00000.h5", "shard-00002.h5"])
    assert sorted(p.name for p in removed) == sorted(names[:2])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:])
    assert sorted(p.name for p in remove_leftovers(tmp_path)) == sorted(names[2:])  # alone: every leftover
    assert not any(tmp_path.iterdir())


def test_a_device_past_egls_list_is_one_line_naming_the_setting(monkeypatch):
    import pyrender

    from datagen.render import SceneRenderer

    def offscreen(w, h):  # what pyrender's EGL platform raises for EGL_DEVICE_ID >= the device count
        raise ValueError(f"Invalid device ID ({os.environ['EGL_DEVICE_ID']})")

    monkeypatch.setattr(pyrender, "OffscreenRenderer", offscreen)
    with pytest.raises(ValueError) as e:
        SceneRenderer(32, 24, np.eye(3), "egl", egl_device=5)
    assert str(e.value) == ("render.egl_devices / EGL_DEVICE_ID: EGL device 5 does not exist here "
                            "(pyrender: Invalid device ID (5))")


@pytest.mark.parametrize("rank", [0, 1])
def test_a_failed_merge_on_rank_0_stops_every_rank(tmp_path, monkeypatch, rank):
    """Under torchrun rank 0 writes dataset.json after the others rendered: if that fails, the
    others must learn it in a collective of their own (not wait in the next split's sum)."""
    from types import SimpleNamespace

    import torch

    import pipelines.stages.data as data_stage
    from pipelines.config import PipelineConfig
    from pipelines.stages import StageError

    sums = []

    def fake_sum(values, dist, device):
        sums.append(list(values))
        return [0, 0, 0] if len(values) == 3 else [1]  # the merge failed on rank 0

    def fake_render(cfg, out, split, **kw):
        return RenderSummary(out=out, split=split, frames=2, shards_total=1, shards_written=1, shards_skipped=0)

    def broken_index(*a, **kw):
        raise OSError(28, "No space left on device", str(tmp_path / "train" / "dataset.json"))

    monkeypatch.setattr(data_stage, "_world", lambda: (rank, 2, object()))
    monkeypatch.setattr(data_stage, "_sum_over_ranks", fake_sum)
    monkeypatch.setattr(data_stage, "render_split", fake_render)
    monkeypatch.setattr(data_stage, "write_split_index", broken_index)
    cfg = PipelineConfig.model_validate({"name": "x", "data": {"frames": {"train": 2, "val": 2}}})
    ctx = SimpleNamespace(cfg=cfg, stage_dir=tmp_path, is_main=rank == 0, log=lambda *a, **k: None,
                          device=torch.device("cpu"))
    with pytest.raises(OSError if rank == 0 else StageError) as e:
        data_stage.run(ctx, progress=False)
    assert sums == [[1, 0, 0], [1 if rank == 0 else 0]]  # both ranks stop after the train split's merge
    if rank == 1:
        assert "rank 0 could not write dataset.json" in str(e.value)
