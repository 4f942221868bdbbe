"""Import NOCS CAMERA / REAL275 images into drpose shards (docs/real-data.md).

``import_nocs(root, "camera_train", out)`` reads ``<root>/CAMERA/train/<folder>/<img>_*`` (or
``<root>/Real/<sub>/scene_k/<img>_*``) and the split's object models under
``<root>/obj_models``, builds per-instance ground truth the way SPD's preprocessing does
and writes a ``drpose-shards`` dataset (docs/shard-format.md) with the project's own shard
writer, so every downstream stage runs on real data unchanged.

Per image:

1. decode the four PNGs and ``_meta.txt`` (datagen.nocs_format); a missing, truncated or
   malformed file skips the frame with one report line naming the file and the reason;
2. SPD's filters: the image is dropped if any annotated instance's mask box is wider than
   600 or taller than 440 px (a CAMERA rendering error); an instance with fewer than 64
   valid-depth pixels is dropped (its pixels leave the mask; its depth stays);
3. each instance's model is read and normalised into our canonical frame: CAMERA model
   files are mirrored in z (the NOCS frame is the ShapeNet model with z negated), REAL
   models are divided by their bbox diagonal, and then every model is moved so its origin
   is the bbox centre (mugs: the body axis, SPD's shift) with unit box diagonal. That
   similarity ``q = s0 (p + T0)`` is applied to the NOCS map as well (SPD's mug relabel,
   generalised: for a well-formed model T0 ~ 0, s0 ~ 1);
4. the pose is the NOCS RANSAC-Umeyama fit from the instance's NOCS pixels to its
   back-projected depth (SPD's CAMERA-train rule, used here for every split), or, for
   test splits with ``gt_dir`` and ``trust_pickles=True``, NOCS's own GT pose matched by
   class and box (L1 <= 5 px) and relabelled the same way.

The instance value k in our mask is the NOCS instance id (255 background -> 0), so the
table's ``index`` column is the NOCS id; ``nocs_frames.jsonl`` beside the shards maps
every frame back to its image and lists each instance's id, model and pose source.
"""
from __future__ import annotations

import json
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from datagen.nocs_format import (
    CAMERA_INTRINSICS,
    EXCLUDED_MODELS,
    NOCS_CLASSES,
    NOCS_IMAGE_SIZE,
    NOCS_SYMMETRIC,
    REAL_INTRINSICS,
    MetaLine,
    NocsFormatError,
    canonical_normalization,
    decode_color,
    decode_coord,
    decode_depth,
    decode_mask,
    decompose_srt,
    load_trusted_pickle,
    mask_bbox,
    mirror_z,
    nocs_ids_to_ours,
    read_bbox_txt,
    read_meta,
    read_png,
    read_points_txt,
    relabel_pose,
)
from drpose.data.format import MIN_MODEL_POINTS
from drpose.utils.io import natural_key

__all__ = ["ImportSummary", "NocsModel", "default_gt_dirs", "import_nocs", "list_nocs_frames", "load_nocs_model",
           "parse_nocs_split"]

NOCS_SPLITS = ("camera_train", "camera_val", "real_train", "real_test")
_KIND_DIR = {"camera": "CAMERA", "real": "Real"}
_FILE_RE = re.compile(r"^(\d+)_(color|depth|mask|coord)\.png$|^(\d+)_(meta)\.txt$")
_GT_RE = re.compile(r"_(scene_\d+|\d+)_(\d+)\.pkl$")
MAX_BOX = (600, 440)  # SPD: an image with a wider/taller instance box is a rendering error
MIN_DEPTH_PIXELS = 64  # SPD: fewer valid-depth pixels and the instance is dropped
GT_BOX_L1 = 5  # SPD: a NOCS GT entry matches an instance of the same class within this L1 (px)
EXPORT_MANIFEST = "drpose_export.json"  # written by datagen.nocs_export: intrinsics per split
PROVENANCE_FILE = "nocs_frames.jsonl"


# ----------------------------------------------------------------------------- split / files


def parse_nocs_split(split: str) -> tuple[str, str, str]:
    """'camera_train' -> ('camera', 'train', our split 'train'); 'real_test' -> ('real', 'test', 'test').

    The sub-split is the folder under CAMERA/ or Real/ (train, val or test; the NOCS release
    has camera_train, camera_val, real_train, real_test). Raises ValueError otherwise.
    """
    m = re.fullmatch(r"(camera|real)_(train|val|test)", split)
    if m is None:
        raise ValueError(f"split {split!r}: expected one of {', '.join(NOCS_SPLITS)} (<camera|real>_<train|val|test>)")
    return m.group(1), m.group(2), m.group(2)


def list_nocs_frames(split_dir: str | Path) -> list[tuple[str, str, dict[str, Path]]]:
    """Image prefixes under ``split_dir/<folder>/``: [(folder, img, {suffix: path})], sorted.

    A prefix is listed when any of its five files exists, so a frame that lacks one is
    reported by the importer instead of silently missing. Suffixes: color, depth, mask,
    coord, meta.
    """
    split_dir = Path(split_dir)
    out = []
    for folder in sorted((p for p in split_dir.iterdir() if p.is_dir() and not p.name.startswith(".")),
                         key=lambda p: natural_key(p.name)):
        groups: dict[str, dict[str, Path]] = {}
        for f in folder.iterdir():
            m = _FILE_RE.match(f.name)
            if m:
                img, suf = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
                groups.setdefault(img, {})[suf] = f
        for img in sorted(groups, key=int):
            out.append((folder.name, img, groups[img]))
    return out


# ----------------------------------------------------------------------------- models


@dataclass
class NocsModel:
    """A NOCS object model in our canonical frame.

    ``points`` (P,3) float32 area-uniform surface points in [-0.5, 0.5]^3, ``size`` (3,) NOCS
    box extents (2 max|x|, diagonal 1); the NOCS frame of the dataset's coord maps maps onto
    ours by q = s0 (p + T0) (p after the file-frame conversion: CAMERA z mirror / REAL bbox
    scaling). ``body_radius``: mugs only (handle detection).
    """

    key: str
    category: str  # NOCS class name, or "distractor"
    points: np.ndarray
    size: np.ndarray
    T0: np.ndarray
    s0: float
    body_radius: float
    source: str
    path: str


def _model_key(name: str) -> str:
    from datagen.sources import safe_name

    return safe_name(name)


def load_nocs_model(
    path: str | Path, *, kind: str, key: str, category: str, n_points: int = MIN_MODEL_POINTS,
    bbox_dims: Optional[np.ndarray] = None, points: Optional[np.ndarray] = None,
) -> NocsModel:
    """Read one model file (mesh, or ``points.txt`` / given ``points``) into a :class:`NocsModel`.

    kind 'camera': the file is in the ShapeNet frame, the NOCS frame is it with z negated;
    kind 'real': the file is metric, the NOCS frame is it divided by ``bbox_dims``' norm
    (REAL's ``<name>.txt``; default: the mesh's tight extents); kind 'nocs': already in the
    dataset's NOCS frame (SPD's point pickles). Mesh surfaces are sampled
    with ``n_points`` area-uniform points (seed from the key, as the renderer does); point
    files are used as they are (they must hold >= MIN_MODEL_POINTS points, the shard minimum).
    Raises NocsFormatError (file problems) or ValueError.
    """
    import trimesh

    from datagen.generate import stable_seed
    from datagen.meshes import BadMeshError, canonical_extents, read_mesh_file, sample_surface_points
    from datagen.nocs import mug_body_radius

    path = Path(path)
    faces = None
    if points is None and path.suffix.lower() == ".txt":
        points = read_points_txt(path)
    if points is not None:
        v = np.asarray(points, np.float64)
        if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.isfinite(v)):
            raise NocsFormatError(path, f"points must be finite (P,3), got {v.shape}")
        if len(v) < MIN_MODEL_POINTS:
            raise NocsFormatError(path, f"{len(v)} points, the shard format needs >= {MIN_MODEL_POINTS} "
                                        "(provide the mesh instead)")
    else:
        try:
            v, faces = read_mesh_file(path)
        except BadMeshError as e:
            raise NocsFormatError(path, e.reason) from None
        if not len(faces):
            raise NocsFormatError(path, "mesh has no faces")
        if not np.all(np.isfinite(v[np.unique(faces)])):
            raise NocsFormatError(path, "non-finite vertex coordinates")
    used = slice(None) if faces is None else np.unique(faces)  # unreferenced vertices do not count
    if kind == "camera":
        v, faces = mirror_z(v, faces)
    elif kind == "real":
        dims = np.asarray(bbox_dims, np.float64) if bbox_dims is not None else np.ptp(v[used], axis=0)
        norm = float(np.linalg.norm(dims))
        if not norm > 0:
            raise NocsFormatError(path, "zero bbox diagonal")
        v = v / norm
    elif kind != "nocs":  # 'nocs': already in the dataset's NOCS frame (SPD's point pickles)
        raise ValueError(f"kind must be 'camera', 'real' or 'nocs', got {kind!r}")
    ext = np.ptp(v[used], axis=0)
    if np.any(ext <= 1e-9 * ext.max()):
        raise NocsFormatError(path, f"zero extent along {'xyz'[int(np.argmin(ext))]}")
    T0, s0 = canonical_normalization(v[used], mug=category == "mug")
    q = s0 * (v + T0)
    if faces is None:
        pts = q.astype(np.float32)
    else:
        try:
            pts = sample_surface_points(trimesh.Trimesh(q, faces, process=False), n_points, stable_seed("points", key))
        except ValueError as e:
            raise NocsFormatError(path, str(e)) from None
    return NocsModel(
        key=key, category=category, points=pts, size=canonical_extents(q[used]).astype(np.float64), T0=T0, s0=s0,
        body_radius=mug_body_radius(q[used]) if category == "mug" else 0.0, source=f"nocs-{kind}", path=str(path),
    )


class _ModelStore:
    """Finds, loads and caches the models a split's meta lines name (failures cached too)."""

    def __init__(self, root: Path, kind: str, sub: str, n_points: int, trust_pickles: bool):
        self.root, self.kind, self.sub, self.n_points, self.trust = root, kind, sub, n_points, trust_pickles
        base = root / "obj_models"
        if kind == "camera":
            names = [sub] + [s for s in ("train", "val", "test") if s != sub]
        else:
            names = [f"real_{sub}"] + [f"real_{s}" for s in ("train", "val", "test") if s != sub]
        self.dirs = [base / n for n in names if (base / n).is_dir()]
        self.pickle_path = base / f"{kind}_{sub}.pkl"
        self._pickle: Optional[dict] = None
        self._pickle_error: Optional[str] = None
        self.cache: dict[str, NocsModel | NocsFormatError] = {}
        self.skipped: list[dict] = []

    def available(self) -> bool:
        return bool(self.dirs) or self.pickle_path.is_file()

    def _find(self, line: MetaLine) -> tuple[Optional[Path], Optional[Path]]:
        """(mesh or points file, REAL bbox file)."""
        for d in self.dirs:
            if self.kind == "camera":
                cands = [d / line.synset / line.model] if line.synset else sorted(d.glob(f"*/{line.model}"))
                for c in cands:
                    for f in ("model.obj", "points.txt"):
                        if (c / f).is_file():
                            return c / f, None
            else:
                if (d / f"{line.model}.obj").is_file():
                    box = d / f"{line.model}.txt"
                    return d / f"{line.model}.obj", (box if box.is_file() else None)
        return None, None

    def _from_pickle(self, line: MetaLine, key: str, category: str) -> NocsModel:
        if self._pickle is None and self._pickle_error is None:
            try:
                obj = load_trusted_pickle(self.pickle_path, trust_pickles=self.trust)
                if not isinstance(obj, dict):
                    raise NocsFormatError(self.pickle_path, f"expected a dict of model points, got {type(obj).__name__}")
                self._pickle = obj
            except (PermissionError, NocsFormatError) as e:
                self._pickle_error = str(e)
        if self._pickle_error is not None:
            raise NocsFormatError(self.pickle_path, f"model {line.model} has no mesh; " + self._pickle_error.split(": ", 1)[-1])
        if line.model not in self._pickle:
            raise NocsFormatError(self.pickle_path, f"model {line.model}: no mesh and not in the pickle")
        # SPD's pickles already hold NOCS-frame points (CAMERA mirrored, REAL normalised).
        pts = np.asarray(self._pickle[line.model], np.float64)
        return load_nocs_model(self.pickle_path, kind="nocs", key=key, category=category, n_points=self.n_points,
                               points=pts)

    def get(self, line: MetaLine, category: str) -> NocsModel:
        key = _model_key(line.model)
        hit = self.cache.get(key)
        if hit is None:
            try:
                path, box = self._find(line)
                if path is None and self.pickle_path.is_file():
                    hit = self._from_pickle(line, key, category)
                elif path is None:
                    where = ", ".join(str(d) for d in self.dirs) or str(self.root / "obj_models")
                    raise NocsFormatError(where, f"no model file for {line.model!r}"
                                                 + (f" (synset {line.synset})" if line.synset else ""))
                else:
                    hit = load_nocs_model(path, kind=self.kind, key=key, category=category, n_points=self.n_points,
                                          bbox_dims=read_bbox_txt(box) if box is not None else None)
            except NocsFormatError as e:
                hit = e
                self.skipped.append({"path": e.path, "reason": e.reason})
            self.cache[key] = hit
        if isinstance(hit, NocsFormatError):
            raise hit
        if hit.category != category:
            raise NocsFormatError(hit.path, f"model {line.model} is a {hit.category} elsewhere but class {category} here")
        return hit


# ----------------------------------------------------------------------------- GT pickles


def _gt_index(gt_dir: Path) -> dict[tuple[str, str], Path]:
    idx = {}
    for p in sorted(gt_dir.glob("*.pkl")):
        m = _GT_RE.search(p.name)
        if m:
            idx[(m.group(1), str(int(m.group(2))))] = p
    return idx


def default_gt_dirs(root: Path, kind: str, sub: str) -> list[Path]:
    """Where the NOCS release (``gts/``) and SPD (``results/nocs_results/``) keep a test split's GT pickles."""
    name = "val" if kind == "camera" else f"real_{sub}"
    return [Path(root) / "gts" / name, Path(root) / "results" / "nocs_results" / name]


def _read_gt(path: Path) -> dict:
    """NOCS GT/result pickle -> {class_ids (n,), bboxes (n,4) y1x1y2x2, RTs (n,4,4), handle (n,) or None}."""
    d = load_trusted_pickle(path, trust_pickles=True)
    if not isinstance(d, dict) or not {"gt_class_ids", "gt_bboxes", "gt_RTs"} <= set(d):
        raise NocsFormatError(path, "not a NOCS GT pickle (needs gt_class_ids, gt_bboxes, gt_RTs)")
    cls = np.asarray(d["gt_class_ids"]).reshape(-1).astype(np.int64)
    box = np.asarray(d["gt_bboxes"], np.float64).reshape(-1, 4)
    rts = np.asarray(d["gt_RTs"], np.float64).reshape(-1, 4, 4)
    if not (len(cls) == len(box) == len(rts)):
        raise NocsFormatError(path, f"gt arrays disagree in length ({len(cls)}, {len(box)}, {len(rts)})")
    hv = d.get("gt_handle_visibility")
    hv = None if hv is None else np.asarray(hv).reshape(-1).astype(bool)
    if hv is not None and len(hv) != len(cls):
        raise NocsFormatError(path, "gt_handle_visibility length differs from gt_class_ids")
    return {"class_ids": cls, "bboxes": box, "RTs": rts, "handle": hv}


# ----------------------------------------------------------------------------- summary


@dataclass
class ImportSummary:
    """What :func:`import_nocs` did. Every list entry names the file (``path``) and ``reason``."""

    out: Path
    split: str  # NOCS split, e.g. camera_train
    dataset_split: str  # ours: train | val | test
    frames_found: int = 0
    frames_converted: int = 0
    instances: int = 0
    models: int = 0
    shards: int = 0
    frame_errors: list[dict] = field(default_factory=list)  # malformed/missing files: frame skipped
    frames_filtered: list[dict] = field(default_factory=list)  # SPD's box filter: frame dropped
    instances_dropped: list[dict] = field(default_factory=list)  # + inst_id: few pixels, no model, fit failed
    distractors_dropped: int = 0  # class-0 instances without a model file (NOCS ships none)
    skipped_models: list[dict] = field(default_factory=list)
    pose_sources: dict[str, int] = field(default_factory=dict)  # ransac | gt_pickle -> instances
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self, max_lines: int = 10) -> str:
        lines = [
            f"{self.out}: {self.split} -> {self.dataset_split}: {self.frames_converted}/{self.frames_found} frames "
            f"converted into {self.shards} shard(s), {self.instances} instances, {self.models} models "
            f"(poses: {', '.join(f'{k} {v}' for k, v in sorted(self.pose_sources.items())) or 'none'}); "
            f"{len(self.frame_errors)} frame(s) with bad files, {len(self.frames_filtered)} filtered, "
            f"{len(self.instances_dropped)} instance(s) dropped, {self.distractors_dropped} distractor(s) without "
            f"model, {len(self.skipped_models)} unusable model(s)"
        ]
        for what, items in (("bad frame", self.frame_errors), ("unusable model", self.skipped_models)):
            for e in items[:max_lines]:
                lines.append(f"  {what}: {e['path']}: {e['reason']}")
            if len(items) > max_lines:
                lines.append(f"  ... {len(items) - max_lines} more {what} line(s)")
        lines += [f"  warning: {w}" for w in self.warnings[:max_lines]]
        return "\n".join(lines)


# ----------------------------------------------------------------------------- frames


@dataclass
class _Options:
    kind: str
    K: np.ndarray
    min_depth_pixels: int
    max_box: tuple[int, int]
    handle_min_pixels: int
    seed: int


class _Filtered(Exception):
    """SPD's image filter dropped the frame (not an error of the files)."""


@dataclass
class _Frame:
    """One converted image: shard arrays, table rows and what was dropped on the way."""

    color: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    nocs: np.ndarray
    rows: list[dict] = field(default_factory=list)
    prov: list[dict] = field(default_factory=list)
    dropped: list[dict] = field(default_factory=list)
    distractors_dropped: int = 0
    warnings: list[str] = field(default_factory=list)


def _convert_frame(files: dict[str, Path], rel: str, opts: _Options, models: _ModelStore,
                   gt: Optional[dict]) -> _Frame:
    """Decode one image and build its shard record parts.

    Raises NocsFormatError (bad or missing file) or _Filtered (SPD's image filter).
    """
    import torch

    from datagen.generate import stable_seed
    from datagen.nocs import handle_pixels
    from drpose.geometry import backproject, ransac_umeyama

    for suf in ("color", "depth", "mask", "coord", "meta"):
        if suf not in files:
            ext = "txt" if suf == "meta" else "png"
            raise NocsFormatError(f"{rel}_{suf}.{ext}", "file missing")
    color = decode_color(read_png(files["color"]), files["color"])
    depth = decode_depth(read_png(files["depth"]), files["depth"])
    raw = decode_mask(read_png(files["mask"]), files["mask"])
    coord = decode_coord(read_png(files["coord"]), files["coord"])
    meta = {m.inst_id: m for m in read_meta(files["meta"])}
    H, W = raw.shape
    for name, a in (("color", color), ("depth", depth), ("coord", coord)):
        if a.shape[:2] != (H, W):
            raise NocsFormatError(files[name], f"size {a.shape[1]}x{a.shape[0]} differs from the mask's {W}x{H}")
    mask_in = nocs_ids_to_ours(raw, files["mask"])
    ids = [int(i) for i in np.unique(mask_in) if i != 0]
    missing = [i for i in ids if i not in meta]
    if missing:
        raise NocsFormatError(files["meta"], f"mask ids {missing} have no line")

    # SPD: any annotated instance box beyond 600 x 440 px marks a rendering error: drop the image.
    boxes = {}
    for i in ids:
        boxes[i] = mask_bbox(mask_in == i)
        m = meta[i]
        if m.class_id == 0 or m.model in EXCLUDED_MODELS:
            continue
        y1, x1, y2, x2 = boxes[i]
        if x2 - x1 > opts.max_box[0] or y2 - y1 > opts.max_box[1]:
            raise _Filtered(f"instance {i} box {x2 - x1}x{y2 - y1} px exceeds {opts.max_box[0]}x{opts.max_box[1]} "
                            "(SPD's rendering-error filter)")

    K_t = torch.from_numpy(opts.K)
    depth_t = torch.from_numpy(depth.astype(np.float64) / 1000.0)
    mask_out = np.zeros((H, W), np.uint8)
    nocs_out = np.zeros((H, W, 3), np.float32)
    res_f = _Frame(color, depth, mask_out, nocs_out)
    gt_used: set[int] = set()

    def drop(i: int, reason: str):
        res_f.dropped.append({"path": str(files["mask"]), "inst_id": i, "reason": reason})

    for i in ids:
        m = meta[i]
        category = NOCS_CLASSES[m.class_id - 1] if m.class_id > 0 else "distractor"
        if m.model in EXCLUDED_MODELS:
            drop(i, f"model {m.model} is excluded (SPD: improper model)")
            continue
        sel = mask_in == i
        valid = sel & (depth > 0)
        n = int(valid.sum())
        if n < opts.min_depth_pixels:
            if m.class_id > 0:
                drop(i, f"{n} valid-depth pixels < {opts.min_depth_pixels}")
            else:
                res_f.distractors_dropped += 1
            continue
        try:
            model = models.get(m, category)
        except NocsFormatError as e:
            if m.class_id == 0:
                res_f.distractors_dropped += 1
            else:
                drop(i, f"no usable model: {e}")
            continue
        # Our NOCS of this instance: the dataset's NOCS moved by the model's normalisation.
        nocs_out[sel] = np.clip(model.s0 * (coord[sel] + model.T0), -0.5, 0.5)
        pts, pix = backproject(depth_t, K_t, torch.from_numpy(valid))
        src = torch.from_numpy(nocs_out[pix[:, 0].numpy(), pix[:, 1].numpy()].astype(np.float64))
        pose = None
        if gt is not None and m.class_id > 0:
            cand = [j for j in range(len(gt["class_ids"])) if j not in gt_used and gt["class_ids"][j] == m.class_id]
            if cand:
                l1 = [float(np.abs(gt["bboxes"][j] - np.asarray(boxes[i], np.float64)).sum()) for j in cand]
                best = int(np.argmin(l1))
                if l1[best] <= GT_BOX_L1:
                    j = cand[best]
                    try:
                        s_g, R_g, t_g = decompose_srt(gt["RTs"][j])
                    except ValueError as e:
                        res_f.warnings.append(f"{gt['path']}: entry {j}: {e}; RANSAC used for instance {i}")
                    else:
                        gt_used.add(j)
                        s_n, t_n = relabel_pose(s_g, R_g, t_g, model.T0, model.s0)
                        hv = bool(gt["handle"][j]) if gt["handle"] is not None else None
                        pose = (s_n, R_g, t_n, "gt_pickle", hv)
        if pose is None:
            gen = torch.Generator().manual_seed(stable_seed(opts.seed, rel, i))
            res = ransac_umeyama(src, pts, generator=gen)
            if not res.success:
                nocs_out[sel] = 0.0
                drop(i, f"RANSAC-Umeyama fit failed (best inlier ratio {res.inlier_ratio:.2f})")
                continue
            pose = (float(res.scale), res.R.numpy(), res.t.numpy(), "ransac", None)
        s, R, t, source, hv = pose
        if not (np.isfinite(s) and s > 0 and np.all(np.isfinite(t)) and t[2] > 0):
            nocs_out[sel] = 0.0
            drop(i, f"implausible pose (s {s:.4g}, t {np.round(t, 4).tolist()})")
            continue
        if category != "mug":
            hv = True
        elif hv is None:
            hv = handle_pixels(nocs_out, valid, model.body_radius) >= opts.handle_min_pixels
        mask_out[sel] = i
        res_f.rows.append({"index": i, "category": m.class_id, "model": model.key, "R": np.asarray(R, np.float64),
                     "t": np.asarray(t, np.float64), "s": float(s), "size": model.size, "handle_visible": bool(hv),
                     "visible_pixels": n})
        res_f.prov.append({"index": i, "inst_id": i, "class_id": m.class_id, "model": model.key, "pose": source})
    return res_f


# ----------------------------------------------------------------------------- driver


def _intrinsics(root: Path, kind: str, sub: str, intrinsics) -> tuple[np.ndarray, Optional[tuple[int, int]], str]:
    """(K, image size it belongs to or None, where it came from)."""
    if intrinsics is not None:
        K = np.asarray(intrinsics, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"intrinsics must be a 3x3 [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
        return K, None, "argument"
    man = root / EXPORT_MANIFEST
    if man.is_file():
        try:
            entry = json.loads(man.read_text())["splits"][f"{_KIND_DIR[kind]}/{sub}"]
            return np.asarray(entry["intrinsics"], np.float64), tuple(entry["image_size"]), str(man)
        except KeyError:
            pass
        except (ValueError, TypeError) as e:
            raise ValueError(f"{man}: unreadable ({e})") from None
    return (CAMERA_INTRINSICS if kind == "camera" else REAL_INTRINSICS).copy(), NOCS_IMAGE_SIZE, f"NOCS {kind} default"


def _prepare_out(out: Path, overwrite: bool) -> None:
    from datagen.shards import remove_leftovers
    from drpose.data.format import SHARD_GLOB, sidecar_path

    out.mkdir(parents=True, exist_ok=True)
    shards = sorted(out.glob(SHARD_GLOB))
    existing = shards + [p for p in (out / "dataset.json", out / PROVENANCE_FILE) if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{out} already holds a dataset ({existing[0].name}); pass overwrite=True to replace it")
    for p in existing + [sidecar_path(p) for p in shards]:
        p.unlink(missing_ok=True)
    remove_leftovers(out)


def import_nocs(
    root: str | Path,
    split: str,
    out: str | Path,
    *,
    trust_pickles: bool = False,
    gt_dir: str | Path | None = None,
    intrinsics: Optional[np.ndarray] = None,
    frames_per_shard: int = 50,
    n_points: int = MIN_MODEL_POINTS,
    max_frames: Optional[int] = None,
    min_depth_pixels: int = MIN_DEPTH_PIXELS,
    max_box: tuple[int, int] = MAX_BOX,
    handle_min_pixels: int = 20,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = False,
    log: Optional[Callable[[str], None]] = None,
) -> ImportSummary:
    """Convert one NOCS split into a drpose-shards dataset at ``out``.

    Args:
        root: the NOCS directory (holds ``CAMERA/``, ``Real/``, ``obj_models/``).
        split: ``camera_train | camera_val | real_train | real_test``.
        out: dataset directory to write (``dataset.json``, ``shard-*.h5``, ``nocs_frames.jsonl``).
        trust_pickles: allow reading pickles: NOCS GT pickles in ``gt_dir`` and SPD's
            ``obj_models/<split>.pkl`` model points (fallback for a missing mesh). Without it
            a pickle is never opened; a given ``gt_dir`` is refused.
        gt_dir: folder of NOCS GT/result pickles (``*_<folder>_<img>.pkl``); their poses and
            handle visibility replace the RANSAC fit of matched instances. Default with
            ``trust_pickles`` on a val/test split: ``root/gts/<val|real_test>`` or
            ``root/results/nocs_results/<val|real_test>``, whichever exists.
        intrinsics: 3x3 K; default: ``root/drpose_export.json`` (our exports), else the NOCS
            CAMERA / REAL275 intrinsics.
        frames_per_shard, n_points: shard size and surface points sampled per mesh model.
        max_frames: convert at most the first N image prefixes (sorted), e.g. for a quick look.
        min_depth_pixels, max_box, handle_min_pixels: SPD's filters and our mug-handle rule.
        seed: seeds the RANSAC samples (per image and instance).
        overwrite: replace a dataset already at ``out`` (else FileExistsError).
        log: callable for progress messages (default: none).

    Returns:
        ImportSummary with counts and every problem (frame errors and drops name file and reason).

    Raises:
        ValueError: bad split/arguments, ``gt_dir`` without ``trust_pickles``, images whose size
            does not fit the default intrinsics. FileNotFoundError: the split or its models are absent.
    """
    from datagen.shards import FrameRecord, ShardBuffer, write_dataset_index

    t_start = time.perf_counter()
    log = log or (lambda msg: None)
    root, out = Path(root), Path(out)
    kind, sub, our_split = parse_nocs_split(split)
    if frames_per_shard < 1 or n_points < MIN_MODEL_POINTS or min_depth_pixels < 0 or handle_min_pixels < 1:
        raise ValueError(f"frames_per_shard >= 1, n_points >= {MIN_MODEL_POINTS}, min_depth_pixels >= 0 and "
                         "handle_min_pixels >= 1")
    if gt_dir is not None and not trust_pickles:
        raise ValueError(f"gt_dir {gt_dir}: NOCS GT files are pickles, which can run arbitrary code; refusing to "
                         "read them unless trust_pickles=True (--trust-pickles)")
    split_dir = root / _KIND_DIR[kind] / sub
    if not split_dir.is_dir():
        raise FileNotFoundError(f"{split_dir}: not found (expected the NOCS layout <root>/{_KIND_DIR[kind]}/{sub}/<folder>/<img>_*)")
    models = _ModelStore(root, kind, sub, n_points, trust_pickles)
    if not models.available():
        raise FileNotFoundError(f"{root / 'obj_models'}: no model folder for {split} (expected obj_models/"
                                + (f"{sub}/<synset>/<model_id>/model.obj)" if kind == "camera" else f"real_{sub}/<name>.obj)"))
    if gt_dir is None and trust_pickles and sub != "train":
        gt_dir = next((d for d in default_gt_dirs(root, kind, sub) if d.is_dir()), None)
        if gt_dir is not None:
            log(f"{split}: using NOCS GT pickles in {gt_dir}")
    gt_index = {}
    if gt_dir is not None:
        gt_dir = Path(gt_dir)
        if not gt_dir.is_dir():
            raise FileNotFoundError(f"gt_dir {gt_dir}: not a folder")
        gt_index = _gt_index(gt_dir)
    K, K_size, K_from = _intrinsics(root, kind, sub, intrinsics)
    _prepare_out(out, overwrite)

    frames = list_nocs_frames(split_dir)
    if max_frames is not None:
        frames = frames[: max(0, int(max_frames))]
    summary = ImportSummary(out=out, split=split, dataset_split=our_split, frames_found=len(frames))
    opts = _Options(kind, K, min_depth_pixels, tuple(max_box), handle_min_pixels, seed)
    log(f"{split}: {len(frames)} image(s) under {split_dir}; intrinsics from {K_from}")

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(frames), unit="frame", desc=f"import {split}", dynamic_ncols=True)
    shards = ShardBuffer(out, frames_per_shard, K=K, split=our_split, extra={"source": f"nocs:{split}"})
    all_models: dict[str, NocsModel] = {}
    image_size: Optional[tuple[int, int]] = None
    n_done = 0
    prov_tmp = out / f".tmp-{PROVENANCE_FILE}.{os.getpid()}"
    prov_f = open(prov_tmp, "w")

    try:
        for folder, img, files in frames:
            rel = f"{_KIND_DIR[kind]}/{sub}/{folder}/{img}"
            gt = None
            gt_path = gt_index.get((folder, str(int(img))))
            if gt_path is not None:
                try:
                    gt = _read_gt(gt_path)
                    gt["path"] = str(gt_path)
                except NocsFormatError as e:
                    summary.warnings.append(f"{e}; RANSAC poses used for {rel}")
            try:
                fr = _convert_frame(files, rel, opts, models, gt)
                h, w = fr.mask.shape
                if image_size is None:
                    if K_size is not None and (w, h) != tuple(K_size):
                        raise ValueError(f"{rel}: images are {w}x{h} but the intrinsics ({K_from}) belong to "
                                         f"{K_size[0]}x{K_size[1]}; pass intrinsics=")
                    image_size = (w, h)
                elif (w, h) != image_size:
                    raise NocsFormatError(files["mask"], f"size {w}x{h} differs from the split's {image_size[0]}x{image_size[1]}")
            except NocsFormatError as e:
                summary.frame_errors.append({"path": e.path, "reason": e.reason})
                log(f"skipping frame: {e}")
            except _Filtered as e:
                summary.frames_filtered.append({"path": rel, "reason": str(e)})
            else:
                used = {r["model"]: all_models.setdefault(r["model"], models.cache[r["model"]]) for r in fr.rows}
                for p in fr.prov:
                    summary.pose_sources[p["pose"]] = summary.pose_sources.get(p["pose"], 0) + 1
                summary.instances_dropped += fr.dropped
                summary.distractors_dropped += fr.distractors_dropped
                summary.warnings += fr.warnings
                shards.add(FrameRecord(frame_index=n_done, color=fr.color, depth_mm=fr.depth, mask=fr.mask,
                                       nocs=fr.nocs, camera_pose=np.eye(4), instances=fr.rows),
                           {k: {"points": m.points, "category": m.category, "source": m.source} for k, m in used.items()})
                prov_f.write(json.dumps({"frame": n_done, "image": rel, "instances": fr.prov}) + "\n")
                summary.instances += len(fr.rows)
                n_done += 1
            if bar is not None:
                bar.update(1)
        shards.flush()
        prov_f.close()
        os.replace(prov_tmp, out / PROVENANCE_FILE)
    finally:
        if not prov_f.closed:
            prov_f.close()
        if prov_tmp.exists():
            prov_tmp.unlink()
        if bar is not None:
            bar.close()

    if image_size is None:
        image_size = tuple(K_size) if K_size is not None else NOCS_IMAGE_SIZE
    summary.skipped_models = list(models.skipped)
    cats = [{"id": i, "name": n, "symmetry": "y" if n in NOCS_SYMMETRIC else "none"}
            for i, n in enumerate(NOCS_CLASSES, start=1)]
    W, H = image_size
    config = {
        "source": "nocs",
        "nocs": {"root": str(root.resolve()), "split": split, "trust_pickles": trust_pickles,
                 "gt_dir": None if gt_dir is None else str(Path(gt_dir).resolve()), "intrinsics_from": K_from,
                 "min_depth_pixels": min_depth_pixels, "max_box": list(max_box), "max_frames": max_frames,
                 "pose": "ransac_umeyama" + (" | gt_pickle" if gt_dir is not None else ""),
                 "nocs_map": "8-bit coord map (quantised to 1/255)"},
        # Measured data: depth may be missing inside masks and NOCS is 8-bit, so the validator
        # must use its noise tolerances.
        "noise": {"enabled": True},
        "camera": {"width": W, "height": H, "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                   "cy": float(K[1, 2])},
        "render": {"completion_points": n_points, "handle_min_pixels": handle_min_pixels},
    }
    write_dataset_index(
        out, split=our_split, seed=seed, config=config, categories=cats, K=K, image_size=image_size,
        num_frames=n_done, frames_per_shard=frames_per_shard, expected_shards=math.ceil(n_done / frames_per_shard),
        skipped=summary.skipped_models,
        models={k: {"category": m.category, "source": m.source, "split": our_split} for k, m in sorted(all_models.items())},
        verified=shards.digests, log=log,
    )
    summary.frames_converted, summary.shards, summary.models = n_done, len(shards.digests), len(all_models)
    summary.seconds = time.perf_counter() - t_start
    return summary
