"""The training-target measurements of a trained run (docs/status.md, "Training targets").

    .venv/bin/python benchmarks/bench_targets.py --run runs/small [--split val] [--batch 8] [--threads 2]
        [--out benchmarks/results/small/targets.json]

What it measures, each from the run's own files or networks:

* **Registration NOCS error per category**: mean Euclidean distance (NOCS units) between the
  registration net's predicted NOCS of the coarse source points and their GT NOCS, the
  stage's ``nocs_error`` (pipelines/stages/registration.py), over *every* instance of the
  split rather than the stage's ``val_max`` subset, un-augmented, per category.
* **Deformation Chamfer distance**, training subset and val, deformed against undeformed
  prior (``deformation/metrics.json``: ``chamfer_train``, ``chamfer_val``).
* **Camera rotation errors split by lens visibility**: from the evaluation's GT-mask
  predictions (``evaluate/gt_masks/predictions.jsonl`` when masks were predicted, else
  ``evaluate/predictions.jsonl``), each camera's rotation error; "lens facing" means its lens
  axis (NOCS +x, datagen/procedural.py) points toward the camera, i.e. ``R[:, 0] . (-t) > 0``.
* **Which way the asymmetric categories fail**: for each category without a symmetry, the
  GT-mask errors above 10° counted by angle band and by the NOCS axis the error turns about
  (:func:`relative_rotation`, :func:`flip_table`): a 180° turn about x, say, is a front/back
  confusion of a camera's lens axis.
* **Per-category 10°5cm** with GT masks (legacy IoU rows of the evaluation's metrics.json).

Prints a markdown summary with the machine line; ``--out`` also writes it as JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.readme import machine_line  # noqa: E402


def per_sample_nocs_error(out: Any, gt: torch.Tensor) -> torch.Tensor:
    """(B,) mean |predicted - GT| NOCS over each instance's real coarse points.

    out: a RegistrationOutput (``nocs`` (B, N, 3), ``source_mask`` (B, N) bool); gt: (B, N, 3).
    """
    mask = out.source_mask.to(gt.dtype)
    err = (out.nocs - gt).norm(dim=-1) * mask
    return err.sum(1) / mask.sum(1).clamp(min=1)


def registration_errors(run_dir: Path, split: str, batch: int) -> dict[str, dict[str, float]]:
    """Per-category registration NOCS error over every instance of ``split`` -> {cat: {mean, median, n}}."""
    from tqdm import tqdm

    from drpose.data import collate_instances
    from drpose.models import MODEL_REGISTRY, build_from_checkpoint, coarse_nocs_targets
    from pipelines.runner import JsonlLogger
    from pipelines.config import load_pipeline_config
    from pipelines.runner import StageContext
    from pipelines.stages import MIN_POINTS, category_names, freeze, instance_dataset
    from pipelines.stages.registration import frozen_upstream, network_config

    cfg = load_pipeline_config(run_dir / "config.yaml")
    dev = torch.device("cpu")
    names = category_names(cfg)
    ctx = StageContext("registration", run_dir, run_dir / "registration", cfg, dev,
                       JsonlLogger(run_dir / "registration" / "log.jsonl", enabled=False), {s: run_dir / s for s in ("data", "prior", "completion", "deformation")})
    upstream = frozen_upstream(ctx.inputs, names, dev)
    net, _ = build_from_checkpoint(run_dir / "registration" / "model.pt", MODEL_REGISTRY, dev, kind="registration")
    net = freeze(net)
    net_cfg = network_config(cfg)
    ds = instance_dataset(ctx, split, augment=False, n_points=cfg.deformation.points, n_model_points=16,
                          max_source_points=net_cfg.max_source_points,
                          min_points=max(MIN_POINTS, net_cfg.min_source_points))
    errs: dict[str, list[float]] = {n: [] for n in names}
    with torch.no_grad():
        for lo in tqdm(range(0, len(ds), batch), desc=f"registration {split}", unit="batch"):
            b = collate_instances([ds[i] for i in range(lo, min(lo + batch, len(ds)))])
            lengths = b["full_lengths"]
            out = net(b["full_points"], upstream(b), source_lengths=lengths)
            e = per_sample_nocs_error(out, coarse_nocs_targets(out, b["full_nocs"], lengths))
            for c, v in zip(b["category"].tolist(), e.tolist()):
                errs[names[c]].append(v)
    return {n: {"mean": float(np.mean(v)), "median": float(np.median(v)), "n": len(v)} for n, v in errs.items() if v}


def lens_facing(gt_RT: np.ndarray) -> np.ndarray:
    """(N, 4, 4) sRT of cameras -> (N,) bool: the lens axis (NOCS +x) points toward the camera."""
    from drpose.eval.errors import rotation_part

    R = rotation_part(gt_RT)
    return np.einsum("ni,ni->n", R[:, :, 0], -gt_RT[:, :3, 3]) > 0


def _gt_mask_predictions(eval_dir: Path) -> tuple[Path, Any, list[str]]:
    """The GT-mask predictions of an evaluate folder -> (path, Predictions, category names)."""
    from drpose.eval.predictions import read_predictions
    from pipelines.stages.evaluate import gt_mask_dir

    path = gt_mask_dir(eval_dir) / "predictions.jsonl"
    names = json.loads((eval_dir / "metrics.json").read_text())["categories"]
    return path, read_predictions(path), names


def _paired(ps: Any, class_id: int, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(pred sRT (N, 4, 4), GT sRT (N, 4, 4)) of one class; with GT masks the predictions are the
    GT instances of each frame in order, so they pair one to one."""
    pred, gt = [], []
    for f in range(len(ps.frames)):
        g = np.flatnonzero((ps.gt_frame == f) & (ps.gt_class_ids == class_id))
        p = np.flatnonzero((ps.pred_frame == f) & (ps.pred_class_ids == class_id))
        if len(g) != len(p):
            raise ValueError(f"{path}: frame {ps.frames[f]}: {len(g)} GT instances of class {class_id} "
                             f"but {len(p)} predicted")
        pred.append(ps.pred_RTs[p])
        gt.append(ps.gt_RTs[g])
    return (np.concatenate(pred) if pred else np.zeros((0, 4, 4)),
            np.concatenate(gt) if gt else np.zeros((0, 4, 4)))


def camera_errors(eval_dir: Path) -> dict[str, Any]:
    """Rotation errors of GT-mask camera predictions, split by whether the lens faces the camera."""
    from drpose.eval.errors import pose_errors

    path, ps, names = _gt_mask_predictions(eval_dir)
    pred, gt = _paired(ps, names.index("camera") + 1, path)
    deg, _ = pose_errors(pred, gt)
    facing = lens_facing(gt)

    def summary(sel: np.ndarray) -> dict[str, Any]:
        fin = sel[np.isfinite(sel)]
        return {"n": int(len(sel)), "median_deg": float(np.median(fin)) if len(fin) else None,
                "within_10deg": 100.0 * float((fin <= 10).sum()) / len(sel) if len(sel) else None}

    return {"source": str(path), "lens_facing": summary(deg[facing]), "lens_away": summary(deg[~facing])}


def relative_rotation(pred_RT: np.ndarray, gt_RT: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle (degrees) and unit axis, in the object's NOCS axes, of the rotation R_gt^T R_pred
    that turns the true object frame into the predicted one.

    pred_RT, gt_RT: (N, 4, 4) sRT. Returns (deg (N,), axis (N, 3)). Above 90° the axis comes
    from the symmetric part of D (well conditioned near 180°), below from its skew part.
    """
    from drpose.eval.errors import rotation_part

    D = np.einsum("nji,njk->nik", rotation_part(gt_RT), rotation_part(pred_RT))
    cos = np.clip((np.trace(D, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    deg = np.degrees(np.arccos(cos))
    skew = np.stack([D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], 1)  # 2 sin(a) k
    # (D + D^T) / 2 - cos(a) I = (1 - cos(a)) k k^T: exact where sin(a) is small, signed by the skew part
    sym = (D + D.transpose(0, 2, 1)) / 2 - cos[:, None, None] * np.eye(3)
    col = sym[np.arange(len(D)), :, np.argmax(np.linalg.norm(sym, axis=1), axis=1)]
    col = col * np.where(np.einsum("ni,ni->n", col, skew) < 0, -1.0, 1.0)[:, None]
    axis = np.where((deg > 90)[:, None], col, skew)
    axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    return deg, axis


def flip_table(deg: np.ndarray, axis: np.ndarray, over: float = 10.0) -> dict[str, Any]:
    """Count the errors above ``over`` degrees by angle band and by the NOCS axis they turn about.

    An error turns about "x", "y" or "z" when that component of its unit axis is >= cos 30°,
    else about an "oblique" axis. Bands: (over, 45], (45, 135), [135, 180]. Returns
    {n, over, bands: {band: {x, y, z, oblique}}}.
    """
    a = np.abs(np.asarray(axis, np.float64).reshape(-1, 3))
    strong = a.max(axis=1, initial=0.0) >= math.cos(math.radians(30))
    name = np.full(len(a), "oblique", dtype=object)
    name[strong] = np.array(["x", "y", "z"], dtype=object)[a[strong].argmax(axis=1)]
    bands = {f"{over:g}-45": (deg > over) & (deg <= 45), "45-135": (deg > 45) & (deg < 135),
             "135-180": deg >= 135}
    return {"n": int(len(deg)), "over": int((deg > over).sum()),
            "bands": {b: {k: int((sel & (name == k)).sum()) for k in ("x", "y", "z", "oblique")}
                      for b, sel in bands.items()}}


def asymmetric_flips(eval_dir: Path, categories: list[str]) -> dict[str, Any]:
    """:func:`flip_table` of the GT-mask predictions of each of ``categories``."""
    path, ps, names = _gt_mask_predictions(eval_dir)
    out: dict[str, Any] = {"source": str(path)}
    for c in categories:
        if c in names:
            out[c] = flip_table(*relative_rotation(*_paired(ps, names.index(c) + 1, path)))
    return out


def category_scores(eval_dir: Path) -> dict[str, Any]:
    """Legacy-IoU 10°5cm / 5°2cm / 3D50 per category with GT masks (``gt_masks/metrics.json``
    beside a detected-mask evaluation, else ``metrics.json``)."""
    from pipelines.stages.evaluate import gt_mask_dir

    m = json.loads((gt_mask_dir(eval_dir) / "metrics.json").read_text())
    return {c: {k: v["legacy"][k] for k in ("10deg5cm", "5deg2cm", "3D50")} for c, v in m["per_class"].items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    from pipelines.config import load_pipeline_config

    torch.set_num_threads(a.threads)
    res: dict[str, Any] = {"machine": machine_line(), "run": str(a.run)}
    dm = json.loads((a.run / "deformation" / "metrics.json").read_text())
    res["deformation_chamfer"] = {k: dm.get(k) for k in ("chamfer_train", "chamfer_val")}
    res["registration_nocs_error"] = registration_errors(a.run, a.split, a.batch)
    res["camera_rotation"] = camera_errors(a.run / "evaluate")
    res["per_category"] = category_scores(a.run / "evaluate")
    asym = [c.name for c in load_pipeline_config(a.run / "config.yaml").data.categories if c.symmetry == "none"]
    res["asymmetric_flips"] = asymmetric_flips(a.run / "evaluate", asym)
    print(f"# training targets: {a.run}\n{res['machine']}\n")
    print("registration NOCS error (mean / median, n):")
    for c, v in res["registration_nocs_error"].items():
        print(f"  {c:8s} {v['mean']:.4f} / {v['median']:.4f}  ({v['n']})")
    print(f"deformation chamfer: {json.dumps(res['deformation_chamfer'])}")
    print(f"camera rotation by lens: {json.dumps(res['camera_rotation'])}")
    print(f"per category: {json.dumps(res['per_category'])}")
    print(f"errors over 10 deg by band and NOCS axis: {json.dumps(res['asymmetric_flips'])}")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
