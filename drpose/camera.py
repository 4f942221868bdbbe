"""Real cameras: intrinsics files and lens distortion (docs/inference.md, "Camera files").

A :class:`Camera` is a pinhole camera with its image size, an optional depth unit and an optional
lens distortion. :func:`read_camera` reads the files cameras and their drivers write; the layout
is recognised by its keys:

* **drpose YAML**: ``width, height, fx, fy, cx, cy, depth_scale`` (metres per raw depth unit) and
  optionally ``distortion: {model: opencv | fisheye, coefficients: [...]}`` in OpenCV's models
  (``opencv``: k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]], 4, 5, 8, 12 or 14 numbers;
  ``fisheye``: k1..k4). Unknown keys are errors.
* **ROS camera_info YAML** (camera_calibration_parsers' file: ``image_width``, ``image_height``,
  ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``), and a ``camera_info``
  message echoed to YAML (``width``, ``height``, ``K``/``k``, ``D``/``d``, ``distortion_model``).
  ``plumb_bob`` and ``rational_polynomial`` are OpenCV's pinhole model, ``equidistant`` its fisheye.
* **librealsense intrinsics JSON**: the fields of a stream's ``rs2_intrinsics`` (``width, height,
  ppx, ppy, fx, fy, model, coeffs``; optionally ``depth_scale``). ``brown_conrady`` and
  ``inverse_brown_conrady`` are undistorted with OpenCV's pinhole model: exactly librealsense's
  ``rs2_deproject_pixel_to_point`` for the first; for the second librealsense applies the
  tangential terms to the radially distorted coordinates, a difference of order k1 p r^4
  (docs/inference.md); ``kannala_brandt4`` is
  OpenCV's fisheye; ``modified_brown_conrady`` and ``ftheta`` cannot be deprojected (librealsense
  refuses them too) and are errors unless their coefficients are all zero.

Distortion is undone on the pixels that are back-projected (:func:`undistort_pixels`, with
OpenCV's ``undistortPoints``), not on the image: a depth pixel keeps its value, only its ray
changes. All-zero coefficients mean no distortion.

Every problem is a :class:`CameraError` whose message starts with the file (``<file>: <what>``).
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml
from pydantic import ConfigDict, Field, ValidationError

from drpose.utils.config import StrictModel, read_text_file, validation_problems

__all__ = ["Camera", "CameraError", "Distortion", "DISTORTION_MODELS", "read_camera", "parse_camera",
           "camera_from_matrix", "undistort_pixels", "backproject_pixels"]

# OpenCV's distortion models and the coefficient counts each takes.
DISTORTION_MODELS = {"opencv": (4, 5, 8, 12, 14), "fisheye": (4,)}
# ROS camera_info's distortion_model names -> ours.
_ROS_MODELS = {"plumb_bob": "opencv", "rational_polynomial": "opencv", "equidistant": "fisheye"}
# librealsense's rs2_distortion (enum value, rs2_distortion_to_string name) -> ours; None = cannot deproject.
_RS_MODELS: dict[str, Optional[str]] = {"none": "", "modified_brown_conrady": None, "inverse_brown_conrady": "opencv",
                                        "ftheta": None, "brown_conrady": "opencv", "kannala_brandt4": "fisheye"}
_RS_ENUM = ["none", "modified_brown_conrady", "inverse_brown_conrady", "ftheta", "brown_conrady", "kannala_brandt4"]
# undistortPoints runs a fixed 5 iterations unless told to converge (visible error in the corners)
_CRITERIA = (3, 100, 1e-9)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, pixels


class CameraError(ValueError):
    """A camera file or camera argument is unreadable or inconsistent; the message names the file."""


@dataclass(frozen=True)
class Distortion:
    """Lens distortion in one of OpenCV's models (``opencv`` pinhole or ``fisheye``)."""

    model: str
    coefficients: tuple[float, ...]


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: image size (pixels), focal lengths and principal point (pixels, pixel
    centres at integers, as :func:`drpose.geometry.backproject`), optionally the depth unit
    (metres per raw depth value) and the lens distortion. ``source`` names where it came from."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: Optional[float] = None
    distortion: Optional[Distortion] = None
    source: str = "camera"

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> str:
        return f"{self.width}x{self.height}"

    def check_image(self, shape: Sequence[int], what: str, path: str | Path | None = None, hint: str = "") -> None:
        """Raise :class:`CameraError` unless an image of ``shape`` (H, W, ...) is this camera's size."""
        h, w = int(shape[0]), int(shape[1])
        if (h, w) != (self.height, self.width):
            where = f"{path}: " if path is not None else ""
            raise CameraError(f"{where}{what} is {w}x{h} but the camera ({self.source}) is {self.size}{hint}")

    def to_json(self) -> dict[str, Any]:
        d = {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
             "depth_scale": self.depth_scale, "source": self.source}
        d["distortion"] = None if self.distortion is None else {"model": self.distortion.model,
                                                                "coefficients": list(self.distortion.coefficients)}
        return d


# ---------------------------------------------------------------------------------------------- checks
def _number(v: Any, key: str, src: str, *, positive: bool = True, integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CameraError(f"{src}: {key}: expected a finite number, got {v!r}")
    if integer and v != int(v):
        raise CameraError(f"{src}: {key}: expected a whole number of pixels, got {v!r}")
    if positive and v <= 0:
        raise CameraError(f"{src}: {key}: must be > 0, got {v!r}")
    return int(v) if integer else float(v)


def _get(obj: Mapping, key: str, src: str, layout: str) -> Any:
    if key not in obj or obj[key] is None:
        raise CameraError(f"{src}: missing '{key}' (a {layout} needs it)")
    return obj[key]


def _distortion(model: str, coeffs: Any, src: str, key: str) -> Optional[Distortion]:
    """Checked :class:`Distortion` (None for no or all-zero coefficients)."""
    if model not in DISTORTION_MODELS:
        raise CameraError(f"{src}: {key}: unknown distortion model {model!r} (known: "
                          f"{', '.join(DISTORTION_MODELS)})")
    if not isinstance(coeffs, (list, tuple)):
        raise CameraError(f"{src}: {key}: distortion coefficients must be a list of numbers, got {coeffs!r}")
    c = tuple(_number(v, f"{key}[{i}]", src, positive=False) for i, v in enumerate(coeffs))
    if not any(c):
        return None
    if len(c) not in DISTORTION_MODELS[model]:
        counts = " or ".join(map(str, DISTORTION_MODELS[model]))
        raise CameraError(f"{src}: {key}: the {model} model takes {counts} coefficients, got {len(c)}")
    return Distortion(model, c)


def _camera(src: str, w: Any, h: Any, fx: Any, fy: Any, cx: Any, cy: Any, names: Sequence[str],
            depth_scale: Any = None, distortion: Optional[Distortion] = None) -> Camera:
    """A checked Camera; ``names`` are the file's keys for width, height, fx, fy, cx, cy."""
    vals = [_number(v, n, src, integer=i < 2) for i, (v, n) in enumerate(zip((w, h, fx, fy, cx, cy), names))]
    width, height, fx, fy, cx, cy = vals
    for v, n, lim, side in ((cx, names[4], width, "wide"), (cy, names[5], height, "high")):
        if not v < lim:
            raise CameraError(f"{src}: {n}: principal point {v:g} lies outside the {lim}-pixel-{side} image")
    ds = None if depth_scale is None else _number(depth_scale, "depth_scale", src)
    return Camera(int(width), int(height), fx, fy, cx, cy, ds, distortion, src)


# ---------------------------------------------------------------------------------------------- layouts
class _DistortionFile(StrictModel):
    model_config = ConfigDict(**StrictModel.model_config, strict=True)  # "600" is not a number here
    model: str
    coefficients: list[float]


class _DrposeFile(StrictModel):
    """The drpose camera YAML (unknown keys are errors; numbers must be numbers, not strings)."""

    model_config = ConfigDict(**StrictModel.model_config, strict=True)

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0, allow_inf_nan=False)
    fy: float = Field(gt=0, allow_inf_nan=False)
    cx: float = Field(gt=0, allow_inf_nan=False)
    cy: float = Field(gt=0, allow_inf_nan=False)
    depth_scale: float = Field(gt=0, allow_inf_nan=False)
    distortion: Optional[_DistortionFile] = None


def _drpose(obj: Mapping, src: str) -> Camera:
    try:
        f = _DrposeFile.model_validate(dict(obj))
    except ValidationError as e:
        key, msg = validation_problems(e)[0]
        raise CameraError(f"{src}: {key}: {msg}") from None
    dist = None if f.distortion is None else _distortion(f.distortion.model, f.distortion.coefficients, src,
                                                         "distortion")
    return _camera(src, f.width, f.height, f.fx, f.fy, f.cx, f.cy, ("width", "height", "fx", "fy", "cx", "cy"),
                   f.depth_scale, dist)


def _matrix(v: Any, key: str, src: str) -> np.ndarray:
    """(3, 3) from a ROS matrix ``{rows, cols, data}`` or a flat list of 9 numbers."""
    data = v.get("data") if isinstance(v, Mapping) else v
    if not isinstance(data, (list, tuple)) or len(data) != 9:
        raise CameraError(f"{src}: {key}: expected 9 numbers (a 3x3 matrix, row-major), got {data!r}")
    k = np.array([_number(x, f"{key}[{i}]", src, positive=False) for i, x in enumerate(data)]).reshape(3, 3)
    if k[0, 1] != 0 or k[1, 0] != 0 or k[2, 0] != 0 or k[2, 1] != 0 or k[2, 2] != 1:
        raise CameraError(f"{src}: {key}: not a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: {k.tolist()}")
    return k


def _ros_distortion(model: Any, coeffs: Any, src: str, key: str) -> Optional[Distortion]:
    data = coeffs.get("data") if isinstance(coeffs, Mapping) else coeffs
    if data is None or (isinstance(data, (list, tuple)) and not any(data)):
        return None  # uncalibrated drivers write an empty or all-zero D
    if model not in _ROS_MODELS:
        raise CameraError(f"{src}: distortion_model: unknown distortion model {model!r} (known: "
                          f"{', '.join(_ROS_MODELS)})")
    return _distortion(_ROS_MODELS[model], data, src, key)


def _ros_calibration(obj: Mapping, src: str) -> Camera:
    layout = "ROS camera_info YAML"
    k = _matrix(_get(obj, "camera_matrix", src, layout), "camera_matrix", src)
    dist = _ros_distortion(obj.get("distortion_model"), obj.get("distortion_coefficients"), src,
                           "distortion_coefficients")
    return _camera(src, _get(obj, "image_width", src, layout), _get(obj, "image_height", src, layout),
                   k[0, 0], k[1, 1], k[0, 2], k[1, 2], ("image_width", "image_height", "camera_matrix fx",
                                                        "camera_matrix fy", "camera_matrix cx", "camera_matrix cy"),
                   None, dist)


def _ros_message(obj: Mapping, src: str) -> Camera:
    layout = "ROS camera_info message"
    kk, dk = ("K", "D") if "K" in obj else ("k", "d")
    k = _matrix(_get(obj, kk, src, layout), kk, src)
    dist = _ros_distortion(obj.get("distortion_model"), obj.get(dk), src, dk)
    return _camera(src, _get(obj, "width", src, layout), _get(obj, "height", src, layout), k[0, 0], k[1, 1],
                   k[0, 2], k[1, 2], ("width", "height", f"{kk} fx", f"{kk} fy", f"{kk} cx", f"{kk} cy"), None, dist)


def _rs_model(v: Any, src: str, deproject: bool = True) -> Optional[str]:
    """librealsense's model (enum value, 'distortion.brown_conrady', 'Brown Conrady', 'RS2_DISTORTION_...')
    -> our model name ('' for none; None for a model that cannot be deprojected, an error when
    ``deproject``)."""
    if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < len(_RS_ENUM):
        name = _RS_ENUM[v]
    elif isinstance(v, str):
        name = re.sub(r"^(rs2?\.)?(distortion[._])?(rs2_distortion_)?", "", v.strip().lower()).replace(" ", "_")
    else:
        name = repr(v)
    if name not in _RS_MODELS:
        raise CameraError(f"{src}: model: unknown distortion model {v!r} (librealsense's: {', '.join(_RS_MODELS)})")
    ours = _RS_MODELS[name]
    if ours is None and deproject:
        raise CameraError(f"{src}: model: {name} cannot be undistorted for back-projection (librealsense cannot "
                          "deproject it either); use a stream with brown_conrady, inverse_brown_conrady, "
                          "kannala_brandt4 or no distortion")
    return ours


def _realsense(obj: Mapping, src: str) -> Camera:
    layout = "librealsense intrinsics JSON"
    coeffs = obj.get("coeffs")
    dist = None
    if coeffs is not None and (not isinstance(coeffs, (list, tuple)) or any(coeffs)):
        if "model" not in obj:
            raise CameraError(f"{src}: missing 'model' (non-zero coeffs need their distortion model)")
        model = _rs_model(obj["model"], src)
        if model:
            if isinstance(coeffs, (list, tuple)) and model == "fisheye":
                coeffs = list(coeffs)[:4]  # rs2_intrinsics always holds 5; Kannala-Brandt uses the first 4
            dist = _distortion(model, coeffs, src, "coeffs")
    elif "model" in obj:  # all-zero coefficients: no distortion, whatever the (known) model
        _rs_model(obj["model"], src, deproject=False)  # an unknown model is an error even without coefficients
    return _camera(src, _get(obj, "width", src, layout), _get(obj, "height", src, layout), _get(obj, "fx", src, layout),
                   _get(obj, "fy", src, layout), _get(obj, "ppx", src, layout), _get(obj, "ppy", src, layout),
                   ("width", "height", "fx", "fy", "ppx", "ppy"), obj.get("depth_scale"), dist)


def parse_camera(obj: Any, src: str = "camera") -> Camera:
    """A camera from the parsed content of a camera file (any layout of the module docstring)."""
    if obj is None:
        raise CameraError(f"{src}: the camera file is empty")
    if not isinstance(obj, Mapping):
        raise CameraError(f"{src}: a camera file must hold a mapping, got {type(obj).__name__}")
    if "image_width" in obj or "camera_matrix" in obj:
        return _ros_calibration(obj, src)
    if "distortion_model" in obj and ("K" in obj or "k" in obj):
        return _ros_message(obj, src)
    if "ppx" in obj or "ppy" in obj:
        return _realsense(obj, src)
    if "fx" in obj or "cx" in obj:
        return _drpose(obj, src)
    keys = ", ".join(map(str, list(obj)[:8])) or "none"
    raise CameraError(f"{src}: unknown camera file layout (keys: {keys}); expected a drpose camera YAML (width, "
                      "height, fx, fy, cx, cy, depth_scale), a ROS camera_info YAML (image_width, image_height, "
                      "camera_matrix, distortion_coefficients) or a librealsense intrinsics JSON (width, height, "
                      "fx, fy, ppx, ppy, model, coeffs)")


def read_camera(path: str | Path) -> Camera:
    """Read a camera file (``.json``: JSON; anything else: YAML via ``yaml.safe_load``)."""
    path = Path(path)
    src = str(path)
    text = read_text_file(path, "camera file", CameraError)
    try:
        if path.suffix.lower() == ".json":
            obj = json.loads(text)
        else:
            # `ros2 topic echo --once` ends its message with '---': several documents, one camera
            docs = [d for d in yaml.safe_load_all(text) if d is not None]
            if len(docs) > 1:
                raise CameraError(f"{src}: holds {len(docs)} YAML documents; a camera file holds one camera")
            obj = docs[0] if docs else None
    except json.JSONDecodeError as e:
        raise CameraError(f"{src}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise CameraError(f"{src}: invalid YAML: {getattr(e, 'problem', None) or e}{where}") from None
    return parse_camera(obj, src)


def camera_from_matrix(K: Any, width: int, height: int, source: str = "intrinsics",
                       depth_scale: Optional[float] = None) -> Camera:
    """A distortion-free Camera from a (3, 3) K and an image size."""
    k = np.asarray(K, np.float64)
    if k.shape != (3, 3):
        raise CameraError(f"{source}: expected a (3, 3) intrinsics matrix, got shape {k.shape}")
    cam = _camera(source, int(width), int(height), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                  ("width", "height", "fx", "fy", "cx", "cy"))
    return replace(cam, depth_scale=depth_scale)


# ---------------------------------------------------------------------------------------------- geometry
def undistort_pixels(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Ideal normalised image coordinates of observed pixels.

    Args:
        uv: (N, 2) pixel coordinates (u = column, v = row) in the distorted image.
        camera: its camera.

    Returns:
        (N, 2) float64 (x, y) with the ray through each pixel = (x, y, 1) (OpenCV's
        ``undistortPoints`` / ``fisheye.undistortPoints``, iterated to convergence; without
        distortion ((u - cx) / fx, (v - cy) / fy)).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    d = camera.distortion
    if d is None or len(uv) == 0:
        return np.stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy], axis=1)
    import cv2

    pts = uv.reshape(-1, 1, 2)
    coeffs = np.asarray(d.coefficients, np.float64)
    if d.model == "fisheye":
        out = cv2.fisheye.undistortPoints(pts, camera.K, coeffs, criteria=_CRITERIA)
    else:
        out = cv2.undistortPoints(pts, camera.K, coeffs, criteria=_CRITERIA)
    return np.asarray(out, np.float64).reshape(-1, 2)


def backproject_pixels(pixels: np.ndarray, z: np.ndarray, camera: Camera) -> np.ndarray:
    """Camera-frame points of pixels with depth, distortion undone.

    Args:
        pixels: (N, 2) integer [row, column] (as :func:`drpose.geometry.backproject` returns them).
        z: (N,) depth in metres.
        camera: the camera.

    Returns:
        (N, 3) float64 metres: (x z, y z, z) with (x, y) from :func:`undistort_pixels`.
    """
    pix = np.asarray(pixels).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1)
    xy = undistort_pixels(pix[:, ::-1].astype(np.float64), camera)
    return np.concatenate([xy * z[:, None], z[:, None]], axis=1)
