"""Pure encode/decode functions for the files of the NOCS CAMERA / REAL275 layout.

Facts (docs/real-data.md). Channel numbers below are those of an
OpenCV (BGR) read, as NOCS/SPD loaders use them; PIL reads RGB, so BGR channel 2 is RGB
channel 0 (R) and BGR channel 1 is G.

* ``_color.png``: 8-bit RGB.
* ``_depth.png``: millimetres. REAL: single-channel uint16. CAMERA: 8-bit 3-channel,
  depth = 256 * G + R (BGR channels 1 and 2); 32001 means invalid and becomes 0 (SPD).
* ``_mask.png``: instance ids in BGR channel 2 (= R), 255 = background.
* ``_coord.png``: 8-bit NOCS + 0.5 with z stored flipped: after reading, z <- 1 - z.
* ``_meta.txt``: one line per instance. CAMERA ``inst_id class_id synset model_id``, REAL
  ``inst_id class_id name``. class 0 = distractor; lines of invisible instances are kept.

Every reader raises :class:`NocsFormatError` (a ValueError) naming the file and what is
wrong; nothing here returns a silently wrong array.
"""
from __future__ import annotations

import io
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from datagen.config import NOCS_CATEGORIES
from drpose.utils.safe_pickle import PICKLE_ERRORS, load_restricted

NOCS_CLASSES = NOCS_CATEGORIES  # class_id 1..6: bottle, bowl, camera, can, laptop, mug
NOCS_SYMMETRIC = ("bottle", "bowl", "can")
CAMERA_INTRINSICS = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
REAL_INTRINSICS = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084], [0.0, 0.0, 1.0]])
NOCS_IMAGE_SIZE = (640, 480)  # (W, H) both intrinsics above belong to
CAMERA_INVALID_DEPTH = 32001
MASK_BACKGROUND = 255
# SPD drops this CAMERA-train mug (improper model).
EXCLUDED_MODELS = frozenset({"b9be7cfe653740eb7633a2dd89cec754"})
FILE_SUFFIXES = ("color.png", "depth.png", "mask.png", "coord.png", "meta.txt")


class NocsFormatError(ValueError):
    """A NOCS file that cannot be used: ``str()`` is ``'<path>: <reason>'``."""

    def __init__(self, path: str | Path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = str(path)
        self.reason = reason

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"

    def __reduce__(self):
        return (type(self), (self.path, self.reason))


# ----------------------------------------------------------------------------- PNG I/O


def read_png(path: str | Path) -> np.ndarray:
    """Decode a PNG fully (a truncated file fails here, not later).

    Returns (H,W) uint8 (8-bit grey), (H,W) uint16 (16-bit grey) or (H,W,3|4) uint8 (RGB[A],
    channels in RGB order; palette images are expanded to RGB).
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode == "P":
                img = img.convert("RGB")
                mode = "RGB"
            if mode in ("I;16", "I;16B", "I;16L"):
                arr = np.asarray(img).astype(np.uint16)
            elif mode == "I":  # 16-bit PNGs sometimes decode as 32-bit ints
                a = np.asarray(img)
                if a.min() < 0 or a.max() > 65535:
                    raise NocsFormatError(path, f"32-bit PNG values outside uint16 ({a.min()}..{a.max()})")
                arr = a.astype(np.uint16)
            elif mode in ("L", "RGB", "RGBA"):
                arr = np.asarray(img, dtype=np.uint8)
            elif mode == "LA":
                arr = np.asarray(img, dtype=np.uint8)[..., 0]
            else:
                raise NocsFormatError(path, f"unsupported PNG mode {mode!r}")
    except FileNotFoundError:
        raise NocsFormatError(path, "file not found") from None
    except NocsFormatError:
        raise
    except UnidentifiedImageError:
        raise NocsFormatError(path, "not a readable image (garbage or not a PNG)") from None
    except (OSError, ValueError, SyntaxError) as e:  # PIL reports truncation/corruption as OSError
        raise NocsFormatError(path, f"corrupt image ({e})") from None
    return np.ascontiguousarray(arr)


def write_png(path: str | Path, array: np.ndarray) -> None:
    """Write (H,W) uint8/uint16 or (H,W,3) uint8 as PNG, atomically."""
    from PIL import Image

    a = np.ascontiguousarray(array)
    if not ((a.ndim == 2 and a.dtype in (np.uint8, np.uint16)) or (a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8)):
        raise ValueError(f"write_png: need (H,W) uint8/uint16 or (H,W,3) uint8, got {a.shape} {a.dtype}")
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG", compress_level=1)
    write_bytes_replace(path, buf.getvalue())


def write_bytes_replace(path: str | Path, data: bytes) -> None:
    """Write to a ``.tmp-`` sibling and rename: a file under its final name is whole.

    No fsync (an export writes five files a frame); a crash leaves only ``.tmp-*`` names.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}.{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _rgb(arr: np.ndarray, path, what: str) -> np.ndarray:
    if arr.ndim == 3 and arr.shape[2] in (3, 4) and arr.dtype == np.uint8:
        return arr[..., :3]
    raise NocsFormatError(path, f"{what} must be an 8-bit 3-channel PNG, got shape {arr.shape} {arr.dtype}")


# ----------------------------------------------------------------------------- colour


def decode_color(arr: np.ndarray, path: str | Path = "<color>") -> np.ndarray:
    """(H,W[,3|4]) uint8 -> (H,W,3) uint8 RGB (grey is replicated, alpha dropped)."""
    if arr.ndim == 2 and arr.dtype == np.uint8:
        return np.repeat(arr[..., None], 3, axis=2)
    return np.ascontiguousarray(_rgb(arr, path, "colour"))


def encode_color(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 RGB -> the array to write (PNG stores RGB; OpenCV readers flip to BGR)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"colour must be (H,W,3) uint8, got {rgb.shape} {rgb.dtype}")
    return rgb


# ----------------------------------------------------------------------------- depth


def decode_depth(arr: np.ndarray, path: str | Path = "<depth>") -> np.ndarray:
    """Depth PNG array -> (H,W) uint16 millimetres, 0 = no depth.

    Single-channel uint16 (REAL): used as is. 8-bit 3-channel (CAMERA): 256 * G + R
    (BGR channels 1 and 2); the value 32001 (invalid) becomes 0.
    """
    if arr.ndim == 2 and arr.dtype == np.uint16:
        return arr.copy()
    if arr.ndim == 2:
        raise NocsFormatError(path, "8-bit single-channel depth: expected uint16 (REAL) or 8-bit 3-channel (CAMERA)")
    rgb = _rgb(arr, path, "CAMERA depth")
    d = rgb[..., 1].astype(np.uint16) * 256 + rgb[..., 0].astype(np.uint16)
    d[d == CAMERA_INVALID_DEPTH] = 0
    return d


def encode_depth_camera(depth_mm: np.ndarray) -> np.ndarray:
    """(H,W) uint16 mm -> (H,W,3) uint8 RGB with R = low byte, G = high byte, B = 0.

    Raises ValueError for the value 32001, which every CAMERA reader would turn into 0.
    """
    d = np.asarray(depth_mm)
    if d.ndim != 2 or d.dtype != np.uint16:
        raise ValueError(f"depth must be (H,W) uint16 millimetres, got {d.shape} {d.dtype}")
    if np.any(d == CAMERA_INVALID_DEPTH):
        raise ValueError(f"depth holds {CAMERA_INVALID_DEPTH} mm, the CAMERA encoding's 'invalid' value")
    out = np.zeros(d.shape + (3,), np.uint8)
    out[..., 0] = d & 0xFF
    out[..., 1] = d >> 8
    return out


def encode_depth_real(depth_mm: np.ndarray) -> np.ndarray:
    """(H,W) uint16 mm -> the same array (REAL stores single-channel uint16)."""
    d = np.asarray(depth_mm)
    if d.ndim != 2 or d.dtype != np.uint16:
        raise ValueError(f"depth must be (H,W) uint16 millimetres, got {d.shape} {d.dtype}")
    return d


# ----------------------------------------------------------------------------- mask


def decode_mask(arr: np.ndarray, path: str | Path = "<mask>") -> np.ndarray:
    """Mask PNG array -> (H,W) uint8 NOCS instance ids, 255 = background.

    The ids are BGR channel 2, i.e. R; a grey mask is its own channel.
    """
    if arr.ndim == 2 and arr.dtype == np.uint8:
        return arr.copy()
    if arr.ndim == 2:
        raise NocsFormatError(path, f"mask must be 8-bit, got {arr.dtype}")
    return np.ascontiguousarray(_rgb(arr, path, "mask")[..., 0])


def encode_mask(ids: np.ndarray) -> np.ndarray:
    """(H,W) uint8 NOCS ids (255 = background) -> (H,W,3) uint8, the id in every channel."""
    m = np.asarray(ids)
    if m.ndim != 2 or m.dtype != np.uint8:
        raise ValueError(f"mask must be (H,W) uint8, got {m.shape} {m.dtype}")
    return np.repeat(m[..., None], 3, axis=2)


def nocs_ids_to_ours(raw: np.ndarray, path: str | Path = "<mask>") -> np.ndarray:
    """NOCS ids (255 = background) -> our mask (0 = background, k = NOCS id). (H,W) uint8.

    The NOCS id is kept as our instance value k, so the table's ``index`` is the NOCS id.
    Raises NocsFormatError if an instance uses id 0 (it would become background).
    """
    if np.any(raw == 0):
        raise NocsFormatError(path, "instance id 0 in the mask: 0 is our background value; cannot convert")
    out = raw.copy()
    out[raw == MASK_BACKGROUND] = 0
    return out


def ours_to_nocs_ids(mask: np.ndarray) -> np.ndarray:
    """Our mask (0 = background) -> NOCS ids (255 = background). Raises ValueError for k = 255."""
    m = np.asarray(mask)
    if np.any(m == MASK_BACKGROUND):
        raise ValueError("mask value 255 is NOCS's background id; instance 255 cannot be exported")
    out = m.astype(np.uint8, copy=True)
    out[m == 0] = MASK_BACKGROUND
    return out


# ----------------------------------------------------------------------------- NOCS map


def decode_coord(arr: np.ndarray, path: str | Path = "<coord>") -> np.ndarray:
    """Coord PNG array (RGB order) -> (H,W,3) float32 NOCS in [-0.5, 0.5].

    value = channel / 255 (clipped to [0, 1]), z <- 1 - z (the stored z is flipped), NOCS =
    value - 0.5. Background pixels decode to whatever their colour says; mask them.
    """
    rgb = _rgb(arr, path, "coord map").astype(np.float32) / 255.0
    rgb[..., 2] = 1.0 - rgb[..., 2]
    return np.clip(rgb, 0.0, 1.0) - 0.5


def encode_coord(nocs: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """(H,W,3) NOCS in [-0.5, 0.5] -> (H,W,3) uint8 RGB: round(255 (x + 0.5)), round(255 (y + 0.5)),
    round(255 (0.5 - z)) (z stored flipped); 0 where ``mask`` (H,W) is 0 (if given)."""
    p = np.asarray(nocs, np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"nocs must be (H,W,3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("nocs contains NaN/inf")
    v = p + 0.5
    v[..., 2] = 1.0 - v[..., 2]
    out = np.clip(np.rint(v * 255.0), 0, 255).astype(np.uint8)
    if mask is not None:
        out[np.asarray(mask) == 0] = 0
    return out


# ----------------------------------------------------------------------------- meta


@dataclass(frozen=True)
class MetaLine:
    """One ``_meta.txt`` line. CAMERA lines have a synset, REAL lines do not (None)."""

    inst_id: int
    class_id: int
    synset: Optional[str]
    model: str

    def format(self) -> str:
        return " ".join(str(x) for x in (self.inst_id, self.class_id, self.synset, self.model) if x is not None)


def parse_meta(text: str, path: str | Path = "<meta>", num_classes: int = len(NOCS_CLASSES)) -> list[MetaLine]:
    """Parse ``_meta.txt``: 3 tokens (REAL) or 4 tokens (CAMERA) per non-empty line.

    Raises NocsFormatError for a line of another shape, non-integer or out-of-range ids
    (inst 0..254, class 0..num_classes) and duplicate instance ids.
    """
    out: list[MetaLine] = []
    seen: set[int] = set()
    for n, line in enumerate(text.splitlines(), start=1):
        tok = line.split()
        if not tok:
            continue
        if len(tok) not in (3, 4):
            raise NocsFormatError(path, f"line {n}: {len(tok)} fields, expected 3 (REAL) or 4 (CAMERA): {line.strip()!r}")
        try:
            inst, cls = int(tok[0]), int(tok[1])
        except ValueError:
            raise NocsFormatError(path, f"line {n}: instance and class ids must be integers: {line.strip()!r}") from None
        if not 0 <= inst < MASK_BACKGROUND:
            raise NocsFormatError(path, f"line {n}: instance id {inst} outside 0..254")
        if not 0 <= cls <= num_classes:
            raise NocsFormatError(path, f"line {n}: class id {cls} outside 0..{num_classes}")
        if inst in seen:
            raise NocsFormatError(path, f"line {n}: instance id {inst} appears twice")
        for name in tok[2:]:
            if not is_name_token(name):
                raise NocsFormatError(path, f"line {n}: {name!r} is not a plain name ([A-Za-z0-9_.+-], no path)")
        seen.add(inst)
        out.append(MetaLine(inst, cls, tok[2] if len(tok) == 4 else None, tok[-1]))
    return out


_NAME_RE = re.compile(r"[A-Za-z0-9_.+-]+")


def is_name_token(text: str) -> bool:
    """A synset / model name usable as a meta token and a path component (no separators, not . or ..)."""
    return bool(_NAME_RE.fullmatch(text)) and text not in (".", "..")


def format_meta(lines: list[MetaLine]) -> str:
    return "".join(m.format() + "\n" for m in lines)


def read_meta(path: str | Path, num_classes: int = len(NOCS_CLASSES)) -> list[MetaLine]:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise NocsFormatError(path, "file not found") from None
    except OSError as e:
        raise NocsFormatError(path, f"cannot read ({e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise NocsFormatError(path, "not a text file (invalid UTF-8)") from None
    return parse_meta(text, path, num_classes)


# ----------------------------------------------------------------------------- geometry


def mask_bbox(sel: np.ndarray) -> tuple[int, int, int, int]:
    """(y1, x1, y2, x2) of a non-empty (H,W) bool mask, max side exclusive (+1), as NOCS/SPD."""
    rows = np.flatnonzero(sel.any(axis=1))
    cols = np.flatnonzero(sel.any(axis=0))
    if not len(rows):
        raise ValueError("mask_bbox of an empty mask")
    return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1


def mirror_z(vertices: np.ndarray, faces: Optional[np.ndarray] = None) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Negate z (the NOCS CAMERA model-file frame <-> ours); faces are reversed so normals
    keep pointing outward. (V,3), (F,3) -> (V,3), (F,3)."""
    v = np.asarray(vertices, np.float64) * np.array([1.0, 1.0, -1.0])
    return v, (None if faces is None else np.asarray(faces)[:, ::-1].copy())


def canonical_normalization(vertices: np.ndarray, mug: bool = False) -> tuple[np.ndarray, float]:
    """(T0 (3,), s0) such that q = s0 (p + T0) puts (V,3) points ``p`` in our canonical frame.

    Origin at the tight bbox centre; for a mug (handle toward +x) x is then shifted by SPD's
    rule so the origin lies on the body axis: x_shift = (min z - max z) / 2 - min x. Scale:
    unit diagonal of the origin-centred box (2 max|q| per axis). Equals
    ``datagen.meshes.normalize_vertices``; returned as a transform so the same change can be
    applied to NOCS maps and poses (:func:`relabel_pose`).
    """
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or not len(v) or not np.all(np.isfinite(v)):
        raise ValueError(f"vertices must be a finite non-empty (V,3) array, got {v.shape}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    T0 = -(lo + hi) / 2
    if mug:
        T0[0] = (lo[2] - hi[2]) / 2 - lo[0]
    diag = float(np.linalg.norm(2 * np.abs(v + T0).max(axis=0)))
    if not diag > 0:
        raise ValueError("points have zero extent")
    return T0, 1.0 / diag


def relabel_pose(s: float, R: np.ndarray, t: np.ndarray, T0: np.ndarray, s0: float) -> tuple[float, np.ndarray]:
    """Pose of the re-normalised model q = s0 (p + T0) from the pose of p (x = s R p + t).

    SPD's mug relabel: t' = t - s R T0, s' = s / s0 (R unchanged). Returns (s', t').
    """
    R = np.asarray(R, np.float64)
    return float(s) / float(s0), np.asarray(t, np.float64) - float(s) * R @ np.asarray(T0, np.float64)


# ----------------------------------------------------------------------------- model files


def write_obj(path: str | Path, vertices: np.ndarray, faces: Optional[np.ndarray] = None) -> None:
    """Wavefront OBJ with ``v`` lines and (if given) 1-based ``f`` lines, atomically."""
    v = np.asarray(vertices, np.float64)
    lines = ["# drpose export\n"] + [f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v]
    if faces is not None:
        lines += [f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in np.asarray(faces, np.int64)]
    write_bytes_replace(path, "".join(lines).encode())


def write_points_txt(path: str | Path, points: np.ndarray) -> None:
    """(P,3) points as text, one ``x y z`` per line, atomically."""
    p = np.asarray(points, np.float64)
    write_bytes_replace(path, "".join(f"{a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in p).encode())


def read_points_txt(path: str | Path) -> np.ndarray:
    """(P,3) float64 from a text file of ``x y z`` lines; NocsFormatError if malformed."""
    path = Path(path)
    try:
        p = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except FileNotFoundError:
        raise NocsFormatError(path, "file not found") from None
    except ValueError as e:
        raise NocsFormatError(path, f"not a table of numbers ({e})") from None
    if p.ndim != 2 or p.shape[1] != 3 or not len(p):
        raise NocsFormatError(path, f"expected P x 3 numbers, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise NocsFormatError(path, "non-finite coordinates")
    return p


def read_bbox_txt(path: str | Path) -> np.ndarray:
    """REAL ``<name>.txt``: the model's bbox dimensions (3,), in the .obj's units."""
    path = Path(path)
    try:
        d = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except FileNotFoundError:
        raise NocsFormatError(path, "file not found") from None
    except ValueError as e:
        raise NocsFormatError(path, f"not numbers ({e})") from None
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.all(d > 0):
        raise NocsFormatError(path, f"expected 3 positive bbox dimensions, got {d.tolist()}")
    return d


# ----------------------------------------------------------------------------- pickles

def load_trusted_pickle(path: str | Path, *, trust_pickles: bool):
    """Load a NOCS/SPD pickle (dicts/lists of numpy arrays) only when ``trust_pickles``.

    Refused without the flag: unpickling can run code. Even with it, only numpy array and
    scalar types may be referenced (anything else is an error naming it). Python-2 era
    pickles decode with latin-1.
    """
    path = Path(path)
    if not trust_pickles:
        raise PermissionError(
            f"{path}: refusing to read a pickle (it can run arbitrary code); pass trust_pickles=True "
            "(--trust-pickles) only for files from a source you trust"
        )
    try:
        return load_restricted(path)
    except FileNotFoundError:
        raise NocsFormatError(path, "file not found") from None
    except PICKLE_ERRORS as e:
        raise NocsFormatError(path, f"unusable pickle ({type(e).__name__}: {e})") from None


def decompose_srt(srt: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """4x4 [[sR, t], [0, 1]] -> (s, R, t) with s = cbrt(det(sR)) (as SPD). Raises ValueError."""
    m = np.asarray(srt, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"sRT must be a finite 4x4 matrix, got shape {m.shape}")
    det = float(np.linalg.det(m[:3, :3]))
    if not det > 0:
        raise ValueError(f"sRT has det(sR) = {det:g} <= 0 (not a proper similarity)")
    s = math.pow(det, 1.0 / 3.0)
    R = m[:3, :3] / s
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
        raise ValueError("sRT's 3x3 block is not a scaled rotation")
    u, _, vt = np.linalg.svd(R)  # remove the rounding of a stored float32 matrix
    return s, u @ vt, m[:3, 3].copy()
