"""``drpose-data inspect``: statistics and picture montages of a rendered dataset.

Each shard's sha256 is compared with dataset.json's before it is opened, so a changed file
is named instead of drawn. Statistics come from the per-instance tables of every shard;
montages are drawn for up to ``max_frames`` frames spread evenly over the dataset, one
PNG per frame: colour | depth | mask | NOCS | colour with 3D boxes and axes.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datagen.validate import DatasetError, load_manifest

__all__ = ["InspectReport", "frame_montage", "inspect_dataset", "pick_frames"]

PANELS = ("colour", "depth", "mask", "NOCS", "poses")
MONTAGE_GAP = 2


@dataclass
class InspectReport:
    """Outcome of :func:`inspect_dataset`; ``stats`` is what summary.json holds."""

    root: Path
    out: Path
    stats: dict[str, Any] = field(default_factory=dict)
    montages: list[Path] = field(default_factory=list)

    def summary(self) -> str:
        s = self.stats
        ipf = s["instances_per_frame"]
        lines = [
            f"{self.root}: split {s['split']}, {s['num_frames']} frames in {s['num_shards']} shards, "
            f"{s['image_size'][0]}x{s['image_size'][1]} px, {s['num_instances']} instances",
            f"instances per frame: min {ipf['min']}, mean {ipf['mean']:.2f}, max {ipf['max']}",
            "",
            f"{'category':<14}{'inst':>7}{'frames':>8}{'vis px min':>11}{'median':>8}{'mean':>8}{'max':>8}"
            f"{'zero':>6}{'diag m':>8}{'dist m':>8}",
        ]
        for name, c in s["categories"].items():
            v = c["visible_pixels"]
            if c["instances"] == 0:
                lines.append(f"{name:<14}{0:>7}{0:>8}{'-':>11}{'-':>8}{'-':>8}{'-':>8}{'-':>6}{'-':>8}{'-':>8}")
                continue
            lines.append(
                f"{name:<14}{c['instances']:>7}{c['frames']:>8}{v['min']:>11}{v['median']:>8.0f}{v['mean']:>8.0f}"
                f"{v['max']:>8}{v['zero']:>6}{c['scale_m']['mean']:>8.3f}{c['distance_m']['mean']:>8.3f}"
            )
        hv = s["mug_handle_visible"]
        if hv["instances"]:
            lines.append(f"\nmug handle visible: {hv['visible']}/{hv['instances']} ({hv['fraction'] * 100:.1f} %)")
        lines.append(f"\n{len(self.montages)} montage(s) ({' | '.join(PANELS)}) and summary.json in {self.out}")
        return "\n".join(lines)


def pick_frames(num_frames: int, max_frames: int) -> np.ndarray:
    """Up to ``max_frames`` global frame indices spread evenly, first and last included.

    Returns:
        (K,) sorted unique int64, K = min(num_frames, max_frames).
    """
    if max_frames < 0:
        raise ValueError(f"max_frames must be >= 0, got {max_frames}")
    k = min(num_frames, max_frames)
    if k == 0:
        return np.zeros(0, np.int64)
    return np.unique(np.round(np.linspace(0, num_frames - 1, k)).astype(np.int64))


def frame_montage(
    color: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    nocs: np.ndarray,
    K: np.ndarray,
    poses: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray]],
    *,
    titles: bool = True,
) -> np.ndarray:
    """The five panels of one frame side by side.

    Args:
        color: (H, W, 3) uint8. depth: (H, W) any unit, 0 = none. mask: (H, W) uint8.
        nocs: (H, W, 3) float. K: (3, 3).
        poses: per instance (k, s, R (3,3), t (3,), size (3,)); each box takes its
            instance's mask colour.

    Returns:
        (H, 5 W + 4 * MONTAGE_GAP, 3) uint8.
    """
    from drpose import viz

    kmax = max([int(mask.max()) if mask.size else 0] + [k for k, *_ in poses])
    palette = viz.instance_colors(kmax)
    boxes = np.asarray(color, np.uint8)
    for k, s, R, t, size in poses:
        boxes = viz.draw_pose(boxes, K, s, R, t, size, color=tuple(int(c) for c in palette[k - 1]))
    panels = [color, viz.depth_to_rgb(depth), viz.mask_to_rgb(mask), viz.nocs_to_rgb(nocs, mask), boxes]
    return viz.montage(panels, gap=MONTAGE_GAP, titles=PANELS if titles else None)


def _stats(values: np.ndarray, integer: bool = False) -> dict[str, Any]:
    if len(values) == 0:
        return {"min": None, "median": None, "mean": None, "max": None}
    cast = int if integer else float
    return {
        "min": cast(values.min()),
        "median": float(np.median(values)),
        "mean": float(values.mean()),
        "max": cast(values.max()),
    }


def _read_tables(h) -> dict[str, np.ndarray]:
    g = h["instances"]
    return {
        "frame": g["frame"][()].astype(np.int64),
        "index": g["index"][()].astype(np.int64),
        "category": g["category"][()].astype(np.int64),
        "R": g["R"][()],
        "t": g["t"][()],
        "s": g["s"][()],
        "size": g["size"][()],
        "handle_visible": g["handle_visible"][()].astype(bool),
        "visible_pixels": g["visible_pixels"][()].astype(np.int64),
    }


def inspect_dataset(root: Path, out: Path | None = None, max_frames: int = 16, progress: bool = True) -> InspectReport:
    """Summarise a dataset and draw montages.

    Args:
        root: dataset directory (dataset.json + shards).
        out: output folder (default ``root/inspect``); gets ``frame-NNNNNN.png`` per
            picked frame and ``summary.json``.
        max_frames: montages to draw (spread evenly; 0 = none).
        progress: tqdm bar on stderr while drawing.

    Returns:
        InspectReport with the statistics (also in summary.json) and montage paths.

    Raises:
        DatasetError: dataset.json missing/invalid or of another format or version, a shard
            whose sha256 differs from dataset.json's (checked before it is opened), or a shard
            that cannot be read (run ``drpose-data validate`` for a full diagnosis).
        ValueError: max_frames < 0.
    """
    import h5py
    from PIL import Image
    from tqdm import tqdm

    from drpose.data.format import sha256_file
    from drpose.utils.io import atomic_path, write_json_atomic

    root = Path(root)
    meta = load_manifest(root, check_format=True)
    try:
        cats = [c["name"] for c in meta["categories"]]
        shards = meta["shards"]
        num_frames = int(meta["num_frames"])
        W, H = meta["image_size"]
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{root / 'dataset.json'}: malformed ({e}); run drpose-data validate") from None
    picks = set(pick_frames(sum(int(s["frames"]) for s in shards), max_frames).tolist())
    out = root / "inspect" if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)

    names = cats + ["distractor"]
    per_cat: dict[str, dict[str, list]] = {n: {"vis": [], "frames": set(), "scale": [], "dist": []} for n in names}
    inst_per_frame: list[int] = []
    mug_total = mug_visible = 0
    montages: list[Path] = []
    bar = tqdm(total=len(picks), desc="inspect", unit="frame", disable=not progress, file=sys.stderr)
    try:
        for entry in shards:
            name = entry["file"]
            try:
                # Pictures of a changed file would look plausible: compare the digest first.
                if sha256_file(root / name) != entry.get("sha256"):
                    raise DatasetError(f"{root / name}: sha256 does not match dataset.json (the file changed after "
                                       "it was written); run drpose-data validate and re-render it")
                with h5py.File(root / name, "r") as h:
                    tab = _read_tables(h)
                    first, n = int(entry["first_frame"]), int(entry["frames"])
                    inst_per_frame += np.bincount(tab["frame"], minlength=n)[:n].tolist()
                    for j, c in enumerate(tab["category"]):
                        cname = names[c - 1] if 1 <= c <= len(cats) else "distractor"
                        d = per_cat[cname]
                        d["vis"].append(tab["visible_pixels"][j])
                        d["frames"].add(first + int(tab["frame"][j]))
                        d["scale"].append(tab["s"][j])
                        d["dist"].append(float(np.linalg.norm(tab["t"][j])))
                        if cname == "mug":
                            mug_total += 1
                            mug_visible += bool(tab["handle_visible"][j])
                    K = np.asarray(h.attrs["K"], np.float64)
                    for i in range(n):
                        g = first + i
                        if g not in picks:
                            continue
                        rows = np.nonzero(tab["frame"] == i)[0]
                        poses = [
                            (int(tab["index"][j]), float(tab["s"][j]), tab["R"][j], tab["t"][j], tab["size"][j])
                            for j in rows
                        ]
                        px = {}
                        for key in ("color", "depth", "mask", "nocs"):
                            try:
                                px[key] = h[key][i]
                            except OSError as e:  # format 2: a chunk failed its fletcher32 checksum
                                raise DatasetError(f"{root / name}: cannot read '{key}' of frame {i} ({e}); run "
                                                   "drpose-data validate and re-render it") from None
                        img = frame_montage(px["color"], px["depth"], px["mask"], px["nocs"].astype(np.float32), K,
                                            poses)
                        path = out / f"frame-{g:06d}.png"
                        with atomic_path(path, suffix=".png") as tmp:
                            Image.fromarray(img).save(tmp, format="PNG")
                        montages.append(path)
                        bar.update(1)
            except DatasetError:
                raise
            except (OSError, KeyError, ValueError, IndexError) as e:
                raise DatasetError(f"{root / name}: cannot read ({type(e).__name__}: {e}); run drpose-data validate") from None
    finally:
        bar.close()

    ipf = np.asarray(inst_per_frame, np.int64)
    hist = np.bincount(ipf) if len(ipf) else np.zeros(0, np.int64)
    cat_stats = {}
    for n in names:
        d = per_cat[n]
        vis = np.asarray(d["vis"], np.int64)
        cat_stats[n] = {
            "instances": int(len(vis)),
            "frames": len(d["frames"]),
            "visible_pixels": {**_stats(vis, integer=True), "zero": int(np.sum(vis == 0))},
            "scale_m": _stats(np.asarray(d["scale"], np.float64)),
            "distance_m": _stats(np.asarray(d["dist"], np.float64)),
        }
    stats = {
        "dataset": str(root),
        "format_version": meta.get("format_version"),
        "generator": meta.get("generator"),
        "split": meta.get("split"),
        "num_frames": num_frames,
        "num_shards": len(shards),
        "image_size": [int(W), int(H)],
        "num_instances": int(sum(c["instances"] for c in cat_stats.values())),
        "instances_per_frame": {
            **_stats(ipf, integer=True),
            "histogram": {str(k): int(v) for k, v in enumerate(hist) if v},
        },
        "categories": cat_stats,
        "mug_handle_visible": {
            "instances": mug_total,
            "visible": mug_visible,
            "fraction": (mug_visible / mug_total) if mug_total else None,
        },
        "skipped_meshes": len(meta.get("skipped_meshes", []) or []),
        "montages": [p.name for p in montages],
        "montage_panels": list(PANELS),
    }
    write_json_atomic(out / "summary.json", json.loads(json.dumps(stats)))
    return InspectReport(root=root, out=out, stats=stats, montages=montages)
