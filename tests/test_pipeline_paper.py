"""``configs/paper.yaml``'s networks through every stage, on the CPU, before a GPU user tries them.

The config is paper.yaml itself with every ``model:`` section (presets and overrides) kept as
written and every stage setting that shapes a network kept too (point counts, segment scale
and crop, the classifier's crop size); only what sets the size of the run shrinks: ci.yaml's
data (4 models per category, its 24 training frames, 1 val frame), 1-2 training steps per
network with a batch of 1-2, no loader workers, a checkpoint, a validation and a log line
every step, one validation sample, and ``device: cpu``. A shape or config bug of a paper-sized
network (or of a stage body at the paper's point counts and resolution) then fails here in
minutes instead of hours into a GPU job.

2.5-5 minutes on 2 shared CPU cores, by their load (150-230 s of CPU time): one forward/backward of
each paper network (registration, at 6000 source points, the largest), their validations, the
evaluate stage's paper inference and ~2 GB of checkpoints (``last.pt`` holds the optimiser state).
"""
from __future__ import annotations

import copy
import json
import math
import traceback
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from typer.testing import CliRunner

from drpose.models import load_checkpoint
from drpose.models.completion import CompletionConfig
from drpose.models.deformation import DeformationConfig
from drpose.models.prior import ShapePriorConfig
from drpose.models.registration import RegistrationConfig
from drpose.models.segmentation import CropClassifierConfig, SegmentationConfig
from pipelines.cli import app
from pipelines.config import load_pipeline_config
from pipelines.runner import STAGES, read_marker, stage_status

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"
CI = ROOT / "configs" / "ci.yaml"
TRAINING = ("prior", "segment", "completion", "deformation", "registration")
# One step (batch 2) per network, with a checkpoint, a validation and a log line. The paper
# networks are slow on a CPU, so where it is cheap (prior, the instance classifier) a second
# step also runs the mid-run validation and checkpoint; the segmentation net trains on one
# whole 640x480 frame (batch 1: its shapes do not depend on the batch, its cost does).
STEP = {"steps": 1, "batch_size": 2, "num_workers": 0, "checkpoint_every": 1, "val_every": 1, "log_every": 1}
STEPS = {"prior": {"steps": 2}, "segment": {"batch_size": 1}, "classifier": {"steps": 2}}
VAL_MAX = 1  # validation samples (frames for segment, instances / shapes / crops elsewhere)
# ci.yaml's frames but 1 val frame (its 2-4 objects): `val` is also the evaluate split, where
# every instance runs the paper completion, deformation and registration nets (with detected
# and with GT masks) and every frame the paper segmenter at full resolution, the run's largest
# cost with ci's 8 val frames (~180 s of 670). The test checks that every stage still validated.
FRAMES = {"train": 24, "val": 1}


def paper_config() -> dict[str, Any]:
    """paper.yaml, its networks untouched, shrunk to a CPU-sized run (see the module docstring)."""
    cfg = yaml.safe_load(PAPER.read_text())
    models = _models(cfg)
    cfg["name"] = "paper-steps"
    cfg["device"] = "cpu"
    cfg["data"] = yaml.safe_load(CI.read_text())["data"]
    cfg["data"]["frames"] = dict(FRAMES)
    # ci's camera is the default 640x480 one, the paper's frame size, so the segment stage's
    # paper crop [480, 640] at scale 1.0 (whole frames) fits the ci frames unchanged
    assert "camera" not in cfg["data"]
    assert cfg["segment"]["scale"] == 1.0 and cfg["segment"]["crop"] == [480, 640]
    for s in TRAINING:
        cfg[s]["train"] = {**cfg[s]["train"], **STEP, **STEPS.get(s, {})}
        cfg[s]["val_max"] = VAL_MAX
    # the instance classifier: paper.yaml's section (its defaults where it has none), shrunk alike
    clf = cfg["segment"].setdefault("classifier", {})
    clf["train"] = {**clf.get("train", {}), **STEP, **STEPS["classifier"]}
    clf["val_max"] = VAL_MAX
    assert cfg["evaluate"]["split"] == "val"
    assert _models(cfg) == models  # the networks are paper.yaml's
    return cfg


def _models(cfg: dict[str, Any]) -> dict[str, Any]:
    """Every ``model:`` section of a pipeline config (deep copies)."""
    out = {s: copy.deepcopy(cfg[s]["model"]) for s in TRAINING}
    out["classifier"] = copy.deepcopy(cfg["segment"].get("classifier", {}).get("model"))
    return out


def _expected_config(cls: type, spec: dict[str, Any], **forced: Any) -> dict[str, Any]:
    """What a checkpoint records for a ``model:`` section: the preset, its overrides and the values
    the stage sets (``forced``), as JSON."""
    return cls.preset(spec.get("preset", "small"), **{**spec.get("overrides", {}), **forced}).model_dump(mode="json")


def _nonfinite(obj: Any, where: str = "") -> list[str]:
    """Paths of the non-finite floats in a JSON value (None, a metric that is not defined, is fine)."""
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _nonfinite(v, f"{where}.{k}")]
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in _nonfinite(v, f"{where}[{i}]")]
    if isinstance(obj, float) and not math.isfinite(obj):
        return [where]
    return []


@pytest.mark.slow
def test_paper_config_runs_every_stage_on_cpu(tmp_path):
    cfg = paper_config()
    path = tmp_path / "paper-steps.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    root = tmp_path / "runs"
    r = CliRunner().invoke(app, ["all", "--config", str(path), "--runs-root", str(root), "--no-progress"])
    assert r.exit_code == 0, r.output + "".join(traceback.format_exception(*r.exc_info))
    run = root / "paper-steps"
    loaded = load_pipeline_config(path)
    assert stage_status(run, loaded) == {s: "done" for s in STAGES}
    for s in STAGES:
        m = read_marker(run / s / "DONE.json")
        assert m is not None and m["stage"] == s, s
    # each network trained and validated at every step (an empty val split would skip it silently)
    for s in TRAINING:
        steps = cfg[s]["train"]["steps"]
        assert read_marker(run / s / "DONE.json")["summary"]["steps"] == steps, s
        events = [json.loads(x)["event"] for x in (run / s / "log.jsonl").read_text().splitlines()]
        assert events.count("train") == events.count("val") == steps, (s, events)
        if s == "segment":
            n = cfg[s]["classifier"]["train"]["steps"]
            assert events.count("classifier_train") == events.count("classifier_val") == n, events
            assert read_marker(run / s / "DONE.json")["summary"]["classifier_steps"] == n

    # every checkpoint records its paper.yaml network, plus only what the stage sets
    n_cats = len(loaded.data.categories)
    models = _models(cfg)
    ck = {s: load_checkpoint(run / s / "model.pt") for s in TRAINING}
    assert ck["prior"]["config"] == _expected_config(ShapePriorConfig, models["prior"],
                                                     num_points=cfg["prior"]["points"])
    assert ck["segment"]["config"] == _expected_config(SegmentationConfig, models["segment"], num_categories=n_cats,
                                                       other_class=cfg["segment"]["distractors"] == "other")
    assert ck["completion"]["config"] == _expected_config(CompletionConfig, models["completion"])
    assert ck["deformation"]["config"] == _expected_config(DeformationConfig, models["deformation"],
                                                           num_categories=n_cats)
    assert ck["registration"]["config"] == _expected_config(RegistrationConfig, models["registration"])
    assert all(m == {"preset": "paper"} for m in models.values())  # so the above are the paper presets:
    seg = ck["segment"]["config"]
    assert seg["encoder_widths"] == [64, 128, 256, 512] and seg["encoder_depths"] == [3, 4, 6, 3]
    assert seg["dual_decoder"] and seg["aspp_width"] == 256 and seg["decoder_width"] == 256
    assert DeformationConfig.model_validate(ck["deformation"]["config"]).feature_dim == 2176
    assert ck["deformation"]["extra"]["points"] == 1024
    reg = ck["registration"]["config"]
    assert (reg["first_feats_dim"], reg["d_model"], reg["num_layers"], reg["max_source_points"]) == (256, 528, 4, 6000)
    assert ck["registration"]["extra"]["scaling_factors"] is True
    assert ck["completion"]["extra"]["categories"] == ["bottle", "bowl", "camera", "can"]
    assert ck["completion"]["extra"]["points"] == 1024
    assert ck["prior"]["config"]["num_points"] == 1024
    pri = torch.load(run / "prior" / "priors.pt", weights_only=True)
    assert pri["priors"].shape == (n_cats, 1024, 3) and torch.isfinite(pri["priors"]).all()
    # the instance classifier: paper.yaml's segment.classifier network on its 96x96 crops
    clf = load_checkpoint(run / "segment" / "classifier.pt")
    sec = cfg["segment"]["classifier"]
    assert clf["config"] == _expected_config(CropClassifierConfig, models["classifier"], num_categories=n_cats,
                                             crop_size=sec.get("crop_size", 64), margin=sec.get("margin", 0.15),
                                             mask_head=sec.get("refine_masks", False),
                                             background=sec.get("background", False),
                                             frame_channel=sec.get("frame_channel", False))
    # paper.yaml redraws the masks, rejects the proposed distractors and sees the frame's border as small.yaml does
    assert clf["config"]["mask_head"] and clf["config"]["background"] and clf["config"]["frame_channel"]
    assert (clf["config"]["crop_size"], clf["config"]["widths"], clf["config"]["depths"]) == (
        96, [32, 64, 128, 256], [2, 2, 2, 2])
    ck["classifier"] = clf
    # every network's weights are finite after its steps
    for s, c in ck.items():
        assert all(torch.isfinite(v).all() for v in c["state_dict"].values() if v.is_floating_point()), s

    # every stage's metrics.json: finite numbers wherever a number is defined
    for s in (*TRAINING, "evaluate"):
        sm = json.loads((run / s / "metrics.json").read_text())
        assert not _nonfinite(sm), (s, _nonfinite(sm))
    gm = json.loads((run / "evaluate" / "gt_masks" / "metrics.json").read_text())
    assert not _nonfinite(gm), _nonfinite(gm)
    # evaluate: the paper segmenter's detections and, beside them, every GT instance through the
    # paper completion, deformation and registration nets
    m = json.loads((run / "evaluate" / "metrics.json").read_text())
    assert m["categories"] == loaded.data.category_names() and m["num_frames"] == FRAMES["val"]
    assert m["estimator"]["masks"] == "predicted" and m["estimator"]["segment_seconds_per_frame"] > 0
    est = gm["estimator"]
    assert est["masks"] == "gt" and est["instances"] > 0 and sum(est["status"].values()) == est["instances"]
    assert set(est["seconds_per_instance"]) >= {"completion", "deformation", "registration"}
    for conv in ("legacy", "correct"):
        assert all(v is None or 0 <= v <= 100 for v in m["mean"][conv].values())
        assert all(v is None or 0 <= v <= 100 for v in gm["mean"][conv].values())
    assert m["chamfer"]["mean"] is not None and m["chamfer"]["mean"] > 0
    # one deformed prior per GT instance that had the points for one
    assert sum(m["chamfer"]["count"].values()) == est["instances"] - est["status"]["too_few_points"]
    assert m["oracle"]["mean"]["correct"]["10deg5cm"] > 50  # the pose fitting, independent of the networks
