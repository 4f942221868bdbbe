"""PoseEstimator (drpose/estimator.py) and the evaluate stage (pipelines/stages/evaluate.py).

Tiny random-weight networks (small presets) are saved into a temporary run directory in
the contract layout; the oracle and the stage run on a few frames rendered with datagen.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from drpose.data import FrameDataset  # noqa: E402
from drpose.estimator import EstimatorInputError, PoseEstimator, prior_size  # noqa: E402
from drpose.inference import (  # noqa: E402
    CameraSpec, InferenceSpec, InferenceSpecError, read_inference_spec, write_inference_spec)
from drpose.eval.protocol import METRIC_KEYS  # noqa: E402
from drpose.models import (  # noqa: E402
    CheckpointError,
    CompletionConfig,
    CompletionNet,
    DeformationConfig,
    DeformationNet,
    RegistrationConfig,
    RegistrationNet,
    save_checkpoint,
)

NOCS6 = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
K_SMALL = np.array([[288.75, 0.0, 159.5], [0.0, 288.75, 119.5], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- helpers
def ellipsoid_priors(n_cat: int, n: int = 256, seed: int = 0) -> torch.Tensor:
    """(C, n, 3) ellipsoid surfaces of different extents (NOCS units)."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n_cat, n, 3, generator=g)
    v = v / v.norm(dim=-1, keepdim=True)
    ext = 0.15 + 0.25 * torch.rand(n_cat, 1, 3, generator=g)
    return v * ext


def make_run(run_dir: Path, categories: list[str], completion_categories: list[str], *, data_cfg=None,
             with_completion: bool = True, seed: int = 0) -> Path:
    """Write priors and tiny random-weight checkpoints in the run-directory contract layout."""
    run_dir = Path(run_dir)
    torch.manual_seed(seed)
    (run_dir / "prior").mkdir(parents=True, exist_ok=True)
    torch.save({"categories": list(categories), "priors": ellipsoid_priors(len(categories))},
               run_dir / "prior" / "priors.pt")
    if with_completion:
        c = CompletionConfig.preset("small")
        save_checkpoint(run_dir / "completion" / "model.pt", CompletionNet(c), c, "completion")
    d = DeformationConfig.preset("small", num_categories=len(categories))
    save_checkpoint(run_dir / "deformation" / "model.pt", DeformationNet(d), d, "deformation",
                    extra={"completion_categories": list(completion_categories)})
    r = RegistrationConfig.preset("small")
    save_checkpoint(run_dir / "registration" / "model.pt", RegistrationNet(r), r, "registration",
                    extra={"scaling_factors": True})
    cam = data_cfg.camera if data_cfg is not None else None
    camera = (CameraSpec(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height)
              if cam is not None else CameraSpec(fx=K_SMALL[0, 0], fy=K_SMALL[1, 1], cx=K_SMALL[0, 2],
                                                 cy=K_SMALL[1, 2], width=320, height=240))
    write_inference_spec(run_dir, InferenceSpec(
        categories=list(categories), completion_categories=[c for c in completion_categories if c in categories],
        points=1024, camera=camera))
    return run_dir


def synthetic_frame(objects, h: int = 240, w: int = 320, K: np.ndarray = K_SMALL):
    """Depth (H,W) metres and instance map of sphere caps: objects = [(u, v, radius_m, z_centre)]."""
    depth = np.zeros((h, w))
    inst = np.zeros((h, w), np.uint8)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    for k, (u, v, r, z0) in enumerate(objects, 1):
        x = (uu - K[0, 2]) / K[0, 0] * z0 - (u - K[0, 2]) / K[0, 0] * z0
        y = (vv - K[1, 2]) / K[1, 1] * z0 - (v - K[1, 2]) / K[1, 1] * z0
        rho2 = x * x + y * y
        sel = (rho2 < r * r) & ((depth == 0) | (z0 - np.sqrt(np.maximum(r * r - rho2, 0)) < depth))
        depth[sel] = (z0 - np.sqrt(np.maximum(r * r - rho2, 0)))[sel]
        inst[sel] = k
    return depth.astype(np.float32), inst


@pytest.fixture(scope="module")
def run3(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("runs") / "tiny", ["can", "camera", "mug"], ["can", "camera", "bowl"])


@pytest.fixture(scope="module")
def est(run3) -> PoseEstimator:
    return PoseEstimator.from_run(run3, device="cpu", max_source_points=1500)


# ----------------------------------------------------------------------------- unit
def test_from_run_reads_the_contract(run3, est):
    assert est.categories == ["can", "camera", "mug"]
    assert est.completion_categories == ["can", "camera"]  # 'bowl' is not a run category: ignored
    assert est.completion is not None and not est.deformation.training and not est.registration.training
    assert est.use_scaling_factors and est.priors.shape == (3, 256, 3) and est.device.type == "cpu"


def test_single_instance_shapes(est):
    depth, inst = synthetic_frame([(160, 120, 0.06, 0.7)])
    (r,) = est.estimate(depth, inst, [2], [0.9], K_SMALL, seed=1)
    assert r.status in ("ok", "ransac_failed") and r.category == "camera" and r.score == pytest.approx(0.9)
    assert r.sRT.shape == (4, 4) and r.R.shape == (3, 3) and r.t.shape == (3,) and r.size.shape == (3,)
    assert r.deformed_prior.shape == (256, 3) and r.nocs.shape == r.matched_points.shape
    np.testing.assert_allclose(r.size, prior_size(r.deformed_prior), rtol=1e-6)
    assert r.num_points == int((inst == 1).sum())
    if r.ok:
        # float64 outputs: sRT is built as scale * R (exact), and R is an SVD product orthonormal
        # to ~1e-15 on any LAPACK kernel
        np.testing.assert_allclose(r.sRT[:3, :3], r.scale * r.R, atol=1e-9)
        np.testing.assert_allclose(r.sRT[3], [0, 0, 0, 1])
        np.testing.assert_allclose(r.R @ r.R.T, np.eye(3), atol=1e-9)
    # matched points are observed points (metres, in front of the camera)
    assert (r.matched_points[:, 2] > 0.6).all() and (r.matched_points[:, 2] < 0.71).all()
    assert set(est.last_timings) >= {"points", "completion", "deformation", "registration", "ransac", "total"}


def test_prior_size_quantile_ignores_stray_points():
    g = torch.Generator().manual_seed(0)
    box = (torch.rand(1000, 3, generator=g) - 0.5) * torch.tensor([0.4, 0.8, 0.2])  # extents 0.4 x 0.8 x 0.2
    stray = torch.cat([box, torch.tensor([[0.0, 0.9, 0.0], [0.7, 0.0, 0.0]])])  # two points far out
    np.testing.assert_allclose(prior_size(stray), [1.4, 1.8, box[:, 2].abs().max() * 2], rtol=1e-6)
    np.testing.assert_allclose(prior_size(stray, 0.99), [0.4, 0.8, 0.2], atol=0.02)
    np.testing.assert_allclose(prior_size(box, 1.0), 2 * box.abs().amax(0).numpy(), rtol=1e-6)


def test_size_quantile_sets_the_reported_size(run3, est):
    robust = PoseEstimator.from_run(run3, device="cpu", max_source_points=1500, size_quantile=0.9)
    depth, inst = synthetic_frame([(160, 120, 0.06, 0.7), (280, 30, 0.004, 0.9)])
    r, tiny = robust.estimate(depth, inst, [2, 1], [0.9, 0.9], K_SMALL, seed=1)
    (r_ref, _) = est.estimate(depth, inst, [2, 1], [0.9, 0.9], K_SMALL, seed=1)
    np.testing.assert_allclose(r.size, prior_size(r.deformed_prior, 0.9), rtol=1e-6)
    assert (r.size < r_ref.size).all()  # same networks, same points: only the size rule differs
    np.testing.assert_allclose(r.sRT, r_ref.sRT, equal_nan=True)
    np.testing.assert_allclose(tiny.size, prior_size(robust.priors[0], 0.9), rtol=1e-6)
    for bad in (0.2, 1.5):
        with pytest.raises(EstimatorInputError, match="size_quantile"):
            PoseEstimator.from_run(run3, device="cpu", size_quantile=bad)


def test_mixed_sizes_flags_and_batch_independence(est):
    # big (> max_source_points pixels), medium raw (mug: no completion), tiny (< 32 pixels)
    depth, inst = synthetic_frame([(100, 110, 0.09, 0.6), (230, 120, 0.05, 0.8), (280, 30, 0.004, 0.9)])
    n_pix = [int((inst == k).sum()) for k in (1, 2, 3)]
    assert n_pix[0] > est.max_source_points and n_pix[2] < 32
    res = est.estimate(depth, inst, [1, 3, 2], [0.5, 0.7, 0.9], K_SMALL, seed=3)
    assert [r.category for r in res] == ["can", "mug", "camera"]
    assert [r.num_points for r in res] == n_pix
    tiny = res[2]
    assert tiny.status == "too_few_points" and tiny.deformed_prior is None and tiny.nocs is None
    assert np.isnan(tiny.sRT).all() and np.isnan(tiny.R).all() and np.isnan(tiny.t).all() and math.isnan(tiny.scale)
    np.testing.assert_allclose(tiny.size, prior_size(est.priors[1]), rtol=1e-6)  # too few points: the prior's extents
    for r in res[:2]:
        assert r.deformed_prior.shape == (256, 3) and r.status in ("ok", "ransac_failed")
    # (N, H, W) bool masks give the same result as the instance map
    masks = np.stack([inst == k for k in (1, 2, 3)])
    res_b = est.estimate(depth, masks, [1, 3, 2], [0.5, 0.7, 0.9], K_SMALL, seed=3)
    for a, b in zip(res, res_b):
        np.testing.assert_array_equal(a.sRT, b.sRT)
    # Batching does not change an instance's network outputs: the first instance draws
    # the same points alone and in the batch (its extraction comes first).
    (alone,) = est.estimate(depth, inst == 1, [1], [0.5], K_SMALL, seed=3)
    np.testing.assert_allclose(alone.deformed_prior, res[0].deformed_prior, atol=1e-5)
    np.testing.assert_allclose(alone.nocs, res[0].nocs, atol=1e-5)


def test_ransac_failure_is_flagged_with_nan_pose(run3):
    strict = PoseEstimator.from_run(run3, device="cpu", max_source_points=800, ransac_threshold=1e-9)
    depth, inst = synthetic_frame([(160, 120, 0.06, 0.7)])
    (r,) = strict.estimate(depth, inst, [1], None, K_SMALL)
    assert r.status == "ransac_failed" and not r.ok
    assert np.isnan(r.sRT).all() and math.isnan(r.scale)
    assert r.deformed_prior is not None and np.isfinite(r.size).all()  # the deformation did run
    j = r.to_json()
    assert j["sRT"][0][0] is None and j["status"] == "ransac_failed"
    json.dumps(j, allow_nan=False)  # strict JSON


def test_deterministic_given_seed(est):
    depth, inst = synthetic_frame([(120, 120, 0.06, 0.7), (220, 100, 0.05, 0.75)])
    a = est.estimate(depth, inst, [1, 2], None, K_SMALL, seed=5)
    b = est.estimate(torch.from_numpy(depth), torch.from_numpy(inst), torch.tensor([1, 2]), None,
                     torch.from_numpy(K_SMALL), seed=5)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.sRT, y.sRT)
        np.testing.assert_array_equal(x.deformed_prior, y.deformed_prior)


def test_no_instances_and_bad_inputs(est):
    depth, inst = synthetic_frame([(160, 120, 0.06, 0.7)])
    assert est.estimate(depth, np.zeros_like(inst), [], [], K_SMALL) == []
    with pytest.raises(EstimatorInputError, match="1-based"):
        est.estimate(depth, inst, [0], None, K_SMALL)
    with pytest.raises(EstimatorInputError, match="instance map values"):
        est.estimate(depth, inst * 2, [1], None, K_SMALL)
    with pytest.raises(EstimatorInputError, match="mask shape"):
        est.estimate(depth, inst[:, :-1], [1], None, K_SMALL)
    with pytest.raises(EstimatorInputError, match="float metres"):
        est.estimate((depth * 1000).astype(np.uint16), inst, [1], None, K_SMALL)
    with pytest.raises(EstimatorInputError, match="scores"):
        est.estimate(depth, inst, [1], [0.1, 0.2], K_SMALL)
    with pytest.raises(EstimatorInputError, match="K must"):
        est.estimate(depth, inst, [1], None, np.eye(2))
    with pytest.raises(EstimatorInputError, match="nocs must"):
        est.estimate_from_nocs(depth, inst, np.zeros((4, 4, 3)), [1], None, K_SMALL)


def test_from_run_errors_name_the_file(tmp_path):
    run = make_run(tmp_path / "nocomp", ["can", "mug"], ["can"], with_completion=False)
    with pytest.raises(FileNotFoundError, match=r"completion/model\.pt"):
        PoseEstimator.from_run(run, device="cpu")
    # no completion category -> no completion net needed
    ok = PoseEstimator.from_run(run, device="cpu", completion_categories=[])
    assert ok.completion is None
    (run / "registration" / "model.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match=r"registration/model\.pt"):
        PoseEstimator.from_run(run, device="cpu", completion_categories=[])
    torch.save({"priors": torch.zeros(2, 8, 3)}, run / "prior" / "priors.pt")
    with pytest.raises(EstimatorInputError, match=r"priors\.pt"):
        PoseEstimator.from_run(run, device="cpu", completion_categories=[])


def test_from_run_reads_settings_from_the_inference_spec_only(tmp_path):
    run = make_run(tmp_path / "spec", ["can", "mug"], ["can"])
    spec = read_inference_spec(run)
    est = PoseEstimator.from_run(run, device="cpu")
    assert est.spec == spec and est.n_points == 1024 and est.size_quantile == 1.0
    assert est.max_source_points == est.registration.config.max_source_points == 6000  # the net's own cap
    write_inference_spec(run, spec.model_copy(update={"points": 512, "size_quantile": 0.9}))
    est = PoseEstimator.from_run(run, device="cpu")
    assert est.n_points == 512 and est.size_quantile == 0.9
    assert PoseEstimator.from_run(run, device="cpu", size_quantile=1.0).size_quantile == 1.0  # kwargs win
    # a spec that disagrees with what the networks were trained with is a stale run
    write_inference_spec(run, spec.model_copy(update={"scaling_factors": False}))
    with pytest.raises(EstimatorInputError, match=r"registration/model\.pt: trained with scaling_factors=True"):
        PoseEstimator.from_run(run, device="cpu")
    write_inference_spec(run, spec.model_copy(update={"categories": ["can", "bowl"], "completion_categories": []}))
    with pytest.raises(EstimatorInputError, match=r"priors\.pt: categories \['can', 'mug'\] differ"):
        PoseEstimator.from_run(run, device="cpu")
    # missing or malformed files name the file and the key
    (run / "inference.json").unlink()
    with pytest.raises(InferenceSpecError, match=r"inference\.json: missing"):
        PoseEstimator.from_run(run, device="cpu")
    (run / "inference.json").write_text("{not json")
    with pytest.raises(InferenceSpecError, match=r"inference\.json: not valid JSON"):
        PoseEstimator.from_run(run, device="cpu")
    bad = spec.model_dump(mode="json")
    bad["points"] = 0
    (run / "inference.json").write_text(json.dumps(bad))
    with pytest.raises(InferenceSpecError, match=r"inference\.json: points: "):
        PoseEstimator.from_run(run, device="cpu")
    bad["points"], bad["version"] = 1024, 7
    (run / "inference.json").write_text(json.dumps(bad))
    with pytest.raises(InferenceSpecError, match="version: 7 is not supported"):
        PoseEstimator.from_run(run, device="cpu")
    with pytest.raises(ValueError, match=r"completion_categories \['bowl'\] are not among"):
        InferenceSpec(categories=["can"], completion_categories=["bowl"], points=8, camera=spec.camera)


# ----------------------------------------------------------------------------- rendered data
@pytest.fixture(scope="module")
def rendered_run(tmp_path_factory):
    from datagen.config import DataConfig
    from datagen.generate import render_split

    root = tmp_path_factory.mktemp("render")
    cfg = DataConfig.model_validate({
        "seed": 1, "frames": {"val": 3}, "frames_per_shard": 3,
        "categories": [{"name": c, "symmetry": "y" if c in ("bottle", "bowl", "can") else "none", "models": 2}
                       for c in NOCS6],
        "meshes": {"val_fraction": 0.5, "cache_dir": str(root / ".mesh-cache")},
        "camera": {"width": 320, "height": 240, "fx": 288.75, "fy": 288.75, "cx": 159.5, "cy": 119.5},
    })
    run = root / "runs" / "rendered"
    summary = render_split(cfg, run / "data" / "val", "val", progress=False, log=lambda *a: None)
    assert summary.complete
    make_run(run, NOCS6, ["bottle", "bowl", "camera", "can"], data_cfg=cfg)
    return run, cfg


def test_oracle_recovers_the_gt_pose_exactly(rendered_run):
    run, _ = rendered_run
    est = PoseEstimator.from_run(run, device="cpu")
    ds = FrameDataset(run / "data" / "val", load_nocs=True)
    checked = 0
    for i in range(len(ds)):
        fr = ds[i]
        inst = fr["instances"]
        masks = fr["mask"][None] == inst["index"][:, None, None].to(torch.uint8)
        res = est.estimate_from_nocs(fr["depth"], masks, fr["nocs"], inst["category"].numpy(), None, fr["K"],
                                     sizes=inst["size"].numpy(), seed=i)
        for r, R, t, s, vp in zip(res, inst["R"].numpy(), inst["t"].numpy(), inst["s"].numpy(),
                                  inst["visible_pixels"].numpy()):
            if vp < est.min_points:
                assert r.status == "too_few_points"
                continue
            assert r.ok, r.status
            ang = np.degrees(np.arccos(np.clip((np.trace(r.R @ R.T) - 1) / 2, -1, 1)))
            assert ang < 0.5 and np.linalg.norm(r.t - t) < 1e-3 and abs(r.scale / s - 1) < 5e-3
            np.testing.assert_allclose(r.sRT[:3, 3], t, atol=1e-3)
            checked += 1
    ds.close()
    assert checked >= 5


def test_evaluate_stage_writes_predictions_metrics_chamfer_and_oracle(rendered_run):
    from pipelines.config import PipelineConfig
    from pipelines.runner import JsonlLogger, StageContext
    from pipelines.stages.evaluate import run as evaluate_stage

    run, data_cfg = rendered_run
    cfg = PipelineConfig.model_validate({"name": run.name, "device": "cpu", "data": data_cfg.model_dump(),
                                         "evaluate": {"masks": "predicted"}})
    stage_dir = run / "evaluate"
    from pipelines.stages import StageError

    ctx = StageContext(stage="evaluate", run_dir=run, stage_dir=stage_dir, cfg=cfg, device=torch.device("cpu"),
                       log=lambda *a, **k: None)
    with pytest.raises(StageError, match=r"segment/model\.pt: missing; evaluate\.masks: predicted needs"):
        evaluate_stage(ctx)  # this run has no segmenter
    cfg.evaluate.masks = "gt"
    stage_dir.mkdir()
    ctx = StageContext(stage="evaluate", run_dir=run, stage_dir=stage_dir, cfg=cfg, device=torch.device("cpu"),
                       log=JsonlLogger(stage_dir / "log.jsonl", stage="evaluate"))
    summary = evaluate_stage(ctx)

    lines = (stage_dir / "predictions.jsonl").read_text().splitlines()
    assert len(lines) == 3
    rec = json.loads(lines[0])
    assert len(rec["pred_class_ids"]) == len(rec["gt_class_ids"]) > 0
    m = json.loads((stage_dir / "metrics.json").read_text())
    assert m["categories"] == NOCS6 and m["symmetric"] == ["bottle", "bowl", "can"]
    for conv in ("legacy", "correct"):
        assert set(METRIC_KEYS) <= set(m["mean"][conv])
        assert set(summary[conv]) == set(METRIC_KEYS)
    assert (stage_dir / "report.md").exists() and list(stage_dir.glob("ap_curves_*.png"))
    # Chamfer table: one value per category with instances, x 1e-3
    cd = m["chamfer"]
    assert cd["unit"] == "1e-3" and sum(cd["count"].values()) == m["estimator"]["instances"] - \
        m["estimator"]["status"]["too_few_points"]
    assert all(v is None or v > 0 for v in cd["per_class"].values()) and cd["mean"] > 0
    assert "Deformation quality" in (stage_dir / "report.md").read_text()
    assert json.loads((stage_dir / "chamfer.json").read_text()) == cd
    # the oracle recovers every pose: ~100 on 5deg2cm
    om = json.loads((stage_dir / "oracle" / "metrics.json").read_text())
    assert om["mean"]["correct"]["5deg2cm"] > 99.0 and om["mean"]["legacy"]["3D50"] > 99.0
    assert m["oracle"]["mean"]["correct"]["5deg2cm"] == om["mean"]["correct"]["5deg2cm"]
    assert summary["oracle_correct"]["5deg2cm"] > 99.0
    assert (stage_dir / "predictions_oracle.jsonl").exists()
    assert summary["frames"] == 3 and sum(summary["status"].values()) == summary["instances"]


def test_evaluate_split_with_a_detections_folder(rendered_run, tmp_path):
    from pipelines.stages.evaluate import DetectionError, evaluate_split

    run, _ = rendered_run
    est = PoseEstimator.from_run(run, device="cpu", max_source_points=1500)
    ds = FrameDataset(run / "data" / "val")
    det = tmp_path / "det"
    det.mkdir()
    n_det = 0
    for i in range(len(ds)):
        fr = ds[i]
        inst = fr["instances"]
        keep = np.arange(len(inst["index"]))[::2]  # every other GT instance is "detected"
        imap = np.zeros(fr["mask"].shape, np.uint8)
        for j, g in enumerate(keep, 1):
            imap[fr["mask"].numpy() == int(inst["index"][g])] = j
        np.savez(det / f"{fr['frame_index']:06d}.npz", masks=imap, class_ids=inst["category"].numpy()[keep],
                 scores=np.linspace(0.9, 0.5, len(keep)))
        n_det += len(keep)
    ds.close()
    out = tmp_path / "eval"
    m = evaluate_split(est, run / "data" / "val", out, masks=det, oracle=False, plots=False, progress=False)
    assert m["estimator"]["instances"] == n_det and m["estimator"]["masks"] == str(det)
    recs = [json.loads(x) for x in (out / "predictions.jsonl").read_text().splitlines()]
    assert sum(len(r["pred_class_ids"]) for r in recs) == n_det
    assert sum(len(r["gt_class_ids"]) for r in recs) > n_det  # GT keeps every instance
    # each detection's mask is exactly a GT mask: all valid ones pair for the Chamfer table
    assert sum(m["chamfer"]["count"].values()) == n_det - m["estimator"]["status"]["too_few_points"]
    assert not (out / "oracle").exists()
    first = sorted(det.glob("*.npz"))[0]
    first.unlink()
    with pytest.raises(DetectionError, match=rf"{first.name}: detections file missing"):
        evaluate_split(est, run / "data" / "val", tmp_path / "e2", masks=det, oracle=False, plots=False,
                       progress=False)
    np.savez(first, masks=np.zeros((2, 3), bool), class_ids=np.array([1]))
    with pytest.raises(DetectionError, match=rf"{first.name}: 'masks' must be"):
        evaluate_split(est, run / "data" / "val", tmp_path / "e3", masks=det, oracle=False, plots=False,
                       progress=False)
