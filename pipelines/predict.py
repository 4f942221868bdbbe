"""Predict poses and sizes with a trained run: one RGB-D frame, or a folder of them (``drpose-pipeline predict``).

Inputs of a frame (every error names the offending file; docs/inference.md):

* ``depth``: a single-channel image (16-bit PNG, TIFF, ...) or a ``.npy`` array; metres =
  raw value x ``depth_scale`` (default: the camera file's, else 0.001: millimetres; pass 1 for
  depth already in metres). 0 / non-finite = no depth.
* the instances, one of:

  * ``masks`` with ``categories``: an instance-id image (8- or 16-bit single-channel PNG, or
    ``.npy``): 0 = background, k = the k-th instance; ``categories[k-1]`` is instance k's
    category name. Values above ``len(categories)`` are an error; a listed instance with no
    pixels is reported with status ``too_few_points``.
  * ``detections``: a COCO results JSON (:mod:`drpose.eval.detections`; Mask R-CNN, YOLO-seg,
    SAM + a classifier), detections under ``min_score`` dropped;
  * neither: the run's segmenter (``segment/model.pt``) finds them, with categories and scores.
* ``color``: RGB image of the same size; required for the segmenter, else used only for the overlay.
* the camera, one of: ``camera`` (a camera file, :func:`drpose.camera.read_camera`, or a
  :class:`~drpose.camera.Camera`: its size must be the frame's, its distortion is undone);
  ``intrinsics`` (``'fx,fy,cx,cy'`` or a 3x3 matrix, taken to fit any frame size); or neither:
  the run's camera (``inference.json``, the synthetic data's), and a frame of another size is an
  error, never a guess.

Settings (sizes, completion categories, ...) come from the run's ``inference.json``
(:class:`drpose.inference.InferenceSpec`) through :meth:`PoseEstimator.from_run`.

Outputs of :func:`predict_frame`: a JSON object (``out_json``) with the inputs and, per instance, ``instance`` (k),
``category``, ``category_id``, ``score``, ``status``, ``sRT`` (4x4, x_cam = s R x_nocs + t,
metres), ``R``, ``t``, ``scale``, ``size`` (NOCS extents), ``metric_size`` (metres),
``num_points``, ``inlier_ratio``, ``centroid`` (mask centroid, pixels u, v); NaN (failed
fits) are written as null; ``mask_source`` says whose masks they are (``user`` | ``detections`` |
``segmenter``).
The overlay PNG (``out_png``) draws each instance's mask outline, the 3D box and axes (x red,
y green, z blue) of each fitted one, and its category and score, on the colour image, or on a
colour map of the depth when no colour is given.

:func:`predict_folder` loads the networks once and runs every frame of a folder (colour and
depth paired by file stem, :func:`find_frames`), writing ``predictions.jsonl`` (the ``pred_*``
fields ``evaluate`` reads, :func:`prediction_record`), an overlay per frame and ``summary.json``
(counts, frames/s, seconds per step). A frame that fails (unreadable file, no valid depth, another
size than the camera's) is reported and skipped; a malformed detections file stops the run.
"""
from __future__ import annotations

import json
import math
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np

from drpose.camera import Camera, CameraError, camera_from_matrix, read_camera
from drpose.estimator import EstimatorInputError, InstanceResult, PoseEstimator
from drpose.eval.detections import CocoDetections, Detection, decode_detections, read_coco_detections
from drpose.inference import InferenceSpecError, read_inference_spec
from drpose.utils.io import atomic_path, natural_key, write_json_atomic, write_text_atomic

__all__ = ["PredictInputError", "predict_frame", "predict_folder", "find_frames", "FramePaths", "prediction_record",
           "resolve_camera", "load_depth", "load_instance_mask", "load_color", "parse_intrinsics",
           "intrinsics_from_run", "render_overlay", "STEPS"]

# The steps of a frame that predict_folder times (summary.json "step_seconds").
STEPS = ("reading", "segmentation", "points", "networks", "fitting", "writing")
DEFAULT_DEPTH_SCALE = 0.001  # millimetres, the common 16-bit depth PNG unit


class PredictInputError(ValueError):
    """An input file or argument of :func:`predict_frame` is unreadable or inconsistent."""


def _read_array(path: Path, what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise PredictInputError(f"{path}: {what} file not found")
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path, allow_pickle=False)
        from PIL import Image

        with Image.open(path) as im:
            im.load()
            return np.asarray(im)
    except PredictInputError:
        raise
    except Exception as e:  # noqa: BLE001 - any unreadable file is reported the same way
        raise PredictInputError(f"{path}: cannot read {what} ({_read_reason(e)})") from None


def _read_reason(e: BaseException) -> str:
    """Why an image or array file could not be read, without repeating its path."""
    from PIL import UnidentifiedImageError

    if isinstance(e, UnidentifiedImageError):
        return "not an image file PIL can decode"
    if isinstance(e, OSError) and e.errno is not None:
        from drpose.utils.errors import oserror_words

        return oserror_words(e)
    return f"{type(e).__name__}: {e}"


def load_depth(path: str | Path, depth_scale: float = 0.001) -> np.ndarray:
    """(H, W) float32 metres = raw values x ``depth_scale``."""
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise PredictInputError(f"depth_scale must be > 0, got {depth_scale}")
    a = _read_array(Path(path), "depth")
    if a.ndim != 2:
        raise PredictInputError(f"{path}: depth must be a single-channel image, got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise PredictInputError(f"{path}: depth must hold numbers, got {a.dtype}")
    d = a.astype(np.float64) * depth_scale
    d[~np.isfinite(d)] = 0.0
    if not (d > 0).any():
        raise PredictInputError(f"{path}: depth has no valid (> 0) pixel")
    return d.astype(np.float32)


def load_instance_mask(path: str | Path, num_instances: int, shape: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) int64 instance ids (0 background, 1..num_instances)."""
    a = _read_array(Path(path), "masks")
    if a.ndim != 2 or not (np.issubdtype(a.dtype, np.integer) or a.dtype == bool):
        raise PredictInputError(f"{path}: masks must be a single-channel integer instance-id image "
                                f"(0 = background, k = instance k), got {a.dtype} {a.shape}")
    m = a.astype(np.int64)
    if shape is not None and m.shape != tuple(shape):
        raise PredictInputError(f"{path}: masks are {m.shape[1]}x{m.shape[0]} but the depth is {shape[1]}x{shape[0]}")
    hi = int(m.max(initial=0))
    if m.min(initial=0) < 0 or hi > num_instances:
        raise PredictInputError(f"{path}: instance id {hi} but only {num_instances} categories were given "
                                f"(one name per instance 1..{num_instances})")
    return m


def load_color(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise PredictInputError(f"{path}: color file not found")
    try:
        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"))
    except Exception as e:  # noqa: BLE001
        raise PredictInputError(f"{path}: cannot read color ({_read_reason(e)})") from None
    if rgb.shape[:2] != tuple(shape):
        raise PredictInputError(
            f"{path}: color is {rgb.shape[1]}x{rgb.shape[0]} but the depth is {shape[1]}x{shape[0]}")
    return rgb


def parse_intrinsics(value: str | Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """'fx,fy,cx,cy' or a 3x3 matrix -> (3, 3) float64."""
    if isinstance(value, str):
        try:
            vals = [float(v) for v in value.replace(" ", "").split(",")]
        except ValueError:
            raise PredictInputError(f"intrinsics {value!r}: expected 'fx,fy,cx,cy' numbers") from None
        if len(vals) != 4:
            raise PredictInputError(f"intrinsics {value!r}: expected 4 numbers 'fx,fy,cx,cy', got {len(vals)}")
        fx, fy, cx, cy = vals
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        K = np.asarray(value, np.float64)
        if K.shape != (3, 3):
            raise PredictInputError(f"intrinsics must be 'fx,fy,cx,cy' or 3x3, got shape {K.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise PredictInputError(f"intrinsics must be finite with positive focal lengths, got {K.tolist()}")
    return K


def intrinsics_from_run(run_dir: str | Path) -> np.ndarray:
    """(3, 3) camera of the run's inference spec (``inference.json`` -> ``camera``, the data config's)."""
    try:
        spec = read_inference_spec(run_dir)
    except InferenceSpecError as e:
        raise PredictInputError(f"{e}; or pass intrinsics 'fx,fy,cx,cy'") from None
    return np.array(spec.camera.matrix())


def render_overlay(base: np.ndarray, K: np.ndarray, instances: list[dict[str, Any]], results: list,
                   masks: np.ndarray | None = None) -> np.ndarray:
    """Draw each instance on ``base`` (H, W, 3) uint8: its mask outline (``masks`` (N, H, W) bool,
    when given), the 3D box and axes of fitted instances and a label (category, score, status)."""
    from drpose.viz import draw_masks, draw_pose, draw_text, instance_colors

    colors = instance_colors(max(len(results), 1))
    img = base.copy() if masks is None else draw_masks(base, masks, colors, alpha=0.2)
    h, w = img.shape[:2]
    for k, (info, r) in enumerate(zip(instances, results)):
        label = f"{info['instance']}:{r.category} {r.score:.2f}" + ("" if r.ok else f" ({r.status})")
        if r.ok:
            img = draw_pose(img, K, r.scale, r.R, r.t, r.size, color=tuple(int(c) for c in colors[k]), width=2)
            z = r.t[2]
            u, v = (K[0, 0] * r.t[0] / z + K[0, 2], K[1, 1] * r.t[1] / z + K[1, 2]) if z > 0 else (0, 0)
        else:
            u, v = info["centroid"]
        # keep the label inside the image (the default bitmap font is ~6 px per character)
        xy = (int(np.clip(u, 0, max(w - 6 * len(label) - 2, 0))), int(np.clip(v, 0, max(h - 12, 0))))
        img = draw_text(img, label, xy=xy, color=tuple(int(c) for c in colors[k]))
    return img


# ---------------------------------------------------------------------------------------------- camera
def _file_camera(camera: str | Path | Camera | None) -> Optional[Camera]:
    if camera is None or isinstance(camera, Camera):
        return camera
    return read_camera(camera)


def _depth_scale(depth_scale: Optional[float], camera: Optional[Camera]) -> float:
    """The depth unit: the given one, else the camera file's, else millimetres; a conflict is an error."""
    if depth_scale is None:
        return camera.depth_scale if camera is not None and camera.depth_scale is not None else DEFAULT_DEPTH_SCALE
    if camera is not None and camera.depth_scale is not None and not math.isclose(depth_scale, camera.depth_scale,
                                                                                  rel_tol=1e-9):
        raise PredictInputError(f"{camera.source}: depth_scale is {camera.depth_scale:g} but a depth scale of "
                                f"{depth_scale:g} was given; give one of them")
    return float(depth_scale)


def _run_camera(est: PoseEstimator, run_dir: str | Path) -> Camera:
    if est.camera is not None:
        return est.camera
    try:
        c = read_inference_spec(run_dir).camera
    except InferenceSpecError as e:
        raise PredictInputError(f"{e}; or pass a camera file or intrinsics 'fx,fy,cx,cy'") from None
    src = f"the run's camera, {Path(run_dir) / 'inference.json'}"
    return Camera(c.width, c.height, c.fx, c.fy, c.cx, c.cy, source=src)


def resolve_camera(shape: tuple[int, int], *, camera: Optional[Camera] = None,
                   intrinsics: str | Sequence[Sequence[float]] | np.ndarray | None = None,
                   run_camera: Optional[Camera] = None, path: str | Path | None = None) -> Camera:
    """The camera of a frame of ``shape`` (H, W) whose depth is ``path``.

    ``camera`` (a camera file's) must have the frame's size; ``intrinsics`` ('fx,fy,cx,cy' or 3x3)
    carry no size and fit any frame; otherwise the run's camera, which must have the frame's size
    (a frame from another camera with the synthetic K would give silently wrong poses).
    """
    if camera is not None:
        camera.check_image(shape, "depth", path)
        return camera
    if intrinsics is not None:
        return camera_from_matrix(parse_intrinsics(intrinsics), shape[1], shape[0], source="intrinsics")
    if run_camera is None:
        raise PredictInputError("no camera: pass a camera file or intrinsics 'fx,fy,cx,cy'")
    run_camera.check_image(shape, "depth", path, hint=": give this camera's intrinsics (--camera FILE, or "
                                                      "--intrinsics fx,fy,cx,cy)")
    return run_camera


# ---------------------------------------------------------------------------------------------- one frame
@contextmanager
def _timed(timer: dict[str, float], key: str) -> Iterator[None]:
    t = time.perf_counter()
    try:
        yield
    finally:
        timer[key] = timer.get(key, 0.0) + time.perf_counter() - t


@dataclass
class _Instances:
    """Given instances of a frame: masks (N, H, W) bool, class_ids (N,) 1-based, scores (N,) or None."""

    masks: np.ndarray
    class_ids: np.ndarray
    scores: Optional[np.ndarray]
    source: str


def _user_masks(path: str | Path, cats: Sequence[int], shape: tuple[int, int]) -> _Instances:
    inst = load_instance_mask(path, len(cats), shape)
    masks = inst[None] == np.arange(1, len(cats) + 1)[:, None, None]
    return _Instances(masks, np.asarray(cats, np.int64), None, "user")


def _coco_instances(dets: Sequence[Detection], shape: tuple[int, int], frame: str, min_score: float) -> _Instances:
    fd = decode_detections(dets, shape, frame=frame, min_score=min_score)
    return _Instances(fd.masks, fd.class_ids, fd.scores, "detections")


def _check_min_score(min_score: float) -> float:
    if not (isinstance(min_score, (int, float)) and 0.0 <= min_score <= 1.0):
        raise PredictInputError(f"--min-score (min_score) must be in [0, 1], got {min_score!r}")
    return float(min_score)


def _category_ids(categories: Sequence[str], run_categories: Sequence[str], run_dir: str | Path) -> list[int]:
    cats = [str(c).strip() for c in categories]
    unknown = [c for c in cats if c not in run_categories]
    if unknown:
        raise PredictInputError(f"categories {unknown} are not categories of the run {Path(run_dir)} "
                                f"({', '.join(run_categories)})")
    return [list(run_categories).index(c) + 1 for c in cats]


def _estimate(est: PoseEstimator, depth: np.ndarray, color: Optional[np.ndarray], cam: Camera,
              given: Optional[_Instances], seed: int, timer: dict[str, float]
              ) -> tuple[list[InstanceResult], np.ndarray, str]:
    """(results, masks (N, H, W), mask source) of one frame; ``timer`` gains the step times."""
    if given is None:
        if est.segmenter is None:
            raise PredictInputError(f"{_segmenter_path(est)}: missing, so the run cannot find instances itself; "
                                    "train its segment stage or pass masks and categories, or detections")
        if color is None and est.segmenter.inputs != "depth":
            raise PredictInputError("--color is required without --masks (the run's segmenter reads colour)")
        with _timed(timer, "segmentation"):
            dets = est.detect(color, depth)
        given = _Instances(dets.masks, dets.class_ids, dets.scores, "segmenter")
    results: list[InstanceResult] = []
    if len(given.class_ids):
        masks = est.pose_masks(given.masks, depth) if given.source == "segmenter" else given.masks
        results = est.estimate(depth, masks, given.class_ids, given.scores, cam, seed=seed)
        lt = est.last_timings  # the estimator's own stage clock
        timer["points"] = timer.get("points", 0.0) + lt.get("points", 0.0)
        timer["networks"] = timer.get("networks", 0.0) + sum(lt.get(k, 0.0) for k in
                                                              ("completion", "deformation", "registration"))
        timer["fitting"] = timer.get("fitting", 0.0) + lt.get("ransac", 0.0)
    return results, given.masks, given.source


def _segmenter_path(est: PoseEstimator) -> Path:
    return Path(est.run_dir or ".") / "segment" / "model.pt"


def _instances_json(results: Sequence[InstanceResult], masks: np.ndarray) -> list[dict[str, Any]]:
    out = []
    for k, r in enumerate(results, 1):
        ys, xs = np.nonzero(masks[k - 1])
        centroid = (float(xs.mean()), float(ys.mean())) if len(xs) else (0.0, 0.0)
        out.append({"instance": k, **r.to_json(), "centroid": list(centroid)})
    return out


def _write_overlay(path: str | Path, color: Optional[np.ndarray], depth: np.ndarray, cam: Camera,
                   instances: list[dict[str, Any]], results: Sequence[InstanceResult], masks: np.ndarray) -> None:
    from PIL import Image

    from drpose.viz import depth_to_rgb

    base = color if color is not None else depth_to_rgb(depth)
    img = render_overlay(base, cam.K, instances, list(results), masks)
    with atomic_path(path, suffix=".png") as tmp:
        Image.fromarray(img).save(tmp, format="PNG")


def predict_frame(
    run_dir: str | Path,
    depth_path: str | Path,
    masks_path: str | Path | None = None,
    categories: Sequence[str] | None = None,
    color_path: str | Path | None = None,
    intrinsics: str | Sequence[Sequence[float]] | np.ndarray | None = None,
    depth_scale: float | None = None,
    out_json: str | Path | None = None,
    out_png: str | Path | None = None,
    *,
    camera: str | Path | Camera | None = None,
    detections: str | Path | None = None,
    min_score: float = 0.0,
    scores: Sequence[float] | None = None,
    device: str = "auto",
    seed: int = 0,
    estimator: PoseEstimator | None = None,
) -> dict[str, Any]:
    """Estimate the pose and size of every instance of one frame.

    Args:
        run_dir: trained run directory (``runs/<name>/``).
        depth_path, masks_path, color_path: input files (see the module docstring).
        masks_path, categories: the user's instance masks and the category name of each
            (instance k -> categories[k-1]); both or neither. Without them (and without
            ``detections``) the run's segmenter finds the instances (masks, categories, scores).
        intrinsics: 'fx,fy,cx,cy' or 3x3 (any frame size); or None.
        depth_scale: metres per raw depth unit (None: the camera file's, else 0.001).
        out_json, out_png: where to write the result JSON and the overlay (None: skip).
        camera: a camera file (drpose YAML, ROS camera_info YAML, librealsense JSON) or a
            :class:`drpose.camera.Camera`; None with no ``intrinsics``: the run's camera.
        detections: a COCO results JSON of this frame's detections.
        min_score: detections of ``detections`` below it are dropped.
        scores: per-instance scores of the user's masks (default 1).
        estimator: a loaded estimator to reuse (else loaded from ``run_dir``).

    Returns:
        The JSON object (also written to ``out_json``).
    """
    if (masks_path is None) != (not categories):
        raise PredictInputError("give --masks and --categories together (user masks), or neither (the run's "
                                "segmenter finds the instances)")
    if masks_path is not None and detections is not None:
        raise PredictInputError("give --masks (with --categories) or --detections, not both")
    if camera is not None and intrinsics is not None:
        raise PredictInputError("give --camera or --intrinsics, not both")
    min_score = _check_min_score(min_score)
    cam_file = _file_camera(camera)
    scale = _depth_scale(depth_scale, cam_file)
    depth = load_depth(depth_path, scale)
    if cam_file is not None:
        cam_file.check_image(depth.shape, "depth", depth_path)
    color = load_color(color_path, depth.shape) if color_path is not None else None
    est = estimator if estimator is not None else PoseEstimator.from_run(run_dir, device=device, seed=seed)
    run_cam = None if cam_file is not None or intrinsics is not None else _run_camera(est, run_dir)
    cam = resolve_camera(depth.shape, camera=cam_file, intrinsics=intrinsics, run_camera=run_cam, path=depth_path)
    given = None
    if masks_path is not None:
        given = _user_masks(masks_path, _category_ids(categories, est.categories, run_dir), depth.shape)
        if scores is not None:
            if len(scores) != len(given.class_ids):
                raise PredictInputError(f"{len(scores)} scores for {len(given.class_ids)} instances")
            given.scores = np.asarray(scores, np.float64)
    elif detections is not None:
        dets = read_coco_detections(detections, est.categories).single_frame()
        given = _coco_instances(dets, depth.shape, f"the frame {depth_path}", min_score)
    results, masks, source = _estimate(est, depth, color, cam, given, seed, {})
    instances = _instances_json(results, masks)
    out: dict[str, Any] = {
        "run": str(run_dir),
        "depth": str(depth_path),
        "masks": None if masks_path is None else str(masks_path),
        "detections": None if detections is None else str(detections),
        "mask_source": source,
        "color": None if color_path is None else str(color_path),
        "depth_scale": float(scale),
        "K": cam.K.tolist(),
        "camera": cam.to_json(),
        "image_size": [int(depth.shape[1]), int(depth.shape[0])],
        "instances": instances,
    }
    if out_json is not None:
        write_text_atomic(out_json, json.dumps(out, indent=1, allow_nan=False) + "\n")
    if out_png is not None:
        _write_overlay(out_png, color, depth, cam, instances, results, masks)
    return out


# ---------------------------------------------------------------------------------------------- a folder
_EXTENSIONS = {"color": (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"),
               "depth": (".png", ".tif", ".tiff", ".npy"),
               "masks": (".png", ".tif", ".tiff", ".npy")}
_FLAT = re.compile(r"(.+)_(color|depth|mask)")  # NOCS's file names: <stem>_color.png, <stem>_depth.png, ...
_COCO_IMAGES = "images"  # the colour folder of `drpose-data export-coco --depth`, used when color/ is absent
_LAYOUTS = ("color/<stem>.png (or images/<stem>.png) + depth/<stem>.png (+ masks/<stem>.png), or <stem>_color.png "
            "+ <stem>_depth.png (+ <stem>_mask.png)")


@dataclass
class FramePaths:
    """The files of one frame of an input folder (lists: two files of a kind are the frame's error)."""

    stem: str
    color: list[Path] = field(default_factory=list)
    depth: list[Path] = field(default_factory=list)
    masks: list[Path] = field(default_factory=list)

    def one(self, kind: str) -> Optional[Path]:
        files = getattr(self, kind)
        if len(files) > 1:
            raise PredictInputError(f"{files[0].parent}: frame {self.stem!r} has {len(files)} {kind} files "
                                    f"({', '.join(p.name for p in files)}); keep one")
        return files[0] if files else None


def find_frames(input_dir: str | Path) -> list[FramePaths]:
    """The frames of a folder, paired by file stem, in natural stem order.

    Layouts: sub-folders ``color/`` (or, without it, ``images/``: the layout ``drpose-data
    export-coco --depth`` writes), ``depth/`` and optionally ``masks/`` holding ``<stem>.<ext>``
    (used when ``depth/`` exists), else flat files ``<stem>_color.<ext>``, ``<stem>_depth.<ext>``,
    ``<stem>_mask.<ext>``. Colour: png, jpg, bmp, tif; depth and masks: png, tif, npy. A stem
    with colour or depth is a frame (a missing partner is that frame's error); other files are ignored.
    """
    d = Path(input_dir)
    if not d.is_dir():
        raise PredictInputError(f"{d}: input folder " + ("is not a folder" if d.exists() else "not found"))
    frames: dict[str, FramePaths] = {}

    def add(kind: str, stem: str, p: Path) -> None:
        if p.suffix.lower() in _EXTENSIONS[kind] and p.is_file():
            getattr(frames.setdefault(stem, FramePaths(stem)), kind).append(p)

    if (d / "depth").is_dir():
        for kind in _EXTENSIONS:
            sub = d / kind
            if kind == "color" and not sub.is_dir():
                sub = d / _COCO_IMAGES  # drpose-data export-coco's layout: images/ + depth/ (--depth)
            if sub.is_dir():
                for p in sorted(sub.iterdir()):
                    add(kind, p.stem, p)
    else:
        for p in sorted(d.iterdir()):
            m = _FLAT.fullmatch(p.stem)
            if m:
                add("masks" if m[2] == "mask" else m[2], m[1], p)
    return [frames[s] for s in sorted(frames, key=natural_key) if frames[s].color or frames[s].depth]


def prediction_record(frame: str | int, results: Sequence[InstanceResult], **extra: Any) -> dict[str, Any]:
    """One ``predictions.jsonl`` line of a frame without ground truth.

    The ``pred_*`` fields of docs/evaluation.md (``pred_class_ids``, ``pred_RTs`` (null for a failed
    fit), ``pred_scales`` (NOCS extents), ``pred_scores``) plus ``pred_categories``, ``pred_status``,
    ``pred_metric_sizes`` (metres) and ``pred_num_points``; the ``gt_*`` fields are absent: add a
    frame's ground truth under them to score it with ``drpose-pipeline evaluate --predictions``.
    """
    js = [r.to_json() for r in results]
    return {"frame": frame, **extra,
            "pred_class_ids": [j["category_id"] for j in js],
            "pred_categories": [j["category"] for j in js],
            "pred_RTs": [j["sRT"] for j in js],
            "pred_scales": [j["size"] for j in js],
            "pred_scores": [j["score"] for j in js],
            "pred_status": [j["status"] for j in js],
            "pred_metric_sizes": [j["metric_size"] for j in js],
            "pred_num_points": [j["num_points"] for j in js]}


def _frame_ids(stems: Sequence[str]) -> list[Optional[int]]:
    """Integer image ids of numeric stems ('000012' -> 12), for COCO files that name frames by image_id."""
    return [int(s) if s.isdigit() else None for s in stems]


def predict_folder(
    run_dir: str | Path,
    input_dir: str | Path,
    out_dir: str | Path,
    *,
    camera: str | Path | Camera | None = None,
    intrinsics: str | Sequence[Sequence[float]] | np.ndarray | None = None,
    depth_scale: float | None = None,
    categories: Sequence[str] | None = None,
    detections: str | Path | None = None,
    min_score: float = 0.0,
    overlays: bool = True,
    progress: bool = True,
    device: str = "auto",
    seed: int = 0,
    estimator: PoseEstimator | None = None,
    warn: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Predict every frame of ``input_dir`` (:func:`find_frames`) with networks loaded once.

    Instances per frame: the run's segmenter; or ``categories`` with each frame's mask file
    (instance k -> categories[k-1], the same list for every frame); or ``detections``, a COCO
    results file for the whole folder (entries name their frame by ``file_name`` or ``image_id``,
    :meth:`~drpose.eval.detections.CocoDetections.by_frame`) or a folder of ``<stem>.json``, one
    per frame. Camera, depth scale and ``min_score`` as :func:`predict_frame`; frame i (in stem
    order) is estimated with ``seed=i``.

    Writes ``out_dir/predictions.jsonl`` (one :func:`prediction_record` per predicted frame, in
    frame order, atomically), ``out_dir/overlays/<stem>.png`` (``overlays``) and
    ``out_dir/summary.json``. A frame whose own files fail (missing, unreadable, no valid depth,
    another size than the camera) is skipped and reported through ``warn``; bad arguments, a bad
    camera file or a bad detections file raise (``ValueError`` subclasses naming the file).

    Returns:
        The summary: ``frames``, ``predicted``, ``failed``, ``failures`` ([{frame, error}]),
        ``instances``, ``status`` counts, ``mask_source``, ``seconds`` (the frame loop),
        ``load_seconds``, ``frames_per_second``, ``step_seconds`` / ``step_share`` per step of
        :data:`STEPS` (+ ``other``: the loop's remaining bookkeeping), ``camera``, ``depth_scale``.
    """
    from tqdm import tqdm

    from drpose.estimator import STATUSES
    from drpose.segmenter import SegmenterInputError

    input_dir, out_dir = Path(input_dir), Path(out_dir)
    if camera is not None and intrinsics is not None:
        raise PredictInputError("give --camera or --intrinsics, not both")
    if categories and detections is not None:
        raise PredictInputError("give --categories (the folder's masks) or --detections, not both")
    min_score = _check_min_score(min_score)
    cam_file = _file_camera(camera)
    if intrinsics is not None:
        intrinsics = parse_intrinsics(intrinsics)  # a bad value is the run's error, not every frame's
    scale = _depth_scale(depth_scale, cam_file)
    frames = find_frames(input_dir)
    det_path = Path(detections) if detections is not None else None
    if not any(f.depth and (f.color or (categories and f.masks) or det_path is not None) for f in frames):
        raise PredictInputError(f"{input_dir}: no frames: no file stem has both a colour and a depth file "
                                f"(expected {_LAYOUTS})")
    stems = [f.stem for f in frames]
    run_categories = estimator.categories if estimator is not None else read_inference_spec(run_dir).categories
    cat_ids = _category_ids(categories, run_categories, run_dir) if categories else None
    per_frame_dets = det_path is not None and det_path.is_dir()
    groups: Optional[list[list[Detection]]] = None
    if det_path is not None and not per_frame_dets:  # checked before the networks load: fail fast
        coco: CocoDetections = read_coco_detections(det_path, run_categories)
        groups = coco.by_frame(stems, _frame_ids(stems), frames_label=str(input_dir))

    t_load = time.perf_counter()
    est = estimator if estimator is not None else PoseEstimator.from_run(run_dir, device=device, seed=seed)
    load_seconds = time.perf_counter() - t_load
    if cat_ids is None and det_path is None and est.segmenter is None:
        raise PredictInputError(f"{_segmenter_path(est)}: missing, so the run cannot find instances itself; train "
                                "its segment stage, or pass --categories with mask files, or --detections")
    run_cam = None if cam_file is not None or intrinsics is not None else _run_camera(est, run_dir)
    warn = warn or (lambda msg: None)

    def read(i: int, fp: FramePaths) -> tuple[np.ndarray, Optional[np.ndarray], Camera, Optional[_Instances]]:
        depth_path, color_path = fp.one("depth"), fp.one("color")
        if depth_path is None:
            raise PredictInputError(f"{(color_path or input_dir)}: no depth file for frame {fp.stem!r}")
        depth = load_depth(depth_path, scale)
        cam = resolve_camera(depth.shape, camera=cam_file, intrinsics=intrinsics, run_camera=run_cam, path=depth_path)
        color = load_color(color_path, depth.shape) if color_path is not None else None
        given = None
        if cat_ids is not None:
            mask_path = fp.one("masks")
            if mask_path is None:
                raise PredictInputError(f"{depth_path}: no mask file for frame {fp.stem!r} (--categories reads one "
                                        "per frame)")
            given = _user_masks(mask_path, cat_ids, depth.shape)
        elif det_path is not None:
            if per_frame_dets:
                f = det_path / f"{fp.stem}.json"
                if not f.is_file():
                    raise PredictInputError(f"{f}: no detections file for frame {fp.stem!r}")
                dets = read_coco_detections(f, est.categories).single_frame()
            else:
                dets = groups[i]
            given = _coco_instances(dets, depth.shape, f"the frame {depth_path}", min_score)
        elif color is None and est.segmenter.inputs != "depth":
            raise PredictInputError(f"{depth_path}: no colour file for frame {fp.stem!r} (the run's segmenter "
                                    "reads colour)")
        return depth, color, cam, given

    timer = {s: 0.0 for s in STEPS}
    failures: list[dict[str, str]] = []
    status = {s: 0 for s in STATUSES}
    n_inst = n_done = 0
    sources: set[str] = set()
    cam_seen: Optional[Camera] = None
    frame_skips = (PredictInputError, CameraError, EstimatorInputError, SegmenterInputError)
    t0 = time.perf_counter()
    with atomic_path(out_dir / "predictions.jsonl") as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            for i, fp in enumerate(tqdm(frames, desc="predict", unit="frame", disable=not progress,
                                        dynamic_ncols=True)):
                try:
                    with _timed(timer, "reading"):
                        depth, color, cam, given = read(i, fp)
                    results, masks, source = _estimate(est, depth, color, cam, given, i, timer)
                except frame_skips as e:
                    failures.append({"frame": fp.stem, "error": str(e)})
                    warn(f"skipped frame {fp.stem!r}: {e}")
                    continue
                with _timed(timer, "writing"):
                    instances = _instances_json(results, masks)
                    rec = prediction_record(fp.stem, results, color=str(fp.color[0]) if fp.color else None,
                                            depth=str(fp.depth[0]), mask_source=source)
                    fh.write(json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")
                    if overlays:
                        _write_overlay(out_dir / "overlays" / f"{fp.stem}.png", color, depth, cam, instances, results,
                                       masks)
                n_done += 1
                n_inst += len(results)
                sources.add(source)
                cam_seen = cam_seen or cam
                for r in results:
                    status[r.status] += 1
    seconds = time.perf_counter() - t0
    if "segmenter" not in sources:
        timer.pop("segmentation")  # no segmenter ran: not a step of this run
    timer["other"] = max(seconds - sum(timer.values()), 0.0)
    summary: dict[str, Any] = {
        "run": str(run_dir), "input_dir": str(input_dir), "out_dir": str(out_dir),
        "frames": len(frames), "predicted": n_done, "failed": len(failures), "failures": failures,
        "instances": n_inst, "status": status, "mask_source": sorted(sources),
        "seconds": seconds, "load_seconds": load_seconds,
        "frames_per_second": n_done / seconds if seconds > 0 else None,
        "step_seconds": timer, "step_share": {k: (v / seconds if seconds > 0 else None) for k, v in timer.items()},
        "camera": None if cam_seen is None else cam_seen.to_json(), "depth_scale": scale,
        "device": str(est.device), "overlays": bool(overlays),
    }
    write_json_atomic(out_dir / "summary.json", summary)
    return summary
