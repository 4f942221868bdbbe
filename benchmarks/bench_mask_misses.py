"""Where a trained run's segmenter loses object pixels (docs/networks.md, "Other objects").

    .venv/bin/python benchmarks/bench_mask_misses.py --run runs/small [--split val] [--frames 50]
        [--threads 2]

On ``--frames`` evenly spaced frames of the split, for the pixels of the run's categories
that have depth:

* **The semantic head by height**: the share of those pixels whose background probability is
  over 0.5 (the agnostic grouping leaves them out of every proposal), by height above the
  frame's table plane (:func:`drpose.models.segmentation.plane.frame_height`), per category, and
  the same share for the pixels of no object (the table: it should be ~1).
* **The masks by height within the object**: each GT instance's best-IoU detection (IoU >= 0.5,
  any class), as proposed by the net (class-agnostic grouping) and as finally output (the
  classifier's names and its mask head when the run has them); the share of the instance's
  pixels missing from it, by fifth of the instance's visible NOCS height (NOCS y, the
  categories' up axis: fifth 1 is the lowest).

Prints markdown tables and the machine line.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.readme import machine_line, run_problem  # noqa: E402

HEIGHT_EDGES = (0.003, 0.006, 0.01, 0.015, 0.02, 0.03, 0.05)  # metres above the table plane
BANDS = 5


def height_bins(height: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W) int bin 0..len(HEIGHT_EDGES) (bin 0: under 3 mm, the last: over 5 cm)."""
    return np.digitize(height, HEIGHT_EDGES)


def nocs_bands(nocs_y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Fifth (0..4) of the instance's visible NOCS height of each pixel: (H, W) int, meaningful on ``mask``."""
    y = nocs_y[mask]
    rel = (nocs_y - y.min()) / max(float(y.max() - y.min()), 1e-6)
    return np.clip((rel * BANDS).astype(int), 0, BANDS - 1)


def best_match(masks: np.ndarray, gt: np.ndarray) -> int:
    """Index of the mask of ``masks`` (N, H, W) with the highest IoU >= 0.5 with ``gt`` (H, W), or -1."""
    if len(masks) == 0:
        return -1
    inter = (masks & gt).sum(axis=(1, 2))
    iou = inter / np.maximum((masks | gt).sum(axis=(1, 2)), 1)
    j = int(np.argmax(iou))
    return j if iou[j] >= 0.5 else -1


def proposals_and_background(seg, color: np.ndarray, depth: np.ndarray):
    """One forward pass of the segmenter's net: its class-agnostic proposals (what
    :meth:`Segmenter.__call__` hands the classifier) and its background probability at the
    frame's resolution, (H, W) float."""
    from drpose.models.segmentation.net import upsample_output
    from drpose.models.segmentation.postprocess import instances_from_output, network_inputs

    cfg = seg.net.config
    c, d, (H, W) = network_inputs(color, depth, seg.frame_scale(*depth.shape), cfg.inputs)
    with torch.inference_mode():
        out = seg.net.eval()(c, d)
    kw = {**cfg.postprocess_defaults(), "score_threshold": seg.spec.score_threshold}
    proposals = instances_from_output(out, (H, W), agnostic=True, other=cfg.other_class, **kw)[0]
    return proposals, upsample_output(out, (H, W)).semantic.float().softmax(dim=1)[0, 0].numpy()


def measure(run: Path, split: str, frames: int) -> dict:
    from drpose.data import FrameDataset
    from drpose.inference import read_inference_spec
    from drpose.models.segmentation.plane import frame_height
    from drpose.segmenter import Segmenter

    spec = read_inference_spec(run)
    seg = Segmenter.from_checkpoint(run / "segment" / "model.pt", spec.categories, spec.segmenter)
    ds = FrameDataset(run / "data" / split, load_color=True, load_nocs=True)
    names = {int(c["id"]): c["name"] for c in ds.categories}
    nh = len(HEIGHT_EDGES) + 1
    sem = {}  # category -> (2, nh) [background-called, all]
    miss = {"proposal": {}, "output": {}}  # kind -> category -> (2, BANDS) [missing, all]
    found = {"proposal": {}, "output": {}}  # kind -> category -> [matched, instances]
    picks = np.unique(np.linspace(0, len(ds) - 1, min(frames, len(ds))).round().astype(int))
    for i in picks:
        fr = ds[int(i)]
        color, depth, mask = fr["color"].numpy(), fr["depth"].numpy(), fr["mask"].numpy()
        nocs_y = fr["nocs"].numpy()[..., 1]
        proposals, p_bg = proposals_and_background(seg, color, depth)
        hb = height_bins(frame_height(torch.from_numpy(depth)).numpy())
        table = (mask == 0) & (depth > 0)
        t = sem.setdefault("(no object)", np.zeros((2, nh)))
        np.add.at(t[0], hb[table], p_bg[table] > 0.5)
        np.add.at(t[1], hb[table], 1)
        outputs = seg.classify(proposals, color, depth, score_threshold=seg.spec.score_threshold) \
            if seg.classifier is not None else seg(color, depth)
        inst = fr["instances"]
        for k, c in zip(inst["index"].tolist(), inst["category"].tolist()):
            name = names.get(int(c))
            gt = (mask == k) & (depth > 0)
            if name not in spec.categories or gt.sum() < 64:
                continue
            a = sem.setdefault(name, np.zeros((2, nh)))
            np.add.at(a[0], hb[gt], p_bg[gt] > 0.5)
            np.add.at(a[1], hb[gt], 1)
            band = nocs_bands(nocs_y, gt)
            for kind, det in (("proposal", proposals), ("output", outputs)):
                f = found[kind].setdefault(name, [0, 0])
                f[1] += 1
                j = best_match(det.masks, gt)
                if j < 0:
                    continue
                f[0] += 1
                m = miss[kind].setdefault(name, np.zeros((2, BANDS)))
                m[0] += np.bincount(band[gt & ~det.masks[j]], minlength=BANDS)
                m[1] += np.bincount(band[gt], minlength=BANDS)
    ds.close()
    return {"frames": len(picks), "semantic": sem, "miss": miss, "found": found}


def report(res: dict, run: Path, split: str) -> str:
    edges = ["< 3 mm"] + [f"{a * 1000:g}-{b * 1000:g} mm" for a, b in zip(HEIGHT_EDGES, HEIGHT_EDGES[1:])] + ["> 5 cm"]
    lines = [f"Run `{run}`, split `{split}`, {res['frames']} frames; {machine_line()}.", "",
             "Share of the pixels the semantic head calls background (p_bg > 0.5), by height above the table plane:",
             "", "| category | " + " | ".join(edges) + " |", "|---|" + "---:|" * len(edges)]
    for c, a in sorted(res["semantic"].items()):
        lines.append(f"| {c} | " + " | ".join(f"{v:.2f}" if n else "–" for v, n in zip(a[0] / np.maximum(a[1], 1), a[1]))
                     + " |")
    for kind in ("proposal", "output"):
        lines += ["", f"Share of a matched instance's pixels missing from its {kind} mask, by fifth of its NOCS "
                  "height (1 = lowest), and instances matched at IoU >= 0.5:", "",
                  "| category | " + " | ".join(str(b + 1) for b in range(BANDS)) + " | matched |",
                  "|---|" + "---:|" * (BANDS + 1)]
        for c, m in sorted(res["miss"][kind].items()):
            f = res["found"][kind][c]
            lines.append(f"| {c} | " + " | ".join(f"{v:.2f}" for v in m[0] / np.maximum(m[1], 1))
                         + f" | {f[0]}/{f[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    problem = run_problem(a.run, a.split, "segment/model.pt", "run the segment stage first")
    if problem:
        print(problem, file=sys.stderr)
        return 2
    print(report(measure(a.run, a.split, a.frames), a.run, a.split))
    return 0


if __name__ == "__main__":
    sys.exit(main())
