"""Segmentation: inference speed, a trained run's mask AP and training time, RGB-D -> poses per frame.

    .venv/bin/python benchmarks/bench_segment.py [--run runs/small] [--runs 10] [--threads 2]
        [--device cpu] [--write-readme] [--val-frames 300 --scores-out DIR]

* **Speed** (``small`` preset, the run's weights when ``--run`` has ``segment/model.pt``, else
  random ones): ms per 640x480 frame of :class:`drpose.segmenter.Segmenter` (resize by the run's scale, 0.5 without a run;
  network, grouping back to 640x480), median of ``--runs`` after a warm-up; and the whole
  RGB-D -> poses path per frame with 4 objects (the segmenter, then
  :meth:`PoseEstimator.estimate` on 4 masks with the ``small`` pose networks at random
  weights, which cost what trained ones do). Frames: the run's first val frame when given,
  else a synthetic one. Target: segmentation <= 150 ms per frame on 2 CPU cores.
* **Accuracy** (``--run``): the segment stage's COCO mask AP / AP50 / AP75 on val (overall and
  per category, ``segment/metrics.json``) and its training time (``segment/DONE.json``); and,
  when the run's evaluate stage ran with ``masks: predicted``, the pose accuracy with detected
  masks beside GT masks (``evaluate/metrics.json``). Targets (configs/small.yaml): stage
  <= 25 min, AP50 >= 90, AP >= 70, detected-mask 10°5cm and 3D50 within 5 points of GT masks.

``--val-frames N`` (with ``--run``) scores the run's segmenter as it stands (its weights and
``inference.json`` settings) on N evenly spaced val frames, more than the stage's
``segment.val_max``, through the stage's own report
(:func:`pipelines.stages.segment.mask_report`), and writes the scored COCO files,
``val_preview.png`` and ``mask_ap.json`` into ``--scores-out``.

``--write-readme`` puts the figures between ``<!-- bench:segment -->`` and
``<!-- /bench:segment -->`` of README.md and copies the scored COCO files of ``--run`` to
``benchmarks/results/<run>-segment/``.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.readme import machine_line, replace_block  # noqa: E402

CATS = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
TARGET_MS = 150.0


def _frame(run: Path | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """colour (H,W,3) uint8, depth (H,W) metres, K, masks (N,H,W) bool, class ids (N,) of one frame."""
    if run is not None and (run / "data" / "val" / "dataset.json").is_file():
        from drpose.data import FrameDataset

        ds = FrameDataset(run / "data" / "val", load_color=True)
        fr = ds[0]
        ds.close()
        inst = fr["instances"]
        masks = (fr["mask"][None] == inst["index"][:, None, None].to(fr["mask"].dtype)).numpy()
        return fr["color"].numpy(), fr["depth"].numpy(), fr["K"].numpy(), masks, inst["category"].numpy()
    from benchmarks.bench_models import synthetic_frame

    depth, inst, K = synthetic_frame(4)
    color = np.full((*depth.shape, 3), 110, np.uint8)
    color[inst > 0] = 200
    masks = inst[None] == np.arange(1, 5)[:, None, None]
    return color, depth, K, masks, np.array([1, 3, 5, 6])


def _segmenter(run: Path | None, device: torch.device):
    from drpose.inference import SegmenterSpec, read_inference_spec
    from drpose.models.segmentation import SegmentationConfig, SegmentationNet
    from drpose.segmenter import Segmenter

    if run is not None and (run / "segment" / "model.pt").is_file():
        spec = read_inference_spec(run)
        return Segmenter.from_checkpoint(run / "segment" / "model.pt", spec.categories, spec.segmenter, device), True
    torch.manual_seed(0)
    net = SegmentationNet(SegmentationConfig.preset("small", num_categories=len(CATS))).to(device)
    return Segmenter(net, CATS, SegmenterSpec(image_size=(480, 640), scale=0.5, score_threshold=0.1)), False


def measure_speed(run: Path | None, device: torch.device, runs: int) -> dict[str, Any]:
    from benchmarks.bench_models import _nocs_shape
    from drpose import models as M
    from drpose.estimator import PoseEstimator

    color, depth, K, masks, ids = _frame(run)
    seg, trained = _segmenter(run, device)
    seg(color, depth)  # warm-up
    seg_t = []
    for _ in range(max(runs, 1)):
        t0 = time.perf_counter()
        dets = seg(color, depth)
        seg_t.append(time.perf_counter() - t0)
    torch.manual_seed(0)
    est = PoseEstimator(
        _nocs_shape(6, 1024, torch.Generator().manual_seed(0)), CATS,
        M.CompletionNet(M.CompletionConfig.preset("small")), M.DeformationNet(M.DeformationConfig.preset("small")),
        M.RegistrationNet(M.RegistrationConfig.preset("small", max_source_points=2000)),
        completion_categories=CATS[:4], device=device)
    keep = np.argsort(-masks.reshape(len(masks), -1).sum(1), kind="stable")[:4]  # the 4 largest objects
    m4, id4 = masks[keep], np.clip(ids[keep], 1, len(CATS))
    est.estimate(depth, m4, id4, None, K)  # warm-up
    full_t = []
    for r in range(max(runs, 1)):
        t0 = time.perf_counter()
        seg(color, depth)
        est.estimate(depth, m4, id4, None, K, seed=r)
        full_t.append(time.perf_counter() - t0)
    return {"frame": list(color.shape[:2]), "weights": "trained" if trained else "random", "scale": seg.spec.scale,
            "detections": len(dets), "segment_ms": 1e3 * statistics.median(seg_t),
            "objects": int(len(keep)), "rgbd_to_poses_ms": 1e3 * statistics.median(full_t)}


def run_figures(run: Path) -> dict[str, Any]:
    out: dict[str, Any] = {"run": str(run)}
    sm = run / "segment" / "metrics.json"
    if sm.is_file():
        m = json.loads(sm.read_text())
        done = json.loads((run / "segment" / "DONE.json").read_text())
        out["segment"] = {"mask_ap": m.get("mask_ap"), "steps": m["train"].get("step"),
                          "minutes": done.get("seconds_total", done.get("seconds", 0)) / 60,
                          "threads": done.get("threads")}
    em = run / "evaluate" / "metrics.json"
    if em.is_file():
        m = json.loads(em.read_text())
        if "gt_masks" in m:
            out["pose"] = {"detected": m["mean"], "gt": m["gt_masks"]["mean"]}
    return out


def score_val(run: Path, frames: int, out: Path, device: torch.device) -> dict[str, Any]:
    """COCO mask AP of the run's segmenter on ``frames`` evenly spaced val frames (see the module
    docstring); writes the scored files and ``mask_ap.json`` into ``out``."""
    from drpose.utils.io import write_json_atomic
    from pipelines.stages.segment import mask_report

    seg, trained = _segmenter(run, device)
    if not trained:
        raise SystemExit(f"{run / 'segment' / 'model.pt'}: missing; --val-frames needs a trained segment stage")
    out.mkdir(parents=True, exist_ok=True)
    ap = mask_report(seg, run / "data" / "val", list(seg.categories), out, frames)
    ap["frames"], ap["run"], ap["machine"] = frames, str(run), machine_line()
    write_json_atomic(out / "mask_ap.json", ap)
    return ap


def _fmt(v: Any) -> str:
    return "–" if v is None else f"{v:.1f}"


def render(speed: dict[str, Any], figs: dict[str, Any] | None, threads: int) -> str:
    lines = [f"Segmentation, {machine_line()}, {threads} torch threads (`benchmarks/bench_segment.py`):", ""]
    lines += ["| what | median |", "|---|---:|",
              f"| segmenter, one {speed['frame'][1]}×{speed['frame'][0]} frame ({speed['weights']} `small` weights, "
              f"resize {speed['scale']:g}, network, grouping) | {speed['segment_ms']:.0f} ms (target ≤ {TARGET_MS:.0f}) |",
              f"| RGB-D → poses, {speed['objects']} objects (segmenter + `small` pose networks) | "
              f"{speed['rgbd_to_poses_ms']:.0f} ms |", ""]
    if figs and "segment" in figs:
        s = figs["segment"]
        ap = s["mask_ap"] or {}
        lines += [f"Run `{Path(figs['run']).name}`: the segment stage trained {s['steps']} steps in "
                  f"{s['minutes']:.1f} min ({s['threads']} torch thread{'' if s['threads'] == 1 else 's'}; target ≤ 25 min). "
                  f"COCO mask AP on the val "
                  f"split (held-out instances, pycocotools; files `segment/val_gt_instances.json`, "
                  f"`segment/val_detections.json`): AP {_fmt(ap.get('AP'))}, AP50 {_fmt(ap.get('AP50'))}, "
                  f"AP75 {_fmt(ap.get('AP75'))} (targets AP50 ≥ 90, AP ≥ 70).", "",
                  "| category | AP | AP50 | AP75 | GT instances |", "|---|---:|---:|---:|---:|"]
        for name, c in (ap.get("per_category") or {}).items():
            lines.append(f"| {name} | {_fmt(c['AP'])} | {_fmt(c['AP50'])} | {_fmt(c['AP75'])} | {c['gt']} |")
        lines.append("")
        if ap.get("errors"):
            from drpose.eval.mask_errors import format_mask_errors

            lines += [format_mask_errors(ap["errors"]), ""]
    if figs and "pose" in figs:
        keys = ("3D50", "10deg5cm", "5deg2cm")
        lines += ["Pose accuracy (%) with the run's own masks (`detected`) and with GT masks:", "",
                  "| masks | IoU | " + " | ".join(keys) + " |", "|---|---|" + "---:|" * len(keys)]
        for label in ("detected", "gt"):
            for conv in ("legacy", "correct"):
                lines.append(f"| {label} | {conv} | " + " | ".join(_fmt(figs["pose"][label][conv][k]) for k in keys)
                             + " |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=None, help="a trained run folder (runs/<name>)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--write-readme", action="store_true")
    ap.add_argument("--val-frames", type=int, default=0, help="also score the run's segmenter on N val frames")
    ap.add_argument("--scores-out", type=Path, default=None, help="where --val-frames writes its files")
    args = ap.parse_args()
    if args.val_frames and (args.run is None or args.scores_out is None):
        ap.error("--val-frames needs --run and --scores-out")
    torch.set_num_threads(args.threads)
    print(machine_line())
    speed = measure_speed(args.run, torch.device(args.device), args.runs)
    print(json.dumps(speed, indent=1))
    figs = run_figures(args.run) if args.run is not None else None
    if figs:
        print(json.dumps(figs, indent=1))
    text = render(speed, figs, args.threads)
    print(text)
    if args.val_frames:
        scored = score_val(args.run, args.val_frames, args.scores_out, torch.device(args.device))
        print(f"mask AP / AP50 / AP75 on {args.val_frames} val frames: "
              + " / ".join(_fmt(scored[k]) for k in ("AP", "AP50", "AP75")))
        print("per category AP / AP50: " + ", ".join(f"{n} {_fmt(c['AP'])} / {_fmt(c['AP50'])}"
                                                   for n, c in scored["per_category"].items()))
    if args.write_readme:
        root = Path(__file__).resolve().parents[1]
        if figs and "segment" in figs:  # the files behind the figures, for re-scoring with any COCO tool
            keep = root / "benchmarks" / "results" / f"{Path(figs['run']).name}-segment"
            keep.mkdir(parents=True, exist_ok=True)
            for name in ("val_gt_instances.json", "val_detections.json", "metrics.json"):
                shutil.copyfile(args.run / "segment" / name, keep / name)
            text += (f"\nThe scored files are committed in `{keep.relative_to(root)}/` "
                     "(`pycocotools` re-scores them directly).\n")
        replace_block(root / "README.md", "bench:segment", text)


if __name__ == "__main__":
    main()
