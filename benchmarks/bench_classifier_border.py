"""How the instance classifier names objects cut by the frame's border (docs/networks.md,
"Instance classifier").

    .venv/bin/python benchmarks/bench_classifier_border.py --run runs/small [--split val]
        [--png FILE] [--threads 2]

Every ground-truth instance of the run's categories in the split (at least the classifier's
``min_pixels``), cropped as the segment stage validates the classifier (its un-augmented
:class:`drpose.data.crops.InstanceCropDataset` crop around the GT mask), is named by the run's
``segment/classifier.pt``; the accuracy is split by whether the instance's mask touches the
frame's border (its crop is then padded: the classifier sees part of the object). ``--png``
draws the first 24 instances of ``--category`` (default bottle) named wrong: each crop's colour
(outside the mask darkened) beside its height channel.

Prints a markdown table and the machine line.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.readme import machine_line, run_problem  # noqa: E402

BATCH = 64


def touches_border(mask: np.ndarray) -> bool:
    """Whether an (H, W) bool mask has a pixel in the frame's first or last row or column."""
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def classify(run: Path, split: str) -> dict[str, Any]:
    """Per GT crop of ``split``: ``label``, ``pred`` (0-based; C = background), ``border``
    (bool), ``area`` (mask pixels) arrays, the ``categories``, and the dataset (``ds``, open:
    the caller closes it) and classifier (``net``) used."""
    import h5py

    from drpose.data.crops import InstanceCropDataset
    from drpose.data.frame_cache import FrameCache
    from drpose.models import MODEL_REGISTRY, build_from_checkpoint
    from pipelines.config import load_pipeline_config

    cfg = load_pipeline_config(run / "config.yaml")
    net, ck = build_from_checkpoint(run / "segment" / "classifier.pt", MODEL_REGISTRY, "cpu", kind="crop_classifier")
    net.eval()
    c, names = net.config, list(ck["extra"]["categories"])
    ds = InstanceCropDataset([run / "data" / split], names, crop_size=c.crop_size, margin=c.margin, augment=False,
                             seed=cfg.seed, min_pixels=cfg.segment.classifier.min_pixels, use_height=c.use_height,
                             depth_scale=c.depth_scale, height_scale=c.height_scale, frame_channel=c.frame_channel)
    preds = []
    with torch.inference_mode():
        for k in range(0, len(ds), BATCH):
            x = torch.stack([ds[i]["crop"] for i in range(k, min(k + BATCH, len(ds)))])
            preds.append(net(x).argmax(-1))
    # the samples come in shard and frame order: one file open per shard, one frame's mask held,
    # read by the shards' own (checksummed) reader
    border, area, reader = [], [], FrameCache(0)
    f = shard = frame = mask = None
    try:
        for i in range(len(ds)):
            d = ds.describe(i)
            if d["shard"] != shard:
                if f is not None:
                    f.close()
                f, shard, frame = h5py.File(d["shard"], "r"), d["shard"], None
            if d["frame"] != frame:
                mask, frame = reader.read(f, Path(shard), "mask", d["frame"]), d["frame"]
            m = mask == d["instance"]
            border.append(touches_border(m))
            area.append(int(m.sum()))
    finally:
        if f is not None:
            f.close()
    return {"categories": names, "label": ds.labels, "pred": torch.cat(preds).numpy() if preds else np.zeros(0, int),
            "border": np.array(border, bool), "area": np.array(area, np.int64), "ds": ds, "net": net}


def border_table(res: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per category: instances and accuracy at the border and inside the frame, and the commonest
    wrong name of each group."""
    out = {}
    names = res["categories"]
    lab, pred, border = res["label"], res["pred"], res["border"]
    for j, name in enumerate(names):
        row = {}
        for where, sel in (("border", border), ("inside", ~border)):
            m = (lab == j) & sel
            wrong = pred[m][pred[m] != j]
            common = np.bincount(wrong, minlength=len(names) + 1).argmax() if wrong.size else None
            row[where] = {"n": int(m.sum()), "accuracy": float((pred[m] == j).mean()) if m.any() else None,
                          "commonest_wrong": None if common is None else (names + ["background"])[int(common)]}
        out[name] = row
    return out


def report(res: dict[str, Any], run: Path, split: str) -> str:
    def pct(v: Any) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}"

    t = border_table(res)
    lines = [f"Machine: {machine_line()}. The instance classifier of `{run}` on the GT crops of `{split}` "
             "(un-augmented, as the segment stage validates it), by whether the instance touches the frame's border:",
             "", "| category | at the border: n | accuracy (%) | commonest wrong | inside: n | accuracy (%) | "
             "commonest wrong |", "|---|---:|---:|---|---:|---:|---|"]
    for name, row in t.items():
        b, i = row["border"], row["inside"]
        lines.append(f"| {name} | {b['n']} | {pct(b['accuracy'])} | {b['commonest_wrong'] or '—'} | {i['n']} | "
                     f"{pct(i['accuracy'])} | {i['commonest_wrong'] or '—'} |")
    lab, pred, border = res["label"], res["pred"], res["border"]
    lines += ["", f"All: {border.mean() * 100:.1f} % of {len(lab)} instances touch the border; accuracy "
              f"{pct((pred[border] == lab[border]).mean() if border.any() else None)} % there, "
              f"{pct((pred[~border] == lab[~border]).mean() if (~border).any() else None)} % inside."]
    return "\n".join(lines)


def draw_wrong(res: dict[str, Any], category: str, path: Path, n: int = 24) -> int:
    """PNG of the first ``n`` crops of ``category`` named wrong (colour, outside the mask
    darkened, beside the height channel), 4 a row; returns how many were drawn."""
    from PIL import Image

    from drpose.models.segmentation.net import RGB_MEAN, RGB_STD

    j = res["categories"].index(category)
    idx = np.flatnonzero((res["label"] == j) & (res["pred"] != j))[:n]
    mean, std = np.array(RGB_MEAN)[:, None, None], np.array(RGB_STD)[:, None, None]
    tiles = []
    for i in idx:
        s = res["ds"][int(i)]["crop"].numpy()
        rgb = np.clip((s[:3] * std + mean) * 255, 0, 255).astype(np.uint8).transpose(1, 2, 0)
        rgb[s[4] < 0.5] //= 3
        h = s[5] if res["net"].config.use_height else np.zeros_like(s[4])  # (channel 5 may be the in-frame one)
        hv = np.clip(h / max(float(h.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
        tiles.append(np.concatenate([rgb, np.repeat(hv[..., None], 3, 2)], 1))
    if not tiles:
        return 0
    while len(tiles) % 4:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate([np.concatenate(tiles[k:k + 4], 1) for k in range(0, len(tiles), 4)], 0)
    Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST).save(path)
    return len(idx)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--png", type=Path, default=None, help="draw the crops of --category named wrong")
    ap.add_argument("--category", default="bottle")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    problem = run_problem(a.run, a.split, "segment/classifier.pt", "run the segment stage with its classifier")
    if problem:
        print(problem, file=sys.stderr)
        return 2
    res = classify(a.run, a.split)
    try:
        if a.category not in res["categories"]:
            print(f"error: --category {a.category}: not one of the run's {res['categories']}", file=sys.stderr)
            return 2
        print(report(res, a.run, a.split))
        if a.png is not None:
            print(f"\n{draw_wrong(res, a.category, a.png)} crops of {a.category} named wrong drawn in {a.png}")
    finally:
        res["ds"].close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
