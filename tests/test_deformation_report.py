"""The deformation stage's Chamfer report: deformed vs undeformed prior on the val split and on a
fixed, un-augmented subset of the training split (fit vs generalisation), in metrics.json and
chamfer.md; the pure helpers that build it."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from drpose.eval.report import chamfer_table
from drpose.geometry import chamfer_distance
from pipelines.config import load_pipeline_config
from pipelines.registry import build_registry
from pipelines.runner import StageContext, read_marker, run_stages
from pipelines.stages import evenly_spaced, load_priors
from pipelines.stages import deformation as deformation_stage

from test_pipeline_stages import NOCS_CATS, tiny_config, write_config

CATS = [c["name"] for c in NOCS_CATS]
VAL_MAX = 8  # below the tiny train split's instance count, so the cap is exercised


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_thread):
    """A tiny run up to the deformation stage: (config, run dir, deformation metrics.json)."""
    d = tmp_path_factory.mktemp("deform_report")
    raw = tiny_config(NOCS_CATS, steps=2)
    raw["deformation"]["val_max"] = VAL_MAX
    cfg = load_pipeline_config(write_config(d / "tiny.yaml", raw))
    run = d / "runs" / "tiny"
    run_stages(cfg, run, ["data", "prior", "completion", "deformation"], registry=build_registry(progress=False))
    return cfg, run, json.loads((run / "deformation" / "metrics.json").read_text())


def _ctx(cfg, run) -> StageContext:
    return StageContext(stage="deformation", run_dir=run, stage_dir=run / "deformation", cfg=cfg,
                        device=torch.device("cpu"), log=lambda *a, **k: None)


def _fit(cfg, run, n_model_points: int):
    sec = cfg.deformation
    return deformation_stage.fit_subset(_ctx(cfg, run), sec, lambda net, batch: {}, n_points=sec.points,
                                        n_model_points=n_model_points, max_source_points=sec.points)


def _check_table(t: dict) -> None:
    assert t["unit"] == "1e-3" and list(t["per_class"]) == CATS
    vals = [v for v in t["per_class"].values() if v is not None]
    assert vals and all(math.isfinite(v) and v >= 0 for v in vals)
    assert [t["per_class"][c] is None for c in CATS] == [t["count"][c] == 0 for c in CATS]
    assert math.isfinite(t["mean"]) and t["mean"] > 0


def test_metrics_hold_train_and_val_tables_with_both_columns(trained):
    cfg, run, m = trained
    for key, split in (("chamfer_train", "train"), ("chamfer_val", "val")):
        e = m[key]
        assert e["split"] == split and 0 < e["instances"] <= VAL_MAX and e["instances"] <= e["available"]
        for col in ("deformed", "prior"):
            _check_table(e[col])
            assert sum(e[col]["count"].values()) == e["instances"]
        assert e["deformed"]["count"] == e["prior"]["count"]  # both columns over the same instances
        for c in CATS:  # reduction = 100 (1 - deformed / prior), per category and of the means
            d, p, r = e["deformed"]["per_class"][c], e["prior"]["per_class"][c], e["reduction_pct"]["per_class"][c]
            assert (r is None) if d is None else r == pytest.approx(100 * (1 - d / p))
        assert e["reduction_pct"]["mean"] == pytest.approx(100 * (1 - e["deformed"]["mean"] / e["prior"]["mean"]))
        assert set(e["terms"]) >= {"loss", "chamfer", "delta"}
    assert m["chamfer_train"]["available"] > VAL_MAX  # the train table is the capped subset
    # the keys other code reads keep their meaning: the val table of the deformed priors
    assert m["chamfer"] == m["chamfer_val"]["deformed"] == deformation_stage.read_chamfer(run / "deformation")
    assert m["val"] == m["chamfer_val"]["terms"]
    summary = read_marker(run / "deformation" / "DONE.json")["summary"]
    assert summary["chamfer_mean"] == m["chamfer"]["mean"]
    assert summary["chamfer_train_mean"] == m["chamfer_train"]["deformed"]["mean"]


def test_train_prior_column_is_the_undeformed_prior_on_the_fixed_subset(trained):
    cfg, run, m = trained
    priors = load_priors(run / "prior" / "priors.pt", CATS)
    fit = _fit(cfg, run, priors.shape[1])
    assert fit.indices == evenly_spaced(len(fit.dataset), VAL_MAX)
    cds, ids = [], []
    for i in fit.indices:
        s = fit.dataset[i]
        cds.append(float(chamfer_distance(priors[s["category"]][None], s["model_points"][None], variant="l2")))
        ids.append(int(s["category"]) + 1)
    want = chamfer_table(np.asarray(cds), np.asarray(ids, np.int64), CATS)
    got = m["chamfer_train"]["prior"]
    assert got["count"] == want["count"]
    for c in CATS:
        assert got["per_class"][c] == pytest.approx(want["per_class"][c], rel=1e-5)


def test_train_subset_is_the_same_instances_and_points_every_call(trained):
    cfg, run, _ = trained
    a, b = _fit(cfg, run, 64), _fit(cfg, run, 64)
    assert a.indices == b.indices and len(a.indices) == VAL_MAX
    assert not a.dataset.augment and a.dataset.seed == cfg.seed
    a.dataset.set_epoch(3)  # what training does to its own dataset; a fresh subset is still epoch 0's
    c = _fit(cfg, run, 64)
    for i in a.indices:
        assert a.dataset.describe(i) == c.dataset.describe(i)
        sb, sc = b.dataset[i], c.dataset[i]
        for k in ("points", "model_points", "category"):
            assert torch.equal(sb[k], sc[k]), (i, k)


def test_chamfer_md_shows_both_columns_per_split(trained):
    _, run, m = trained
    text = (run / "deformation" / "chamfer.md").read_text()
    rows = [r for r in text.splitlines() if r.startswith("| ")]
    head = [c.strip() for c in rows[0].strip("|").split("|")]
    assert head == ["category"] + [f"{s} {c}" for s in ("val", "train") for c in ("n", "deformed", "prior",
                                                                                       "reduction %")]
    body = {r.split("|")[1].strip(): [c.strip() for c in r.strip("|").split("|")[1:]] for r in rows[1:]}
    assert list(body) == CATS + ["mean"]
    t = m["chamfer_train"]
    assert body["mean"][5:7] == [f"{t['deformed']['mean']:.2f}", f"{t['prior']['mean']:.2f}"]


def test_relative_reduction_and_render_handle_missing_categories():
    d = chamfer_table([0.001, 0.003], [1, 2], CATS)
    p = chamfer_table([0.002, 0.003], [1, 2], CATS)
    r = deformation_stage.relative_reduction(d, p)
    assert r["per_class"] == {"bottle": pytest.approx(50.0), "camera": pytest.approx(0.0), "mug": None}
    assert r["mean"] == pytest.approx(100 * (1 - 2.0 / 2.5))
    entry = {"split": "train", "instances": 2, "available": 9, "deformed": d, "prior": p, "reduction_pct": r}
    text = deformation_stage.render_chamfer_splits([None, entry], CATS)  # no val split: its columns left out
    assert "| bottle | 1 | 1.00 | 2.00 | +50.0 |" in text
    assert "| mug | 0 | n/a | n/a | n/a |" in text and "| mean | 2 | 2.00 | 2.50 | +20.0 |" in text
    assert "`train`: 2 of 9 instances" in text
    assert "| category | train n | train deformed | train prior | train reduction % |" in text
