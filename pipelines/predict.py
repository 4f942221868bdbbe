"""Predict poses and sizes for one RGB-D frame with a trained run (``drpose-pipeline predict``).

Inputs (every error names the offending file):

* ``depth``: a single-channel image (16-bit PNG, TIFF, ...) or a ``.npy`` array; metres =
  raw value x ``depth_scale`` (default 0.001: millimetres; pass 1 for depth already in
  metres). 0 / non-finite = no depth.
* ``masks`` (optional, with ``categories``): an instance-id image (8- or 16-bit single-channel
  PNG, or ``.npy``): 0 = background, k = the k-th instance; ``categories[k-1]`` is instance
  k's category name. Values above ``len(categories)`` are an error; a listed instance with no
  pixels is reported with status ``too_few_points``. Without masks the run's segmenter
  (``segment/model.pt``) supplies the instances, their categories and scores; user masks win
  when given.
* ``color``: RGB image of the same size; required without masks (the segmenter reads it),
  else used only for the overlay.
* ``intrinsics``: ``'fx,fy,cx,cy'``, a 3x3 matrix, or None to take the camera of the run's
  inference spec (``inference.json``, the data config's camera).

Settings (sizes, completion categories, ...) come from the run's ``inference.json``
(:class:`drpose.inference.InferenceSpec`) through :meth:`PoseEstimator.from_run`.

Outputs: a JSON object (``out_json``) with the inputs and, per instance, ``instance`` (k),
``category``, ``category_id``, ``score``, ``status``, ``sRT`` (4x4, x_cam = s R x_nocs + t,
metres), ``R``, ``t``, ``scale``, ``size`` (NOCS extents), ``metric_size`` (metres),
``num_points``, ``inlier_ratio``, ``centroid`` (mask centroid, pixels u, v); NaN (failed
fits) are written as null; ``mask_source`` says whose masks they are (``user`` | ``segmenter``).
The overlay PNG (``out_png``) draws each instance's mask outline, the 3D box and axes (x red,
y green, z blue) of each fitted one, and its category and score, on the colour image, or on a
colour map of the depth when no colour is given.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from drpose.estimator import PoseEstimator
from drpose.inference import InferenceSpecError, read_inference_spec
from drpose.utils.io import atomic_path, write_text_atomic

__all__ = ["PredictInputError", "predict_frame", "load_depth", "load_instance_mask", "load_color",
           "parse_intrinsics", "intrinsics_from_run", "render_overlay"]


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
        raise PredictInputError(f"{path}: cannot read {what} ({type(e).__name__}: {e})") from None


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
        raise PredictInputError(f"{path}: cannot read color ({type(e).__name__}: {e})") from None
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


def predict_frame(
    run_dir: str | Path,
    depth_path: str | Path,
    masks_path: str | Path | None = None,
    categories: Sequence[str] | None = None,
    color_path: str | Path | None = None,
    intrinsics: str | Sequence[Sequence[float]] | np.ndarray | None = None,
    depth_scale: float = 0.001,
    out_json: str | Path | None = None,
    out_png: str | Path | None = None,
    *,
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
            (instance k -> categories[k-1]); both or neither. Without them the run's segmenter
            finds the instances (masks, categories, scores) in the colour + depth frame.
        intrinsics: 'fx,fy,cx,cy', 3x3, or None (the run's camera).
        depth_scale: metres per raw depth unit.
        out_json, out_png: where to write the result JSON and the overlay (None: skip).
        scores: per-instance scores of the user's masks (default 1).
        estimator: a loaded estimator to reuse (else loaded from ``run_dir``).

    Returns:
        The JSON object (also written to ``out_json``).
    """
    if (masks_path is None) != (not categories):
        raise PredictInputError("give --masks and --categories together (user masks), or neither (the run's "
                                "segmenter finds the instances)")
    depth = load_depth(depth_path, depth_scale)
    color = load_color(color_path, depth.shape) if color_path is not None else None
    est = estimator if estimator is not None else PoseEstimator.from_run(run_dir, device=device, seed=seed)
    if intrinsics is not None:
        K = parse_intrinsics(intrinsics)
    else:
        K = np.array(est.spec.camera.matrix()) if est.spec is not None else intrinsics_from_run(run_dir)
    if masks_path is not None:
        cats = [str(c).strip() for c in categories]
        inst = load_instance_mask(masks_path, len(cats), depth.shape)
        unknown = [c for c in cats if c not in est.categories]
        if unknown:
            raise PredictInputError(f"categories {unknown} are not categories of the run {Path(run_dir)} "
                                    f"({', '.join(est.categories)})")
        ids = np.array([est.categories.index(c) + 1 for c in cats], np.int64)
        if scores is not None and len(scores) != len(cats):
            raise PredictInputError(f"{len(scores)} scores for {len(cats)} instances")
        masks = inst[None] == np.arange(1, len(cats) + 1)[:, None, None]
        results = est.estimate(depth, inst, ids, scores, K, seed=seed)
        source = "user"
    else:
        if est.segmenter is None:
            raise PredictInputError(f"{Path(run_dir) / 'segment' / 'model.pt'}: missing, so the run cannot find "
                                    "instances itself; train its segment stage or pass --masks and --categories")
        if color is None and est.segmenter.inputs != "depth":
            raise PredictInputError("--color is required without --masks (the run's segmenter reads colour)")
        dets, results = est.estimate_rgbd(color, depth, K, seed=seed)
        masks = dets.masks
        source = "segmenter"

    instances = []
    for k, r in enumerate(results, 1):
        ys, xs = np.nonzero(masks[k - 1])
        centroid = (float(xs.mean()), float(ys.mean())) if len(xs) else (0.0, 0.0)
        instances.append({"instance": k, **r.to_json(), "centroid": list(centroid)})
    out: dict[str, Any] = {
        "run": str(run_dir),
        "depth": str(depth_path),
        "masks": None if masks_path is None else str(masks_path),
        "mask_source": source,
        "color": None if color_path is None else str(color_path),
        "depth_scale": float(depth_scale),
        "K": K.tolist(),
        "image_size": [int(depth.shape[1]), int(depth.shape[0])],
        "instances": instances,
    }
    if out_json is not None:
        write_text_atomic(out_json, json.dumps(out, indent=1, allow_nan=False) + "\n")
    if out_png is not None:
        from PIL import Image

        from drpose.viz import depth_to_rgb

        base = color if color is not None else depth_to_rgb(depth)
        img = render_overlay(base, K, instances, results, masks)
        with atomic_path(out_png, suffix=".png") as tmp:
            Image.fromarray(img).save(tmp, format="PNG")
    return out
