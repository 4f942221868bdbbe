"""Detections from other tools: COCO results JSON -> per-frame masks, category ids and scores.

Instance segmenters (Mask R-CNN / detectron2, YOLO-seg, SAM with a classifier) write their
detections in the COCO results format (https://cocodataset.org/#format-results): a list of
``{"image_id", "category_id", "score", "segmentation", "bbox"}``. This module reads such a
file for ``drpose-pipeline predict --detections`` and ``evaluate.masks``
(docs/inference.md, "Detections"):

* the image: ``image_id`` (an integer, or a string), or ``file_name`` (its stem, with a
  trailing ``_color`` dropped, names the frame). A file may also be an object
  ``{"images": [{"id", "file_name"}], "annotations": [...], "categories": [...]}``; its
  ``images`` then resolve ``image_id`` to a file name.
* the category: ``category_name``, or ``category_id`` = k, the k-th of the run's categories
  (1-based, as drpose's own ``detections.json``) or, when the file has ``categories``, the
  name that table gives the id. Names the run does not have are an error listing the run's.
* ``score`` in [0, 1]; in a COCO instances file (an object with ``images`` and ``categories``,
  e.g. ``drpose-data export-coco``'s ``instances.json``) an annotation without one counts as 1, and
  crowd regions (``iscrowd`` 1) are left out;
* ``segmentation``: an RLE (compressed or uncompressed counts, checked as
  :mod:`drpose.eval.coco` checks them) or polygons ``[[x1, y1, x2, y2, ...], ...]``, decoded
  by pycocotools. An RLE whose size differs from the frame's is an error naming both.

Every problem is a :class:`DetectionsError` naming the file and the entry (``dets.json[3]``).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Hashable, Mapping, Optional, Sequence

import numpy as np
from pycocotools import mask as mask_utils

from drpose.eval.coco import CocoFormatError, _check_rle, load_coco

__all__ = ["DetectionsError", "Detection", "FrameDetections", "CocoDetections", "read_coco_detections",
           "decode_detections", "image_stem"]


class DetectionsError(ValueError):
    """A detections file or entry is malformed or does not fit the frames; names file and entry."""


@dataclass(frozen=True)
class Detection:
    """One checked entry: ``category_id`` 1-based into the run's categories; ``segmentation`` a
    checked compressed RLE dict or a list of polygons; ``image`` the id or file stem it names."""

    where: str
    image_id: Optional[Hashable]
    file_stem: Optional[str]
    category_id: int
    score: float
    segmentation: Any


@dataclass
class FrameDetections:
    """One frame's detections: masks (N, H, W) bool, class_ids (N,) int64 1-based, scores (N,) float64."""

    masks: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(len(self.class_ids))


def image_stem(name: str) -> str:
    """Frame name of an image file name: its stem without a trailing ``_color`` ('000012_color.png' -> '000012')."""
    stem = Path(str(name)).stem
    return stem[: -len("_color")] if stem.endswith("_color") and len(stem) > len("_color") else stem


def _list_names(names: Sequence[str], n: int = 6) -> str:
    names = list(names)
    return ", ".join(names[:n]) + (f", ... ({len(names)} in all)" if len(names) > n else "")


def _category(d: Mapping, where: str, categories: Sequence[str], table: Optional[Mapping[int, str]]) -> int:
    """1-based id into ``categories`` of an entry's category_name / category_id."""
    run = f"the run's categories: {', '.join(categories)}"
    name = None
    if "category_name" in d:
        name = d["category_name"]
        if not isinstance(name, str):
            raise DetectionsError(f"{where}: category_name must be a string, got {name!r}")
    if "category_id" in d:
        cid = d["category_id"]
        if isinstance(cid, bool) or not isinstance(cid, int):
            raise DetectionsError(f"{where}: category_id must be an integer, got {cid!r}")
        if table is not None:
            if cid not in table:
                raise DetectionsError(f"{where}: category_id {cid} is not in the file's 'categories'")
            by_id = table[cid]
        elif 1 <= cid <= len(categories):
            by_id = categories[cid - 1]
        else:
            raise DetectionsError(f"{where}: category_id {cid} is outside 1..{len(categories)} ({run}, in id "
                                  "order; or give category_name)")
        if name is not None and name != by_id:
            raise DetectionsError(f"{where}: category_id {cid} is {by_id!r} but category_name is {name!r}")
        name = by_id
    if name is None:
        raise DetectionsError(f"{where}: needs 'category_id' or 'category_name'")
    if name not in categories:
        raise DetectionsError(f"{where}: category {name!r} is not a category of the run ({run})")
    return list(categories).index(name) + 1


def _segmentation(seg: Any, where: str) -> Any:
    if isinstance(seg, Mapping):
        try:
            return _check_rle(seg, f"{where}.segmentation")
        except CocoFormatError as e:
            raise DetectionsError(str(e)) from None
    if isinstance(seg, list) and seg and all(isinstance(p, list) for p in seg):
        for j, p in enumerate(seg):
            if len(p) < 6 or len(p) % 2 or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in p):
                raise DetectionsError(f"{where}.segmentation[{j}]: a polygon is [x1, y1, x2, y2, x3, y3, ...] "
                                      "(at least 3 points, finite numbers)")
        return [[float(v) for v in p] for p in seg]
    raise DetectionsError(f"{where}: 'segmentation' must be an RLE {{'size': [H, W], 'counts': ...}} or a list "
                          "of polygons" + (" (box-only detections give no object pixels)" if seg is None else ""))


def _entry(d: Any, where: str, categories: Sequence[str], table: Optional[Mapping[int, str]],
           images: Optional[Mapping[Hashable, str]], default_score: Optional[float] = None) -> Detection:
    """A checked :class:`Detection`; ``default_score`` is the score of an entry without one
    (ground-truth annotations: 1; None: ``score`` is required, as in COCO results)."""
    if not isinstance(d, Mapping):
        raise DetectionsError(f"{where}: expected a detection object, got {type(d).__name__}")
    for k in ("score", "segmentation"):
        if k not in d and not (k == "score" and default_score is not None):
            raise DetectionsError(f"{where}: missing '{k}' (COCO results: image_id, category_id, score, "
                                  "segmentation)")
    s = d.get("score", default_score)
    if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s):
        raise DetectionsError(f"{where}: score must be a finite number, got {s!r}")
    if not 0.0 <= s <= 1.0:
        raise DetectionsError(f"{where}: score {s!r} is outside [0, 1]")
    image_id = d.get("image_id")
    if image_id is not None and (isinstance(image_id, bool) or not isinstance(image_id, (int, str))):
        raise DetectionsError(f"{where}: image_id must be an integer or a string, got {image_id!r}")
    stem = None
    if d.get("file_name") is not None:
        if not isinstance(d["file_name"], str):
            raise DetectionsError(f"{where}: file_name must be a string, got {d['file_name']!r}")
        stem = image_stem(d["file_name"])
    elif image_id is not None and images is not None:
        if image_id not in images:
            raise DetectionsError(f"{where}: image_id {image_id!r} is not in the file's 'images'")
        stem = image_stem(images[image_id])
    return Detection(where, image_id, stem, _category(d, where, categories, table), float(s),
                     _segmentation(d["segmentation"], where))


def _tables(obj: Mapping, src: str) -> tuple[list, Optional[dict], Optional[dict]]:
    """(entries, category table id -> name, images id -> file name) of a COCO object file."""
    if "annotations" not in obj or not isinstance(obj["annotations"], list):
        raise DetectionsError(f"{src}: expected a list of COCO detections, or an object with 'annotations'")
    table = images = None
    if "categories" in obj:
        table = {}
        for i, c in enumerate(obj["categories"] or []):
            if not isinstance(c, Mapping) or not isinstance(c.get("id"), int) or not isinstance(c.get("name"), str):
                raise DetectionsError(f"{src}: categories[{i}]: needs an integer 'id' and a string 'name'")
            table[c["id"]] = c["name"]
    if "images" in obj:
        images = {}
        for i, im in enumerate(obj["images"] or []):
            if not isinstance(im, Mapping) or not isinstance(im.get("id"), (int, str)) or \
                    not isinstance(im.get("file_name"), str):
                raise DetectionsError(f"{src}: images[{i}]: needs an 'id' and a string 'file_name'")
            if im["id"] in images:
                raise DetectionsError(f"{src}: images[{i}]: duplicate image id {im['id']!r}")
            images[im["id"]] = im["file_name"]
    return obj["annotations"], table, images


class CocoDetections:
    """The checked detections of one COCO results file (masks are decoded per frame, on demand)."""

    def __init__(self, path: str, detections: list[Detection]):
        self.path = path
        self.detections = detections

    def __len__(self) -> int:
        return len(self.detections)

    def single_frame(self) -> list[Detection]:
        """All detections, for a file that holds one frame's (image ids, if any, must agree)."""
        keys = {(d.file_stem if d.file_stem is not None else d.image_id) for d in self.detections} - {None}
        if len(keys) > 1:
            shown = _list_names(sorted(map(str, keys)))
            raise DetectionsError(f"{self.path}: holds detections of {len(keys)} images ({shown}); a per-frame "
                                  "file holds one frame's (give one file for a whole folder with --input-dir)")
        return list(self.detections)

    def by_frame(self, stems: Sequence[str], ids: Sequence[Optional[Hashable]] | None = None,
                 frames_label: str = "the frames") -> list[list[Detection]]:
        """Detections per frame, frames named by file stem and optionally an image id each.

        An entry's ``file_name`` (or its ``images`` entry) matches a stem; otherwise an integer
        ``image_id`` matches a frame's id and a string one a stem. An entry of no frame is an error.
        """
        ids = list(ids) if ids is not None else [None] * len(stems)
        by_stem = {s: i for i, s in enumerate(stems)}
        by_id: dict[Hashable, int] = {}
        twins: dict[Hashable, list[str]] = {}  # ids two frames share (stems 12 and 000012)
        for i, v in enumerate(ids):
            if v is None:
                continue
            if v in by_id:
                twins.setdefault(v, [stems[by_id[v]]]).append(stems[i])
            by_id[v] = i
        out: list[list[Detection]] = [[] for _ in stems]
        for d in self.detections:
            if d.file_stem is not None:
                i = by_stem.get(d.file_stem)
                what = f"file_name {d.file_stem!r}"
            elif isinstance(d.image_id, int):
                if d.image_id in twins:
                    raise DetectionsError(f"{d.where}: image_id {d.image_id} names several frames "
                                          f"({', '.join(twins[d.image_id])}); give 'file_name' instead")
                i, what = by_id.get(d.image_id), f"image_id {d.image_id}"
            elif isinstance(d.image_id, str):
                i, what = by_stem.get(image_stem(d.image_id)), f"image_id {d.image_id!r}"
            else:
                raise DetectionsError(f"{d.where}: needs 'image_id' or 'file_name' (the file holds several frames' "
                                      "detections)")
            if i is None:
                raise DetectionsError(f"{d.where}: {what} is not a frame of {frames_label} (frames: "
                                      f"{_list_names(stems)})")
            out[i].append(d)
        return out


def read_coco_detections(path: str | Path, categories: Sequence[str]) -> CocoDetections:
    """Read and check a COCO results file against the run's ``categories`` (names, id k = k-th)."""
    src = str(path)
    try:
        obj = load_coco(path)
    except CocoFormatError as e:
        raise DetectionsError(str(e)) from None
    except OSError as e:
        from drpose.utils.errors import oserror_words

        raise DetectionsError(f"{src}: cannot read detections: {oserror_words(e)}") from None
    table = images = None
    # a COCO instances (ground-truth) file, e.g. `drpose-data export-coco`'s: its annotations have no
    # score (each counts as 1) and its crowd regions (iscrowd 1) are not object instances
    gt_file = isinstance(obj, Mapping) and "images" in obj and "categories" in obj
    if isinstance(obj, Mapping):
        obj, table, images = _tables(obj, src)
    if not isinstance(obj, list):
        raise DetectionsError(f"{src}: expected a list of COCO detections, got {type(obj).__name__}")
    keep = [(i, d) for i, d in enumerate(obj) if not (gt_file and isinstance(d, Mapping) and d.get("iscrowd"))]
    return CocoDetections(src, [_entry(d, f"{src}[{i}]", categories, table, images, 1.0 if gt_file else None)
                                for i, d in keep])


def decode_detections(dets: Sequence[Detection], shape: tuple[int, int], frame: str = "the frame",
                      min_score: float = 0.0) -> FrameDetections:
    """Masks (N, H, W) bool of the detections with score >= ``min_score`` for a frame of ``shape`` (H, W).

    RLEs must have the frame's size (an error names both); polygons are rasterised at it.
    """
    h, w = int(shape[0]), int(shape[1])
    keep = [d for d in dets if d.score >= min_score]
    rles = []
    for d in keep:
        seg = d.segmentation
        if isinstance(seg, Mapping):
            rh, rw = seg["size"]
            if (rh, rw) != (h, w):
                raise DetectionsError(f"{d.where}: mask is {rw}x{rh} (RLE size [{rh}, {rw}]) but {frame} is {w}x{h}")
            rles.append({"size": [h, w], "counts": seg["counts"].encode("ascii")})
        else:
            rles.append(mask_utils.merge(mask_utils.frPyObjects(seg, h, w)))
    masks = np.zeros((len(keep), h, w), bool)
    if rles:
        with warnings.catch_warnings():  # pycocotools' numpy-2 copy-keyword notice, not ours to fix
            warnings.filterwarnings("ignore", category=DeprecationWarning, message=r"__array__ implementation")
            masks = np.ascontiguousarray(mask_utils.decode(rles).transpose(2, 0, 1).astype(bool))
    return FrameDetections(masks, np.array([d.category_id for d in keep], np.int64),
                           np.array([d.score for d in keep], np.float64))
