"""Failure cases of an evaluation (issue 18): drpose/eval/failures.py, the vis/ of the evaluate stage.

The selection is checked on arrays; the errors against the metrics (drpose.eval.protocol) on
hand-made poses; the whole vis/ on the exact ray-cast fixture (tests/shardfixture.py, 160x120)
with the tiny random-weight run of the estimator tests (tests/test_estimator.py).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose.eval.errors import pose_errors  # noqa: E402
from drpose.eval.failures import (  # noqa: E402
    GT_COLOR, MASK_COLOR, NOT_DETECTED, PRED_COLOR, TILE, instance_errors, instance_tile, worst_instances,
    write_failure_vis)
from drpose.eval.predictions import FrameRecord, PredictionSet, read_predictions  # noqa: E402
from drpose.eval.protocol import compute_metrics, resolve_settings  # noqa: E402
from drpose.eval.report import failures_markdown  # noqa: E402
from drpose.viz import crop_intrinsics, crop_square, project_points  # noqa: E402

CATS = ["can", "camera", "mug"]


def rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def srt(R: np.ndarray, t, s: float = 0.2) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = s * R
    out[:3, 3] = t
    return out


# ------------------------------------------------------------------------------- selection
def test_worst_instances_are_the_top_n_by_rotation_error_per_class():
    rng = np.random.default_rng(3)
    n = 200
    deg = np.round(rng.uniform(0, 180, n), 0)  # rounded: ties happen
    deg[7] = np.inf  # a degenerate rotation block is the worst, not dropped
    cls = rng.integers(1, 4, n)
    missed = rng.random(n) < 0.2
    missed[7] = False
    deg[missed] = np.nan
    got = worst_instances(deg, missed, cls, 5)
    assert set(got) == {1, 2, 3}
    for c, rows in got.items():
        cand = [r for r in range(n) if cls[r] == c and not missed[r]]
        want = sorted(cand, key=lambda r: (-deg[r], r))[:5]  # brute force: error down, row up
        assert rows.tolist() == want
        assert not missed[rows].any()
    assert got[int(cls[7])][0] == 7
    assert all(len(v) == 0 for v in worst_instances(deg, missed, cls, 0).values())
    # a class whose instances are all missed has nothing to draw
    assert worst_instances(np.full(3, np.nan), np.ones(3, bool), np.array([2, 2, 2]), 4)[2].tolist() == []


# --------------------------------------------------------------------- errors = the metrics'
def one_gt_set(cls: int, R_pred: np.ndarray, handle: bool = True) -> PredictionSet:
    gt = srt(np.eye(3), [0.0, 0.0, 1.0])
    pred = srt(R_pred, [0.005, 0.0, 1.0])
    rec = FrameRecord(0, np.array([cls]), gt[None], np.array([[0.5, 0.7, 0.5]]), np.array([handle]),
                      np.array([cls]), pred[None], np.array([[0.5, 0.7, 0.5]]), np.array([0.9]))
    return PredictionSet.from_records([rec], num_categories=3)


@pytest.mark.parametrize("cls,handle,spin,sym", [
    (1, True, 90.0, True),    # can: symmetric about y, any spin is free
    (2, True, 90.0, False),   # camera: the full rotation counts
    (3, False, 90.0, True),   # mug, handle hidden: symmetric as in the protocol
    (3, True, 90.0, False),   # mug, handle visible: not symmetric
])
def test_instance_errors_are_the_metric_errors(cls, handle, spin, sym):
    settings = resolve_settings(CATS, ["can"])  # mug is handle-symmetric by default
    P = one_gt_set(cls, rot_y(spin) @ rot_x(3.0), handle)
    E = instance_errors(P, [[0]], settings)
    deg, cm = pose_errors(P.pred_RTs, P.gt_RTs, sym)
    assert E.symmetric.tolist() == [sym]
    np.testing.assert_allclose(E.deg, deg, rtol=0, atol=1e-12)
    np.testing.assert_allclose(E.cm, [0.5], atol=1e-9)
    assert abs(E.deg[0] - (3.0 if sym else np.degrees(np.arccos((np.trace(rot_y(spin) @ rot_x(3.0)) - 1) / 2)))) < 1e-6
    # the metric agrees on which side of 5 degrees it is
    m = compute_metrics(P, settings=settings).to_dict()
    assert m["per_class"][CATS[cls - 1]]["correct"]["5deg2cm"] == (100.0 if sym else 0.0)
    assert E.iou[0] > 0.3 and abs(E.size_ratio[0] - 1.0) < 1e-9 and not E.missed[0]


def test_missed_instances_have_no_errors_and_say_why():
    settings = resolve_settings(CATS, ["can"])
    gts = np.stack([srt(np.eye(3), [x, 0.0, 1.0]) for x in (-0.3, 0.0, 0.3)])
    pred = gts.copy()
    pred[1] = np.nan  # a failed fit
    rec = FrameRecord("f0", np.array([2, 2, 1]), gts, np.full((3, 3), 0.5), np.ones(3, bool),
                      np.array([2, 2]), pred[:2], np.full((2, 3), 0.5), np.array([0.9, 0.8]))
    P = PredictionSet.from_records([rec], num_categories=3)
    E = instance_errors(P, [[0, 1, -1]], settings, pred_status=["ok", "too_few_points"])
    assert E.missed.tolist() == [False, True, True]
    assert E.reason == ["", "too_few_points", NOT_DETECTED]
    assert E.deg[0] < 1e-5 and np.isnan(E.deg[1:]).all()  # never a 180-degree error
    assert {k: v.tolist() for k, v in worst_instances(E.deg, E.missed, E.class_id, 8).items()} == {1: [], 2: [0]}
    with pytest.raises(ValueError, match=r"frame 'f0': need 3 distinct indices in -1\.\.1"):
        instance_errors(P, [[0, 0, -1]], settings)
    with pytest.raises(ValueError, match=r"frame 'f0': GT 2 is paired with a prediction of another class"):
        instance_errors(P, [[0, -1, 1]], settings)


# ------------------------------------------------------------------------------------ drawing
def test_crop_window_keeps_pixel_centres_on_the_intrinsics():
    img = np.zeros((60, 80, 3), np.uint8)
    img[40, 50] = 255
    K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
    p = np.array([(50 - 39.5) / 100.0, (40 - 29.5) / 100.0, 1.0])  # projects to pixel (50, 40)
    for centre, side in (((50.0, 40.0), 20.0), ((65.0, 45.0), 40.0)):  # the second window leaves the image
        tile = crop_square(img, centre, side, int(2 * side), nearest=True)
        ys, xs = np.nonzero(tile[..., 0])
        u, v = project_points(p, crop_intrinsics(K, centre, side, int(2 * side)))
        # the source pixel becomes a 2x2 block centred on the projection of its centre
        assert len(xs) == 4 and xs.mean() == pytest.approx(u) and ys.mean() == pytest.approx(v)
    assert crop_square(img, (5.0, 5.0), 30.0, 30)[:10, :10].max() == 0  # outside the image: black


def test_instance_tile_draws_both_boxes_the_mask_and_the_text():
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    color = np.full((120, 160, 3), 90, np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[45:75, 65:95] = True
    gt = srt(np.eye(3), [0.0, 0.0, 1.0], s=0.25)
    pred = srt(rot_y(40.0), [0.02, 0.0, 1.0], s=0.25)
    tile = instance_tile(color, K, gt, np.array([0.5, 0.5, 0.5]), pred, np.array([0.5, 0.5, 0.5]), mask,
                         ["rot 40.0 deg"])
    assert tile.shape == (TILE, TILE, 3)
    for c in (GT_COLOR, PRED_COLOR, MASK_COLOR):
        assert (tile == c).all(-1).sum() > 50, c
    assert (tile[:14, :80].min(-1) > 200).sum() > 20  # white text top-left (anti-aliased)
    # an undrawable prediction (NaN) leaves the red box out
    nan = instance_tile(color, K, gt, np.full(3, 0.5), np.full((4, 4), np.nan), np.full(3, 0.5), mask, [])
    assert (nan == PRED_COLOR).all(-1).sum() == 0 and (nan == GT_COLOR).all(-1).sum() > 50


def synthetic_errors(n_frames: int = 6, seed: int = 0):
    """Frames of 3 GTs (classes 1..3) at z = 1 m, predictions rotated by known angles about x."""
    rng = np.random.default_rng(seed)
    recs, gt_pred = [], []
    for f in range(n_frames):
        gts = np.stack([srt(np.eye(3), [x, 0.0, 1.0]) for x in (-0.25, 0.0, 0.25)])
        preds = np.stack([srt(rot_x(a), g[:3, 3]) for a, g in zip(rng.uniform(0, 90, 3), gts)])
        keep = [0, 1, 2] if f % 3 else [0, 2]  # every third frame misses its camera
        recs.append(FrameRecord(f, np.array([1, 2, 3]), gts, np.full((3, 3), 0.5), np.ones(3, bool),
                                np.array([1, 2, 3])[keep], preds[keep], np.full((len(keep), 3), 0.5),
                                np.full(len(keep), 0.9)))
        gt_pred.append([0, 1, 2] if f % 3 else [0, -1, 1])
    P = PredictionSet.from_records(recs, num_categories=3)
    return P, instance_errors(P, gt_pred, resolve_settings(CATS, ["can"]))


def test_write_failure_vis_draws_the_worst_and_loads_only_their_frames(tmp_path):
    P, E = synthetic_errors()
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    calls = []

    def load(f, gts):
        calls.append((f, list(gts)))
        return np.full((120, 160, 3), 60, np.uint8), K, np.zeros((len(gts), 120, 160), bool)

    vis_dir = tmp_path / "vis"
    vis_dir.mkdir()
    (vis_dir / "worst_laptop.png").write_bytes(b"stale page of an earlier evaluation")
    vis = write_failure_vis(E, P, CATS, vis_dir, 3, load)
    worst = worst_instances(E.deg, E.missed, E.class_id, 3)
    drawn_frames = sorted({int(E.frame[r]) for rows in worst.values() for r in rows})
    assert [f for f, _ in calls] == drawn_frames  # one read per drawn frame, in order
    loaded = {(f, g) for f, gts in calls for g in gts}
    assert loaded == {(int(E.frame[r]), int(E.gt[r])) for rows in worst.values() for r in rows}
    assert not any((int(E.frame[r]), int(E.gt[r])) in loaded for r in np.flatnonzero(E.missed))
    assert sorted(p.name for p in vis_dir.iterdir()) == ["errors.png", "failures.json", "worst_camera.png",
                                                         "worst_can.png", "worst_mug.png"]
    with Image.open(vis_dir / "worst_can.png") as im:
        assert im.size[0] == 3 * TILE + 2 * 4 and im.size[1] > TILE  # 3 tiles in a row under a caption
    assert vis["per_class"]["camera"] == {**vis["per_class"]["camera"], "gt": 6, "predicted": 4, "missed": 2}
    assert vis["missed"] == 2
    assert [d["frame"] for d in vis["per_class"]["can"]["drawn"]] == [P.frames[E.frame[r]] for r in worst[1]]
    assert [d["deg"] for d in vis["per_class"]["can"]["drawn"]] == pytest.approx(E.deg[worst[1]].tolist())
    fj = json.loads((vis_dir / "failures.json").read_text())
    assert fj["missed"] == [{"frame": 0, "gt": 1, "category": "camera", "reason": NOT_DETECTED},
                            {"frame": 3, "gt": 1, "category": "camera", "reason": NOT_DETECTED}]
    md = failures_markdown(vis)
    for link in ("(vis/worst_can.png)", "(vis/worst_camera.png)", "(vis/errors.png)", "(vis/failures.json)"):
        assert link in md
    assert "| camera | 6 | 4 | 2 |" in md
    with pytest.raises(ValueError, match="vis_worst"):
        write_failure_vis(E, P, CATS, vis_dir, 0, load)


def test_category_names_with_the_same_file_stem_get_their_own_pages(tmp_path):
    P, E = synthetic_errors()
    K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])

    def load(f, gts):
        return np.full((120, 160, 3), 60, np.uint8), K, np.zeros((len(gts), 120, 160), bool)

    vis = write_failure_vis(E, P, ["power drill", "power_drill", "mug"], tmp_path / "vis", 1, load)
    pages = [vis["per_class"][n]["page"] for n in ("power drill", "power_drill")]
    assert pages == ["worst_power_drill.png", "worst_power_drill_2.png"]
    assert all((tmp_path / "vis" / p).is_file() for p in pages)


# ------------------------------------------------------------------------- the evaluate stage
@pytest.fixture(scope="module")
def fixture_run(tmp_path_factory):
    from test_estimator import make_run  # the estimator tests' tiny random-weight run

    root = tmp_path_factory.mktemp("vis")
    data = root / "run" / "data" / "val"
    shardfixture.make_dataset(data, num_frames=3, frames_per_shard=3, seed=5, split="val")
    make_run(root / "run", CATS, ["can", "camera"])
    return root / "run", data


def test_evaluate_split_writes_vis_of_the_worst_and_counts_the_missed(fixture_run, tmp_path, one_thread):
    from drpose.estimator import PoseEstimator
    from pipelines.stages.evaluate import evaluate_split

    run, data = fixture_run
    est = PoseEstimator.from_run(run, device="cpu", max_source_points=600)
    est.min_points = 400  # the fixture's small instances fail: missed, not 180-degree errors
    out = tmp_path / "eval"
    m = evaluate_split(est, data, out, masks="gt", symmetric=["can"], oracle=False, plots=False, vis_worst=2,
                       progress=False)
    vis = m["vis"]
    n_missed = m["estimator"]["status"]["too_few_points"] + m["estimator"]["status"]["ransac_failed"]
    assert n_missed > 0 and vis["missed"] == n_missed
    assert json.loads((out / "metrics.json").read_text())["vis"] == vis
    # the drawn instances are the top 2 by the metric's rotation error, from predictions.jsonl alone
    P = read_predictions(out / "predictions.jsonl", num_categories=3)
    ok = np.isfinite(P.pred_RTs).all(axis=(1, 2))
    settings = resolve_settings(CATS, ["can"])
    sym = np.isin(P.gt_class_ids, [1]) | ((P.gt_class_ids == 3) & ~P.gt_handle_visibility)
    deg, _ = pose_errors(P.pred_RTs, P.gt_RTs, sym)  # GT masks: prediction k is GT k's
    assert settings.handle_symmetric == ("mug",)
    pages = sorted(p.name for p in (out / "vis").glob("worst_*.png"))
    report = (out / "report.md").read_text()
    assert "## Failure cases" in report and f"Missed: {n_missed} GT instances" in report
    for k, name in enumerate(CATS, 1):
        rows = np.flatnonzero((P.gt_class_ids == k) & ok)
        want = sorted(rows, key=lambda r: (-deg[r], r))[:2]
        got = vis["per_class"].get(name, {"drawn": []})["drawn"]
        assert [d["deg"] for d in got] == pytest.approx(deg[want].tolist())
        assert [d["frame"] for d in got] == [P.frames[P.gt_frame[r]] for r in want]
        if want:
            assert f"worst_{name}.png" in pages and f"(vis/worst_{name}.png)" in report
    assert pages and all((out / "vis" / p).stat().st_size > 1000 for p in pages)
    assert "(vis/errors.png)" in report and (out / "vis" / "errors.png").stat().st_size > 1000
    fj = json.loads((out / "vis" / "failures.json").read_text())
    assert len(fj["missed"]) == n_missed and {x["reason"] for x in fj["missed"]} <= {"too_few_points", "ransac_failed"}
    # vis_worst 0 (the default of evaluate_split): no vis at all
    m0 = evaluate_split(est, data, tmp_path / "e0", masks="gt", symmetric=["can"], oracle=False, plots=False,
                        progress=False)
    assert "vis" not in m0 and not (tmp_path / "e0" / "vis").exists()
    assert "Failure cases" not in (tmp_path / "e0" / "report.md").read_text()


def test_evaluate_stage_links_its_vis_from_report_md(fixture_run, tmp_path, one_thread):
    import torch

    from pipelines.config import PipelineConfig
    from pipelines.runner import StageContext
    from pipelines.stages.evaluate import run as evaluate_stage

    run, _ = fixture_run
    cfg = PipelineConfig.model_validate({
        "name": run.name, "device": "cpu", "verify_shards": False,
        "data": {"categories": [{"name": "can", "symmetry": "y"}, {"name": "camera"}, {"name": "mug"}]},
        "evaluate": {"masks": "gt", "vis_worst": 3}})
    stage_dir = tmp_path / "evaluate"
    stage_dir.mkdir()
    ctx = StageContext(stage="evaluate", run_dir=run, stage_dir=stage_dir, cfg=cfg, device=torch.device("cpu"),
                       log=lambda *a, **k: None)
    evaluate_stage(ctx, progress=False)
    m = json.loads((stage_dir / "metrics.json").read_text())
    vis = m["vis"]
    assert vis["worst"] == 3 and all(len(c["drawn"]) <= 3 for c in vis["per_class"].values())  # from the config
    report = (stage_dir / "report.md").read_text()
    pages = [c["page"] for c in vis["per_class"].values() if c["page"]]
    assert pages and all(f"(vis/{p})" in report and (stage_dir / "vis" / p).is_file() for p in pages)
    assert sum(c["predicted"] + c["missed"] for c in vis["per_class"].values()) == \
        sum(c["gt"] for c in m["counts"].values())
    assert not (stage_dir / "oracle" / "vis").exists()  # the oracle is scored, not drawn


def test_evaluate_passes_side_by_side_equal_one_after_the_other(fixture_run, tmp_path):
    from drpose.estimator import PoseEstimator
    from pipelines.config import PipelineConfig
    from pipelines.runner import JsonlLogger, StageContext
    from pipelines.stages import StageError
    from pipelines.stages.evaluate import CONSOLE, GT_MASKS, _both_passes, side_pass_threads

    run, data = fixture_run
    cpu = torch.device("cpu")
    assert [side_pass_threads(cpu, t) for t in (1, 2, 3, 4)] == [0, 1, 1, 2]
    assert side_pass_threads(torch.device("cuda"), 4) == 0  # an accelerator: one after the other
    cfg = PipelineConfig.model_validate({
        "name": run.name, "device": "cpu", "verify_shards": False,
        "data": {"categories": [{"name": "can", "symmetry": "y"}, {"name": "camera"}, {"name": "mug"}]}})
    est = PoseEstimator.from_run(run, device="cpu", seed=cfg.seed, size_quantile=cfg.evaluate.size_quantile)

    def both(name: str, threads: int, run_dir: Path = run) -> tuple[dict, dict, Path]:
        out = tmp_path / name
        out.mkdir()
        log = JsonlLogger(out / "log.jsonl", stage="evaluate")
        ctx = StageContext(stage="evaluate", run_dir=run_dir, stage_dir=out, cfg=cfg, device=cpu, log=log)
        # the second pass on GT masks too: this run has no segmenter, and the passes' mechanics are the test
        second = dict(masks="gt", symmetric=["can"], vis_worst=1, progress=False, log=log)
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            res = _both_passes(ctx, est, data, ["can"], 1, second)
            assert torch.get_num_threads() == threads  # the second pass's share is given back
            return (*res, out)
        finally:
            torch.set_num_threads(before)

    # two threads: the GT-mask pass in a process of its own with one, the other here with one;
    # one thread: both here, one after the other -- the same files, numbers and log events
    g2, d2, a = both("side", 2)
    g1, d1, b = both("seq", 1)
    assert (a / GT_MASKS / CONSOLE).is_file() and not (b / GT_MASKS / CONSOLE).exists()
    for f in ("predictions.jsonl", f"{GT_MASKS}/predictions.jsonl", f"{GT_MASKS}/vis/failures.json"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / GT_MASKS / "predictions.jsonl").read_bytes() == (a / "predictions.jsonl").read_bytes()
    assert g2["mean"] == g1["mean"] and d2["mean"] == d1["mean"] and g2["estimator"]["masks"] == "gt"
    events = [[json.loads(x)["event"] for x in (d / "log.jsonl").read_text().splitlines()] for d in (a, b)]
    assert events == [["gt_masks_pass", "evaluated", "evaluated"], ["evaluated", "evaluated"]]

    # the GT-mask pass's process fails (here: no run to load): the stage says so, with its console
    with pytest.raises(StageError, match=r"GT-mask pass failed .*exit code 1.*console: .*console\.txt") as e:
        both("broken", 2, run_dir=tmp_path / "no-run")
    assert "no-run/inference.json: missing" in str(e.value)  # its error, from the console's last lines


def test_detected_masks_are_outlined_from_their_crops(fixture_run, tmp_path, monkeypatch):
    import drpose.eval.failures as failures
    from drpose.data import FrameDataset
    from pipelines.stages.evaluate import _crop_mask, _write_vis

    _, data = fixture_run
    ds = FrameDataset(data)
    records, gt_pred, used = [], [], {}
    for i in range(len(ds)):
        fr = ds[i]
        inst = fr["instances"]
        gts = inst["sRT"].numpy()
        pred = gts.copy()
        pred[:, :3, :3] = pred[:, :3, :3] @ rot_x(10.0 * (i + 1))  # known errors: 10, 20, 30 degrees
        n = len(gts)
        records.append({"frame": fr["frame_index"], "gt_class_ids": inst["category"].tolist(), "gt_RTs": gts.tolist(),
                        "gt_scales": inst["size"].tolist(), "gt_handle_visibility": [1] * n,
                        "pred_class_ids": inst["category"].tolist(), "pred_RTs": pred.tolist(),
                        "pred_scales": inst["size"].tolist(), "pred_scores": [1.0] * n})
        gt_pred.append(list(range(n)))
        for g in range(n):  # a "detection" mask unlike the GT's: a square at a per-instance place
            m = np.zeros(fr["mask"].shape, bool)
            m[10 + 5 * g:30 + 5 * g, 20 + 7 * i:50 + 7 * i] = True
            used[(i, g)] = m
    ds.close()
    seen = {}
    tile = failures.instance_tile

    def spy(color, K, gt_RT, gt_size, pred_RT, pred_size, mask, lines, size=failures.TILE):
        seen[lines[0]] = mask
        return tile(color, K, gt_RT, gt_size, pred_RT, pred_size, mask, lines, size)

    monkeypatch.setattr(failures, "instance_tile", spy)
    out = tmp_path / "ev"
    out.mkdir()
    (out / "report.md").write_text("# Evaluation report\n")
    vis = _write_vis(records, gt_pred, ["ok"] * sum(map(len, gt_pred)), {k: _crop_mask(v) for k, v in used.items()},
                     data, out, CATS, ["can"], 1, False)
    assert seen and sum(c["predicted"] for c in vis["per_class"].values()) == sum(map(len, gt_pred))
    for k, name in enumerate(CATS, 1):  # a class's worst is in the last frame that has it (10 degrees a frame)
        last = max((r["frame"] for r in records if k in r["gt_class_ids"]), default=None)
        drawn = vis["per_class"].get(name, {"drawn": []})["drawn"]
        assert [d["frame"] for d in drawn] == ([] if last is None else [last])
    for d in [d for c in vis["per_class"].values() for d in c["drawn"]]:
        i = [r["frame"] for r in records].index(d["frame"])
        np.testing.assert_array_equal(seen[f"frame {d['frame']} GT {d['gt']}"], used[(i, d["gt"])])
    assert (out / "report.md").read_text().startswith("# Evaluation report\n\n## Failure cases")


def test_a_split_without_any_prediction_is_all_missed(tmp_path):
    gts = np.stack([srt(np.eye(3), [x, 0.0, 1.0]) for x in (-0.2, 0.2)])
    rec = FrameRecord(0, np.array([1, 2]), gts, np.full((2, 3), 0.5), np.ones(2, bool), np.zeros(0, np.int64),
                      np.zeros((0, 4, 4)), np.zeros((0, 3)), np.zeros(0))
    P = PredictionSet.from_records([rec], num_categories=3)
    E = instance_errors(P, [[-1, -1]], resolve_settings(CATS, ["can"]))
    assert E.missed.all() and E.reason == [NOT_DETECTED] * 2

    def load(f, gts):
        raise AssertionError("nothing to draw, no frame to read")

    vis = write_failure_vis(E, P, CATS, tmp_path / "vis", 8, load)
    assert vis["missed"] == 2 and all(c["page"] is None for c in vis["per_class"].values())
    assert sorted(p.name for p in (tmp_path / "vis").iterdir()) == ["errors.png", "failures.json"]
    assert "| can | 1 | 0 | 1 | n/a | n/a | – |" in failures_markdown(vis)
