"""Folder inference speed: ``drpose-pipeline predict --input-dir`` frames/s and the time per step.

    .venv/bin/python benchmarks/bench_predict.py --run runs/small --frames bench-frames/
        [--export 24] [--objects 4] [--split val] [--passes 3] [--threads 2] [--device cpu]
        [--write-readme]

``--frames DIR`` is a folder of frames in the layout ``predict --input-dir`` reads
(docs/inference.md). With ``--export N`` it is first filled with N frames of the run's
``--split`` (``color/<frame:06d>.png``, ``depth/<frame:06d>.png`` in millimetres) that hold
``--objects`` objects each (all frames when too few do; the figure says how many objects the
frames hold on average). When the run has no segmenter, the frames' GT masks are exported as a
COCO results file (``detections.json``, score 1) and read back as ``--detections``, so the
segmentation step is absent from the figures.

The run's networks are loaded once (:meth:`PoseEstimator.from_run`, as ``predict`` does), one
frame warms them up, then :func:`pipelines.predict.predict_folder` runs over the folder
``--passes`` times (overlays written, as the command does by default). Frames/s and the share
of each step (reading, segmentation, points, networks, fitting, writing, other) are those the
predictor's own step clock reports in ``summary.json``; the pass of median frames/s is shown.

``--write-readme`` puts the table between ``<!-- bench:predict -->`` and
``<!-- /bench:predict -->`` of README.md.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.readme import machine_line, replace_block  # noqa: E402

STEP_ORDER = ("reading", "segmentation", "points", "networks", "fitting", "writing", "other")


def export_frames(run: Path, split: str, out: Path, count: int, objects: int, with_detections: bool) -> dict[str, Any]:
    """Write ``count`` frames of ``run/data/<split>`` as ``out/color/*.png`` + ``out/depth/*.png`` (mm):
    those with ``objects`` objects first, then others if too few have that many; with
    ``with_detections`` also their GT masks as ``out/detections.json``. Returns {frames,
    objects_mean, size, filter}."""
    from PIL import Image

    from drpose.data import FrameDataset
    from drpose.eval.coco import DetFrame, coco_results, write_coco
    from drpose.inference import read_inference_spec
    from pipelines.scoring import category_lut

    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"error: {out}: --export needs an empty or new folder")
    cats = read_inference_spec(run).categories
    ds = FrameDataset(run / "data" / split, load_color=True)
    dets, n_obj, size, done = [], [], None, set()
    try:
        lut = category_lut(ds.categories, cats)
        for exact in (True, False):  # frames with `objects` objects, then the others if too few
            for i in range(len(ds)):
                if len(done) >= count:
                    break
                if i in done:
                    continue
                fr = ds[i]
                inst = fr["instances"]
                if exact != (len(inst["index"]) == objects):
                    continue
                done.add(i)
                stem = f"{int(fr['frame_index']):06d}"
                depth_mm = np.round(fr["depth"].numpy().astype(np.float64) * 1000.0)
                for kind, img in (("depth", np.clip(depth_mm, 0, 65535).astype(np.uint16)),
                                  ("color", fr["color"].numpy())):
                    (out / kind).mkdir(parents=True, exist_ok=True)
                    Image.fromarray(img).save(out / kind / f"{stem}.png")
                n_obj.append(len(inst["index"]))
                size = [int(fr["depth"].shape[1]), int(fr["depth"].shape[0])]
                if with_detections:  # instances of categories the run lacks are left out, as evaluate does
                    keep = [j for j, c in enumerate(inst["category"].tolist()) if int(c) in lut]
                    idx = inst["index"][keep]
                    masks = (fr["mask"][None] == idx[:, None, None].to(fr["mask"].dtype)).numpy()
                    ids = np.array([lut[int(inst["category"][j])] for j in keep], np.int64)
                    dets.append(DetFrame(int(fr["frame_index"]), masks, ids, np.ones(len(ids))))
    finally:
        ds.close()
    if with_detections:
        write_coco(out / "detections.json", coco_results(dets))
    exact_all = all(n == objects for n in n_obj)
    return {"frames": len(done), "objects_mean": float(np.mean(n_obj)) if n_obj else 0.0, "size": size,
            "filter": f"{objects} objects each" if exact_all else "not all with " + f"{objects} objects"}


def measure(run: Path, frames: Path, passes: int, device: str, detections: Path | None) -> dict[str, Any]:
    from drpose.estimator import PoseEstimator
    from pipelines.predict import find_frames, predict_folder

    t0 = time.perf_counter()
    est = PoseEstimator.from_run(run, device=device)  # once, as `predict --input-dir` does
    load_seconds = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:  # warm-up on one frame: first-call allocations, lazy imports
        one, first = Path(tmp) / "in", find_frames(frames)[0]
        for kind in ("color", "depth"):
            (one / kind).mkdir(parents=True)
            for p in getattr(first, kind):
                shutil.copyfile(p, one / kind / p.name)
        predict_folder(run, one, Path(tmp) / "out", estimator=est, progress=False,
                       detections=None if detections is None else _one_frame_detections(detections, first.stem,
                                                                                         Path(tmp)))
    runs = []
    for _ in range(passes):
        with tempfile.TemporaryDirectory() as tmp:
            runs.append(predict_folder(run, frames, Path(tmp) / "out", estimator=est, progress=True,
                                       detections=detections))
    if not all(r["predicted"] for r in runs):
        first = runs[0]["failures"][0]["error"] if runs[0]["failures"] else "no frames"
        raise SystemExit(f"error: {frames}: no frame could be predicted (first: {first})")
    fps = [r["frames_per_second"] for r in runs]
    med = runs[int(np.argsort(fps)[len(fps) // 2])]
    return {"passes": passes, "frames_per_second": fps, "median": med, "device": str(est.device),
            "load_seconds": load_seconds,
            "segmenter": est.segmenter is not None and detections is None}


def _one_frame_detections(path: Path, stem: str, tmp: Path) -> Path:
    """The entries of one frame of a COCO results file (the warm-up's folder holds one frame)."""
    entries = [d for d in json.loads(path.read_text()) if f"{int(d['image_id']):06d}" == stem]
    out = tmp / "one.json"
    out.write_text(json.dumps(entries))
    return out


def render(m: dict[str, Any], export: dict[str, Any] | None, run: Path, threads: int) -> str:
    s = m["median"]
    share = {k: s["step_share"].get(k) for k in STEP_ORDER if k in s["step_share"]}
    per = {k: 1e3 * s["step_seconds"][k] / max(s["predicted"], 1) for k in share}
    masks = "the run's segmenter" if m["segmenter"] else "GT masks read back as COCO `--detections`"
    what = f"{s['predicted']} frames of `{run.name}`"
    if export:
        what += (f" {export['split']} split ({export['filter']}, {export['objects_mean']:.1f} objects a frame, "
                 f"{export['size'][0]}×{export['size'][1]})")
    lines = [f"`predict --input-dir` on {what}, {machine_line()}, {threads} torch threads, {m['device']}; instances "
             f"from {masks}; median of {m['passes']} passes, networks loaded once "
             f"({m['load_seconds']:.1f} s, not counted) (`benchmarks/bench_predict.py`):", "",
             "| frames/s | ms/frame | " + " | ".join(share) + " |", "|---:|---:|" + "---:|" * len(share),
             f"| {s['frames_per_second']:.2f} | {1e3 / s['frames_per_second']:.0f} | "
             + " | ".join(f"{100 * v:.0f}% ({per[k]:.0f} ms)" for k, v in share.items()) + " |", "",
             "Steps (the predictor's own clock, `summary.json`): reading = decoding the frame's files (and "
             "detections), segmentation = the run's segmenter, points = masked pixels to points, networks = "
             "completion + deformation + registration, fitting = RANSAC-Umeyama, writing = the "
             "`predictions.jsonl` line and the overlay PNG, other = the loop's bookkeeping."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="a trained run folder (runs/<name>)")
    ap.add_argument("--frames", type=Path, required=True, help="folder of frames (filled by --export)")
    ap.add_argument("--export", type=int, default=0, help="first write this many frames of the run's split")
    ap.add_argument("--split", default="val")
    ap.add_argument("--objects", type=int, default=4, help="export frames with this many objects")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--write-readme", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_line())
    from drpose.inference import read_inference_spec

    has_segmenter = read_inference_spec(args.run).segmenter is not None and \
        (args.run / "segment" / "model.pt").is_file()
    export = None
    if args.export:
        export = export_frames(args.run, args.split, args.frames, args.export, args.objects, not has_segmenter)
        export["split"] = args.split
        print(json.dumps(export))
    det = args.frames / "detections.json"
    if not has_segmenter and not det.is_file():
        raise SystemExit(f"error: {args.run}: no segment/model.pt and no {det}: the frames need masks "
                         "(use --export N, which writes the GT masks as detections.json)")
    m = measure(args.run, args.frames, args.passes, args.device, None if has_segmenter or not det.is_file() else det)
    print(json.dumps({k: v for k, v in m.items() if k != "median"}, indent=1))
    text = render(m, export, args.run, args.threads)
    print(text)
    if args.write_readme:
        replace_block(Path(__file__).resolve().parents[1] / "README.md", "bench:predict", text)


if __name__ == "__main__":
    main()
