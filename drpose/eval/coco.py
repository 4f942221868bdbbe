"""COCO instance masks: RLE encoding, COCO ground-truth / results JSON, and mask AP.

Instance-segmentation quality is scored the way the field reports it, COCO mask AP
(Lin et al., "Microsoft COCO: Common Objects in Context", ECCV 2014; the evaluation
rules at https://cocodataset.org/#detection-eval), computed by pycocotools' ``COCOeval``
with ``iouType="segm"``, never re-implemented here. Ground truth is written as a COCO
"instances" JSON and detections in the COCO results format
(https://cocodataset.org/#format-data, https://cocodataset.org/#format-results), so any
COCO tool can re-score them.

Masks are compressed RLE ``{"size": [H, W], "counts": str}`` (column-major run lengths,
pycocotools' string coding), category ids are 1-based (id k = k-th name).

Typical use::

    gt = coco_ground_truth(gt_frames, names)      # GtFrame: masks (N, H, W) bool
    res = coco_results(det_frames)                # DetFrame: masks, category_ids, scores
    write_coco("gt.json", gt); write_coco("dets.json", res)
    m = mask_ap("gt.json", "dets.json")           # percent; m["per_category"]["mug"]["AP"]
"""
from __future__ import annotations

import contextlib
import copy
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from drpose.utils.errors import not_text_reason
from drpose.utils.io import write_text_atomic

__all__ = ["CocoFormatError", "DetFrame", "GtFrame", "coco_categories", "coco_ground_truth",
           "coco_results", "decode_mask", "encode_mask", "encode_masks", "load_coco", "mask_ap",
           "write_coco"]

EMPTY_DROPPED_KEY = "empty_masks_dropped"  # in gt["info"]: GT masks with no pixel, not written


class CocoFormatError(ValueError):
    """A COCO ground-truth / results object or file is malformed; the message says where."""


# ----------------------------------------------------------------------------------------------
# RLE.

def _binary(mask: Any, what: str, ndim: int) -> np.ndarray:
    """``mask`` as a bool array of ``ndim`` dims; bool or 0/1 integers only (threshold scores first)."""
    m = np.asarray(mask)
    if m.ndim != ndim:
        want = "(H, W)" if ndim == 2 else "(N, H, W)"
        raise ValueError(f"{what}: expected a {want} array, got shape {m.shape}")
    if m.dtype == bool:
        return m
    if np.issubdtype(m.dtype, np.integer) and ((m == 0) | (m == 1)).all():
        return m.astype(bool)
    raise ValueError(f"{what}: expected a bool (or 0/1) mask, got dtype {m.dtype}"
                     + (" (threshold probabilities first)" if np.issubdtype(m.dtype, np.floating) else ""))


def encode_masks(masks: Any) -> list[dict]:
    """(N, H, W) bool -> N compressed RLEs ``{"size": [H, W], "counts": str}`` (JSON-safe)."""
    m = _binary(masks, "masks", 3)
    if m.shape[0] == 0:
        return []
    # pycocotools reads (H, W, N) column-major uint8
    rles = mask_utils.encode(np.asfortranarray(m.transpose(1, 2, 0).astype(np.uint8)))
    return [{"size": [int(r["size"][0]), int(r["size"][1])], "counts": r["counts"].decode("ascii")}
            for r in rles]


def encode_mask(mask: Any) -> dict:
    """(H, W) bool -> compressed RLE ``{"size": [H, W], "counts": str}``."""
    return encode_masks(_binary(mask, "mask", 2)[None])[0]


def _string_counts(s: str, what: str) -> list[int]:
    """Run lengths of pycocotools' compressed count string.

    Each count is a little-endian sequence of 5-bit groups stored as chr(48 + group), bit 0x20
    of a character meaning "more groups follow" and bit 0x10 of the last one the sign; from
    the fourth count on the value is the difference to the count two places before.
    """
    counts: list[int] = []
    i, n = 0, len(s)
    while i < n:
        x = k = 0
        more = True
        while more:
            if i >= n:
                raise CocoFormatError(f"{what}: RLE counts string is truncated")
            c = ord(s[i]) - 48
            if not 0 <= c < 64:
                raise CocoFormatError(f"{what}: RLE counts string has an invalid character {s[i]!r}")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i += 1
            k += 1
            if not more and c & 0x10:
                x -= 1 << (5 * k)  # sign-extend the last group
        counts.append(x + counts[-2] if len(counts) > 2 else x)
    return counts


def _rle_runs(rle: Any, what: str) -> tuple[int, int, list[int], str | None]:
    """(H, W, run lengths, compressed counts or None) of a checked RLE (counts str/bytes or a list).

    pycocotools decodes an RLE whose runs do not add up to H*W without complaint (reading past
    its buffer), so the runs are checked here.
    """
    if not isinstance(rle, Mapping) or "size" not in rle or "counts" not in rle:
        raise CocoFormatError(f"{what}: expected an RLE object {{'size': [H, W], 'counts': ...}}, got "
                              + (f"keys {sorted(rle)}" if isinstance(rle, Mapping) else type(rle).__name__))
    size = rle["size"]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0 for v in size)):
        raise CocoFormatError(f"{what}: RLE 'size' must be [H, W] with integers >= 0, got {size!r}")
    h, w = int(size[0]), int(size[1])
    counts = rle["counts"]
    if isinstance(counts, bytes):
        try:
            counts = counts.decode("ascii")
        except UnicodeDecodeError:
            raise CocoFormatError(f"{what}: RLE counts bytes are not ASCII") from None
    if isinstance(counts, str):
        runs = _string_counts(counts, what)
    elif isinstance(counts, (list, tuple)):
        if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in counts):
            raise CocoFormatError(f"{what}: uncompressed RLE counts must be integers")
        runs, counts = [int(v) for v in counts], None
    else:
        raise CocoFormatError(f"{what}: RLE 'counts' must be a string or a list, got {type(counts).__name__}")
    if any(r < 0 for r in runs) or sum(runs) != h * w:
        neg = " (some negative)" if any(r < 0 for r in runs) else ""
        raise CocoFormatError(f"{what}: RLE runs add up to {sum(runs)} pixels{neg}, not H*W = {h}*{w} = {h * w}")
    return h, w, runs, counts


def _check_rle(rle: Any, what: str) -> dict:
    """A checked RLE as compressed ``{"size": [H, W], "counts": str}`` (a new dict)."""
    h, w, runs, counts = _rle_runs(rle, what)
    if counts is None:
        counts = mask_utils.frPyObjects({"size": [h, w], "counts": runs}, h, w)["counts"].decode("ascii")
    return {"size": [h, w], "counts": counts}


def decode_mask(rle: Mapping) -> np.ndarray:
    """COCO RLE (compressed or uncompressed) -> (H, W) bool. Malformed RLE: CocoFormatError.

    Runs alternate 0 and 1, starting with 0, over the pixels in column-major order.
    """
    h, w, runs, _ = _rle_runs(rle, "rle")
    values = np.arange(len(runs)) % 2 == 1
    return np.repeat(values, runs).reshape(w, h).T.copy()


def _bbox(rle: dict) -> list[float]:
    """[x, y, w, h] of an RLE's pixels (pycocotools.mask.toBbox; zeros for an empty mask)."""
    return [float(v) for v in mask_utils.toBbox({"size": rle["size"], "counts": rle["counts"].encode("ascii")})]


# ----------------------------------------------------------------------------------------------
# Frames -> COCO JSON objects.

@dataclass
class GtFrame:
    """Ground truth of one image: masks (N, H, W) bool, category_ids (N,) int in 1..C."""

    image_id: int
    height: int
    width: int
    file_name: str
    masks: np.ndarray
    category_ids: np.ndarray


@dataclass
class DetFrame:
    """Detections of one image: masks (N, H, W) bool, category_ids (N,) int, scores (N,) float."""

    image_id: int
    masks: np.ndarray
    category_ids: np.ndarray
    scores: np.ndarray


def _int(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise CocoFormatError(f"{what}: expected an integer, got {v!r}")
    return int(v)


def _ids(v: Any, n: int, what: str) -> np.ndarray:
    """(n,) integer ids."""
    a = np.asarray(v)
    if a.shape != (n,) or not (np.issubdtype(a.dtype, np.integer) or (n == 0 and a.dtype == np.float64)):
        raise ValueError(f"{what}: expected ({n},) integers, got shape {a.shape} dtype {a.dtype}")
    return a.astype(np.int64)


def coco_categories(names: Sequence[str]) -> list[dict]:
    """COCO categories ``[{"id": k, "name": names[k-1], "supercategory": "object"}]``, ids 1..C."""
    if isinstance(names, str):
        raise ValueError(f"names: expected a sequence of category names, got the string {names!r}")
    names = list(names)
    for i, n in enumerate(names):
        if not isinstance(n, str) or not n:
            raise ValueError(f"names[{i}]: expected a non-empty string, got {n!r}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"names: duplicate category names {dup}")
    return [{"id": k, "name": n, "supercategory": "object"} for k, n in enumerate(names, start=1)]


def coco_ground_truth(frames: Iterable[GtFrame], names: Sequence[str]) -> dict:
    """COCO instances JSON object ``{"info", "images", "annotations", "categories"}``.

    One image per frame (``file_name`` may be ""); annotation ids 1.. in frame order; ``area`` is
    the mask's pixel count, ``bbox`` [x, y, w, h] its box, ``iscrowd`` 0, ``segmentation`` an RLE.
    GT masks without any pixel cannot be matched and are dropped; their number is
    ``info["empty_masks_dropped"]``. Frame masks must be (N, height, width).
    """
    categories = coco_categories(names)
    images: list[dict] = []
    annotations: list[dict] = []
    seen: set[int] = set()
    dropped = 0
    for i, f in enumerate(frames):
        where = f"gt frame {i}"
        image_id = _int(f.image_id, f"{where}: image_id")
        if image_id in seen:
            raise ValueError(f"{where}: duplicate image_id {image_id}")
        seen.add(image_id)
        where = f"gt frame {i} (image_id {image_id})"
        h, w = _int(f.height, f"{where}: height"), _int(f.width, f"{where}: width")
        if h <= 0 or w <= 0:
            raise ValueError(f"{where}: height and width must be positive, got {h} x {w}")
        if not isinstance(f.file_name, str):
            raise ValueError(f"{where}: file_name must be a string, got {f.file_name!r}")
        masks = _binary(f.masks, f"{where}: masks", 3)
        if masks.shape[1:] != (h, w):
            raise ValueError(f"{where}: masks are {masks.shape[1:]}, image is (height, width) = ({h}, {w})")
        cats = _ids(f.category_ids, len(masks), f"{where}: category_ids")
        bad = cats[(cats < 1) | (cats > len(categories))]
        if bad.size:
            raise ValueError(f"{where}: category id {int(bad[0])} outside 1..{len(categories)}")
        images.append({"id": image_id, "height": h, "width": w, "file_name": f.file_name})
        for rle, c, m in zip(encode_masks(masks), cats, masks):
            area = int(m.sum())
            if area == 0:
                dropped += 1
                continue
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, "category_id": int(c),
                                "segmentation": rle, "area": area, "bbox": _bbox(rle), "iscrowd": 0})
    info = {"description": "drpose instance-mask ground truth", EMPTY_DROPPED_KEY: dropped}
    return {"info": info, "images": images, "annotations": annotations, "categories": categories}


def coco_results(frames: Iterable[DetFrame]) -> list[dict]:
    """Detections in COCO results format: ``[{"image_id", "category_id", "score", "segmentation", "bbox"}]``.

    Every detection is kept, empty masks included (they count as false positives). Scores must
    be finite.
    """
    out: list[dict] = []
    for i, f in enumerate(frames):
        image_id = _int(f.image_id, f"detection frame {i}: image_id")
        where = f"detection frame {i} (image_id {image_id})"
        masks = _binary(f.masks, f"{where}: masks", 3)
        cats = _ids(f.category_ids, len(masks), f"{where}: category_ids")
        scores = np.asarray(f.scores, dtype=np.float64) if np.size(f.scores) else np.zeros(0)
        if scores.shape != (len(masks),) or not np.isfinite(scores).all():
            raise ValueError(f"{where}: scores must be ({len(masks)},) finite numbers, got shape {scores.shape}"
                             + ("" if scores.shape != (len(masks),) else " with non-finite values"))
        for rle, c, s in zip(encode_masks(masks), cats, scores):
            out.append({"image_id": image_id, "category_id": int(c), "score": float(s),
                        "segmentation": rle, "bbox": _bbox(rle)})
    return out


# ----------------------------------------------------------------------------------------------
# Files.

def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, bytes):
        return o.decode("ascii")
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def write_coco(path: str | Path, obj: Any) -> None:
    """Write a COCO object (GT dict or results list) as compact JSON, atomically; NaN/Infinity refused."""
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_jsonable)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: cannot write as COCO JSON: {e}") from None
    write_text_atomic(path, text + "\n")


def load_coco(path: str | Path) -> Any:
    """JSON of a COCO file; not-JSON raises CocoFormatError naming the file (OSErrors name it too)."""
    raw = Path(path).read_bytes()
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise CocoFormatError(f"{path}: {not_text_reason(e)}") from None
    except json.JSONDecodeError as e:
        raise CocoFormatError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None


def _check_gt(gt: Any, src: str) -> dict:
    """Validated GT dict: images with unique ids and sizes, known categories, annotations on them."""
    if not isinstance(gt, Mapping):
        raise CocoFormatError(f"{src}: expected a COCO ground-truth object, got {type(gt).__name__}")
    missing = [k for k in ("images", "annotations", "categories") if k not in gt]
    if missing:
        raise CocoFormatError(f"{src}: not COCO ground truth: missing {', '.join(repr(k) for k in missing)}")
    for k in ("images", "annotations", "categories"):
        if not isinstance(gt[k], list) or not all(isinstance(v, Mapping) for v in gt[k]):
            raise CocoFormatError(f"{src}: '{k}' must be a list of objects")
    sizes: dict[int, tuple[int, int]] = {}
    for i, im in enumerate(gt["images"]):
        for k in ("id", "height", "width"):
            if k not in im:
                raise CocoFormatError(f"{src}: images[{i}]: missing '{k}'")
        iid = _int(im["id"], f"{src}: images[{i}].id")
        if iid in sizes:
            raise CocoFormatError(f"{src}: images[{i}]: duplicate image id {iid}")
        sizes[iid] = (_int(im["height"], f"{src}: images[{i}].height"),
                      _int(im["width"], f"{src}: images[{i}].width"))
    names: dict[int, str] = {}
    for i, c in enumerate(gt["categories"]):
        if "id" not in c or "name" not in c:
            raise CocoFormatError(f"{src}: categories[{i}]: needs 'id' and 'name'")
        cid = _int(c["id"], f"{src}: categories[{i}].id")
        if cid in names or str(c["name"]) in names.values():
            raise CocoFormatError(f"{src}: categories[{i}]: duplicate id {cid} or name {c['name']!r}")
        names[cid] = str(c["name"])
    ann_ids: set[int] = set()
    for i, a in enumerate(gt["annotations"]):
        where = f"{src}: annotations[{i}]"
        for k in ("id", "image_id", "category_id", "segmentation", "area"):
            if k not in a:
                raise CocoFormatError(f"{where}: missing '{k}'")
        aid = _int(a["id"], f"{where}.id")
        if aid in ann_ids:  # pycocotools indexes annotations by id: a duplicate would hide one
            raise CocoFormatError(f"{where}: duplicate annotation id {aid}")
        ann_ids.add(aid)
        iid, cid = _int(a["image_id"], f"{where}.image_id"), _int(a["category_id"], f"{where}.category_id")
        if iid not in sizes:
            raise CocoFormatError(f"{where}: image_id {iid} is not in 'images'")
        if cid not in names:
            raise CocoFormatError(f"{where}: category_id {cid} is not in 'categories'")
        seg = a["segmentation"]
        if isinstance(seg, Mapping):
            r = _check_rle(seg, f"{where}.segmentation")
            if tuple(r["size"]) != sizes[iid]:
                raise CocoFormatError(f"{where}: mask size {r['size']} but image {iid} is {list(sizes[iid])}")
        elif not (isinstance(seg, list) and seg and all(isinstance(p, list) and len(p) >= 6 and len(p) % 2 == 0
                                                         for p in seg)):
            raise CocoFormatError(f"{where}: 'segmentation' must be an RLE object or a list of polygons")
    return dict(gt)


def _check_results(results: Any, src: str, sizes: Mapping[int, tuple[int, int]],
                   names: Mapping[int, str]) -> list[dict]:
    """Validated, normalised copies of the results (the caller's objects are left alone)."""
    if not isinstance(results, list):
        raise CocoFormatError(f"{src}: expected a list of COCO detections, got {type(results).__name__}")
    out = []
    for i, d in enumerate(results):
        where = f"{src}[{i}]"
        if not isinstance(d, Mapping):
            raise CocoFormatError(f"{where}: expected a detection object, got {type(d).__name__}")
        missing = [k for k in ("image_id", "category_id", "score", "segmentation") if k not in d]
        if missing:
            raise CocoFormatError(f"{where}: not a COCO mask detection: missing {', '.join(map(repr, missing))}")
        iid, cid = _int(d["image_id"], f"{where}.image_id"), _int(d["category_id"], f"{where}.category_id")
        if iid not in sizes:
            raise CocoFormatError(f"{where}: image_id {iid} is not an image of the ground truth")
        if cid not in names:
            raise CocoFormatError(f"{where}: category_id {cid} is not a ground-truth category "
                                  f"(known: {sorted(names)})")
        s = d["score"]
        if isinstance(s, bool) or not isinstance(s, (int, float, np.number)) or not math.isfinite(s):
            raise CocoFormatError(f"{where}: score must be a finite number, got {s!r}")
        rle = _check_rle(d["segmentation"], f"{where}.segmentation")
        if tuple(rle["size"]) != sizes[iid]:
            raise CocoFormatError(f"{where}: mask size {rle['size']} but image {iid} is {list(sizes[iid])}")
        box = d.get("bbox")
        if box is not None and not (isinstance(box, (list, tuple)) and len(box) == 4 and all(
                isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and math.isfinite(v)
                for v in box)):
            raise CocoFormatError(f"{where}: bbox must be [x, y, w, h] finite numbers, got {box!r}")
        # every entry gets a bbox: loadRes picks its branch from the first entry alone
        out.append({"image_id": iid, "category_id": cid, "score": float(s), "segmentation": rle,
                    "bbox": [float(v) for v in box] if box is not None else _bbox(rle)})
    return out


# ----------------------------------------------------------------------------------------------
# Mask AP.

def _mean_valid(p: np.ndarray) -> float | None:
    """Mean of the precision entries > -1 (COCOeval's -1 marks "no ground truth"), percent."""
    v = p[p > -1]
    return float(v.mean() * 100.0) if v.size else None


def mask_ap(gt: Mapping | str | Path, results: list | str | Path, *, names: Sequence[str] | None = None,
            max_dets: int = 100) -> dict:
    """COCO mask AP (pycocotools COCOeval, iouType "segm"), overall and per category, in percent.

    gt: a COCO ground-truth dict or a JSON file of one; results: a COCO results list or its file.
    names: if given, the expected category names in id order; a GT with other categories
    raises ValueError (guards against scoring with a shuffled category list).

    Returns ``{"AP", "AP50", "AP75", "per_category": {name: {"AP", "AP50", "AP75", "gt",
    "detections"}}, "images", "gt_instances", "detections"}``. AP averages IoU 0.50:0.05:0.95 and
    COCO's 101 recall points; AP50 / AP75 take one IoU threshold. All numbers use area "all" and at
    most ``max_dets`` (default 100, COCO's maxDets (1, 10, 100)) highest-scoring detections per
    image and category; further ones are not counted. Overall numbers average the categories that
    have ground truth (COCOeval's ``stats[0:3]``). A category without GT has no defined AP: it
    reports None (not 0), and its detections affect nothing; with no GT at all the overall numbers are
    None too. No detections at all gives 0 for every category with GT. A detection whose image_id
    or category_id is not in ``gt``, or whose mask size differs from its image, raises
    ValueError (CocoFormatError) naming it; so do files that are not JSON or not COCO-shaped.
    "gt" / "detections" count GT annotations (crowd included) and detections as given.
    """
    gt_src = str(gt) if isinstance(gt, (str, Path)) else "gt"
    res_src = str(results) if isinstance(results, (str, Path)) else "results"
    gt_obj = _check_gt(load_coco(gt) if isinstance(gt, (str, Path)) else gt, gt_src)
    res_obj = load_coco(results) if isinstance(results, (str, Path)) else results
    if isinstance(max_dets, bool) or not isinstance(max_dets, (int, np.integer)) or max_dets < 1:
        raise ValueError(f"max_dets: expected a positive integer, got {max_dets!r}")
    sizes = {int(im["id"]): (int(im["height"]), int(im["width"])) for im in gt_obj["images"]}
    cat_names = {int(c["id"]): str(c["name"]) for c in gt_obj["categories"]}
    if names is not None:
        want = [c["name"] for c in coco_categories(names)]
        have = [cat_names[k] for k in sorted(cat_names)]
        if want != have:
            raise ValueError(f"{gt_src}: categories {have} (in id order) differ from names {want}")
    dets = _check_results(res_obj, res_src, sizes, cat_names)

    log = io.StringIO()  # pycocotools prints progress; keep it off stdout
    with contextlib.redirect_stdout(log):
        coco_gt = COCO()
        coco_gt.dataset = copy.deepcopy(gt_obj)  # COCOeval rewrites annotations in place
        coco_gt.createIndex()
        if dets:
            coco_dt = coco_gt.loadRes(dets)
        else:  # loadRes indexes results[0]: build the empty results set directly
            coco_dt = COCO()
            coco_dt.dataset = {"images": list(gt_obj["images"]), "categories": list(gt_obj["categories"]),
                               "annotations": []}
            coco_dt.createIndex()
        ev = COCOeval(coco_gt, coco_dt, iouType="segm")
        ev.params.maxDets = sorted({1, 10, int(max_dets)})
        ev.evaluate()
        ev.accumulate()

    p = ev.params
    prec = ev.eval["precision"]  # (T, R, K, A, M), -1 where a category has no GT
    prec = prec[:, :, :, p.areaRngLbl.index("all"), p.maxDets.index(int(max_dets))]  # (T, R, K)
    t50 = int(np.flatnonzero(np.isclose(p.iouThrs, 0.5))[0])
    t75 = int(np.flatnonzero(np.isclose(p.iouThrs, 0.75))[0])

    def summary(q: np.ndarray) -> dict:  # q: (T, R, ...) precision
        return {"AP": _mean_valid(q), "AP50": _mean_valid(q[t50]), "AP75": _mean_valid(q[t75])}

    n_gt = {k: 0 for k in cat_names}
    for a in gt_obj["annotations"]:
        n_gt[int(a["category_id"])] += 1
    n_det = {k: 0 for k in cat_names}
    for d in dets:
        n_det[d["category_id"]] += 1
    per_category = {}
    for ki, cid in enumerate(p.catIds):  # COCOeval's K axis: the GT category ids, sorted
        per_category[cat_names[int(cid)]] = {**summary(prec[:, :, ki]), "gt": n_gt[int(cid)],
                                             "detections": n_det[int(cid)]}
    return {**summary(prec), "per_category": per_category, "images": len(gt_obj["images"]),
            "gt_instances": len(gt_obj["annotations"]), "detections": len(dets)}
