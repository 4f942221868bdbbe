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
* **Per-category 10°5cm** (legacy IoU rows of ``evaluate/metrics.json``).

Prints a markdown summary with the machine line; ``--out`` also writes it as JSON.
"""
from __future__ import annotations

import argparse
import json
import statistics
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


def camera_errors(eval_dir: Path) -> dict[str, Any]:
    """Rotation errors of GT-mask camera predictions, split by whether the lens faces the camera."""
    from drpose.eval.errors import pose_errors
    from drpose.eval.predictions import read_predictions

    sub = eval_dir / "gt_masks" / "predictions.jsonl"
    path = sub if sub.is_file() else eval_dir / "predictions.jsonl"
    ps = read_predictions(path)
    names = json.loads((eval_dir / "metrics.json").read_text())["categories"]
    cam = names.index("camera") + 1
    rows: list[tuple[bool, float]] = []
    for f in range(len(ps.frames)):  # GT masks: the predictions are the GT instances in order
        g = np.flatnonzero((ps.gt_frame == f) & (ps.gt_class_ids == cam))
        p = np.flatnonzero((ps.pred_frame == f) & (ps.pred_class_ids == cam))
        if len(g) != len(p):
            raise ValueError(f"{path}: frame {ps.frames[f]}: {len(g)} GT cameras but {len(p)} predicted")
        if not len(g):
            continue
        deg, _ = pose_errors(ps.pred_RTs[p], ps.gt_RTs[g])
        for fac, d in zip(lens_facing(ps.gt_RTs[g]), deg):
            rows.append((bool(fac), float(d)))

    def summary(sel: list[float]) -> dict[str, Any]:
        fin = [d for d in sel if np.isfinite(d)]
        return {"n": len(sel), "median_deg": statistics.median(fin) if fin else None,
                "within_10deg": 100.0 * sum(d <= 10 for d in fin) / len(sel) if sel else None}

    return {"source": str(path), "lens_facing": summary([d for f, d in rows if f]),
            "lens_away": summary([d for f, d in rows if not f])}


def category_scores(eval_dir: Path) -> dict[str, Any]:
    """Legacy-IoU 10°5cm / 5°2cm / 3D50 per category from evaluate/metrics.json (GT masks where both exist)."""
    m = json.loads((eval_dir / "metrics.json").read_text())
    gt = m.get("gt_masks", m)
    return {c: {k: v["legacy"][k] for k in ("10deg5cm", "5deg2cm", "3D50")} for c, v in gt["per_class"].items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    res: dict[str, Any] = {"machine": machine_line(), "run": str(a.run)}
    dm = json.loads((a.run / "deformation" / "metrics.json").read_text())
    res["deformation_chamfer"] = {k: dm.get(k) for k in ("chamfer_train", "chamfer_val")}
    res["registration_nocs_error"] = registration_errors(a.run, a.split, a.batch)
    res["camera_rotation"] = camera_errors(a.run / "evaluate")
    res["per_category"] = category_scores(a.run / "evaluate")
    print(f"# training targets: {a.run}\n{res['machine']}\n")
    print("registration NOCS error (mean / median, n):")
    for c, v in res["registration_nocs_error"].items():
        print(f"  {c:8s} {v['mean']:.4f} / {v['median']:.4f}  ({v['n']})")
    print(f"deformation chamfer: {json.dumps(res['deformation_chamfer'])}")
    print(f"camera rotation by lens: {json.dumps(res['camera_rotation'])}")
    print(f"per category: {json.dumps(res['per_category'])}")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
