"""Export a drpose-shards dataset as COCO instance segmentation (docs/datagen.md, "COCO export").

``export_coco(dataset_dir, out)`` writes, for global frame f of the dataset's split:

    <out>/images/<f:06d>.png      the colour frame (RGB, 8 bit)
    <out>/depth/<f:06d>.png       with depth=True: the stored depth, uint16 millimetres
    <out>/instances.json          COCO "instances": images, annotations, categories

so that any COCO detector trains on drpose's frames. Image ``id`` = f, ``file_name`` relative to
``images/``; each image record also holds the frame's ``intrinsics`` K (3x3, pixels, NOCS
convention: pixel centres at integers, docs/shard-format.md), ``depth_unit`` and, with depth,
``depth_file`` (relative to ``<out>``). One annotation per instance of a dataset category with
at least one mask pixel: an RLE of ``mask == k`` (``drpose.eval.coco``), its pixel ``area`` and
``bbox`` [x, y, w, h], ``iscrowd`` 0, plus ``instance_index`` (k in the shard's mask) and
``model``. Category ids are the dataset's (1..C, in dataset.json order). Distractors (category
0) get no annotation: to a detector they are background, as to the segment stage.
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

__all__ = ["CocoExportSummary", "export_coco", "INSTANCES_FILE"]

INSTANCES_FILE = "instances.json"
IMAGES_DIR, DEPTH_DIR = "images", "depth"


@dataclass
class CocoExportSummary:
    """What :func:`export_coco` wrote."""

    out: Path
    split: str
    images: int = 0
    annotations: int = 0
    distractors: int = 0  # instance rows of category 0, not exported
    empty: int = 0  # instance rows whose mask has no pixel, not exported
    depth: bool = False
    seconds: float = 0.0

    def summary(self) -> str:
        return (f"{self.out}: {self.images} images, {self.annotations} annotations of split {self.split}"
                + (" (with depth)" if self.depth else "")
                + f"; not exported: {self.distractors} distractor(s), {self.empty} empty mask(s)")


def _category_names(meta: dict, where: Path) -> list[str]:
    """The dataset's category names, checked to be numbered 1..C in order (COCO ids = dataset ids)."""
    cats = meta.get("categories")
    if not isinstance(cats, list) or not cats:
        raise ValueError(f"{where}: 'categories' must be a non-empty list")
    ids = [c.get("id") if isinstance(c, dict) else None for c in cats]
    if ids != list(range(1, len(cats) + 1)):
        raise ValueError(f"{where}: category ids {ids} must be 1..{len(cats)} in order")
    return [str(c["name"]) for c in cats]


def _prepare_out(out: Path, overwrite: bool) -> None:
    """Refuse an earlier export in ``out``; with ``overwrite`` remove it first (no stale image survives)."""
    old = [p for p in (out / INSTANCES_FILE, out / IMAGES_DIR, out / DEPTH_DIR) if p.exists()]
    if old and not overwrite:
        raise FileExistsError(f"{out}: already holds a COCO export ({', '.join(p.name for p in old)}); "
                              "pass --overwrite to replace it")
    for p in old:
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def _frames(ds, out: Path, depth: bool, summary: CocoExportSummary, extras: list, bar) -> Iterator:
    """One GtFrame per dataset frame, writing its PNGs on the way; ``extras`` collects per image
    (its drpose keys, its annotations' drpose keys)."""
    from datagen.nocs_format import write_png
    from drpose.eval.coco import GtFrame

    units = {s.path.name: float(s.depth_unit) for s in ds.index.shards}
    for i in range(len(ds)):
        item = ds[i]
        unit = units[item["shard"]]
        f = int(item["frame_index"])
        mask = item["mask"].numpy()
        h, w = mask.shape
        inst = item["instances"]
        cats = inst["category"].numpy()
        ks = inst["index"].numpy()
        models = inst["model"]
        keep = []
        for j, (k, c) in enumerate(zip(ks, cats)):
            if c <= 0:
                summary.distractors += 1
            elif not (mask == k).any():
                summary.empty += 1
            else:
                keep.append(j)
        name = f"{f:06d}.png"
        write_png(out / IMAGES_DIR / name, item["color"].numpy())
        image = {"intrinsics": item["K"].numpy().tolist(), "depth_unit": unit, "shard": item["shard"],
                 "shard_frame": int(item["shard_frame"])}
        if depth:
            # depth is read as float32 metres (stored mm x 0.001): rounding recovers the stored mm exactly
            mm = np.round(item["depth"].numpy().astype(np.float64) / unit)
            write_png(out / DEPTH_DIR / name, mm.astype(np.uint16))
            image["depth_file"] = f"{DEPTH_DIR}/{name}"
        extras.append((image, [{"instance_index": int(ks[j]), "model": str(models[j])} for j in keep]))
        summary.images += 1
        if bar is not None:
            bar.update(1)
        masks = np.stack([mask == ks[j] for j in keep]) if keep else np.zeros((0, h, w), bool)
        yield GtFrame(image_id=f, height=h, width=w, file_name=name, masks=masks,
                      category_ids=cats[keep].astype(np.int64))


def export_coco(dataset_dir: str | Path, out: str | Path, *, depth: bool = False, overwrite: bool = False,
                progress: bool = False, log: Optional[Callable[[str], None]] = None) -> CocoExportSummary:
    """Write the dataset at ``dataset_dir`` (one split) as COCO instances under ``out``.

    Every listed shard is checked against its SHA-256 first. ``depth``: also write the depth
    PNGs. ``overwrite``: replace an earlier export in ``out``. An incomplete dataset (partitions
    pending) exports the shards present, with one ``log`` line.

    Raises:
        ShardFormatError (a ValueError) naming the file: no dataset, another format, a missing
            or changed shard. ValueError: categories not numbered 1..C. FileExistsError: an earlier
            export in ``out`` without ``overwrite``. OSError naming the file it could not write.
    """
    from drpose.data import FrameDataset, verify_shards
    from drpose.data.format import MANIFEST, read_manifest
    from drpose.eval.coco import coco_ground_truth, write_coco

    t0 = time.perf_counter()
    log = log or (lambda msg: None)
    dataset_dir, out = Path(dataset_dir), Path(out)
    meta = read_manifest(dataset_dir)  # refuses another format or version, names the file
    names = _category_names(meta, dataset_dir / MANIFEST)
    if not meta.get("complete", False):
        log(f"{dataset_dir}: dataset is incomplete; exporting the shards present")
    verify_shards(dataset_dir, progress=progress)  # a changed shard is never exported without a word
    ds = FrameDataset(dataset_dir, include_distractors=True, load_color=True)
    summary = CocoExportSummary(out=out, split=str(meta.get("split", "")), depth=depth)
    _prepare_out(out, overwrite)
    extras: list[tuple[dict, list[dict]]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(ds), unit="frame", desc=f"export-coco {summary.split}", dynamic_ncols=True)
    try:
        gt = coco_ground_truth(_frames(ds, out, depth, summary, extras, bar), names)
    finally:
        ds.close()
        if bar is not None:
            bar.close()
    # coco_ground_truth keeps images and (non-empty) annotations in frame order: attach drpose's keys
    anns = iter(gt["annotations"])
    for image, (extra, ann_extras) in zip(gt["images"], extras):
        image.update(extra)
        for e in ann_extras:
            next(anns).update(e)
    gt["info"].update({"description": "drpose synthetic frames (drpose-data export-coco)",
                       "source": str(dataset_dir.resolve()), "split": summary.split,
                       "generator": str(meta.get("generator", ""))})
    write_coco(out / INSTANCES_FILE, gt)
    summary.annotations = len(gt["annotations"])
    summary.seconds = time.perf_counter() - t0
    return summary
