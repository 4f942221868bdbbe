"""Pure NumPy/PIL drawing for datasets and predictions.

Every function takes and returns plain arrays: images are (H, W, 3) uint8 RGB. Nothing
here touches files or torch, so the same calls draw ground truth (``drpose-data
inspect``) and prediction overlays (evaluation reports).

Camera convention: OpenCV (x right, y down, z forward), pixel centres at integer (u, v),
u = fx x / z + cx, v = fy y / z + cy. Pose: x_cam = s R x_nocs + t.
"""
from __future__ import annotations

import colorsys
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

__all__ = [
    "colormap",
    "depth_to_rgb",
    "mask_to_rgb",
    "instance_colors",
    "nocs_to_rgb",
    "box_corners",
    "box_edges",
    "project_points",
    "draw_pose",
    "draw_text",
    "draw_text_lines",
    "mask_outline",
    "draw_masks",
    "crop_square",
    "crop_intrinsics",
    "caption",
    "montage",
]

# Anchors of a dark-blue -> cyan -> yellow -> red ramp (monotone in lightness up to
# yellow), enough to read depth ordering at a glance.
_RAMP = np.array(
    [
        [0.10, 0.05, 0.35],
        [0.10, 0.35, 0.80],
        [0.10, 0.75, 0.80],
        [0.55, 0.90, 0.35],
        [0.98, 0.85, 0.15],
        [0.90, 0.30, 0.10],
        [0.55, 0.05, 0.05],
    ]
)


def colormap(x: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] to RGB by linear interpolation of a fixed ramp.

    Args:
        x: (...) float; values are clipped to [0, 1]; NaN maps to 0.

    Returns:
        (..., 3) uint8.
    """
    x = np.nan_to_num(np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0), nan=0.0)
    pos = x * (len(_RAMP) - 1)
    i = np.minimum(pos.astype(np.int64), len(_RAMP) - 2)
    f = (pos - i)[..., None]
    rgb = _RAMP[i] * (1.0 - f) + _RAMP[i + 1] * f
    return np.round(rgb * 255.0).astype(np.uint8)


def depth_to_rgb(
    depth: np.ndarray,
    *,
    vmin: float | None = None,
    vmax: float | None = None,
    invalid_color: Sequence[int] = (0, 0, 0),
) -> np.ndarray:
    """Colour a depth map; near is blue, far is red; 0 (no depth) gets ``invalid_color``.

    Args:
        depth: (H, W) any numeric dtype (millimetres or metres: only the ordering matters).
        vmin, vmax: value range; default the 1st/99th percentile of valid depths, so one
            far background pixel does not flatten the objects.

    Returns:
        (H, W, 3) uint8.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    d = d.astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    out = np.empty(d.shape + (3,), np.uint8)
    out[:] = np.asarray(invalid_color, np.uint8)
    if not valid.any():
        return out
    lo = float(np.percentile(d[valid], 1)) if vmin is None else float(vmin)
    hi = float(np.percentile(d[valid], 99)) if vmax is None else float(vmax)
    if hi <= lo:
        hi = lo + 1e-9
    out[valid] = colormap((d[valid] - lo) / (hi - lo))
    return out


def instance_colors(n: int, *, seed_hue: float = 0.13) -> np.ndarray:
    """``n`` well-separated saturated colours (golden-ratio hue steps), deterministic.

    Returns:
        (n, 3) uint8; row k-1 is instance k's colour.
    """
    golden = 0.618033988749895
    rows = [colorsys.hsv_to_rgb((seed_hue + k * golden) % 1.0, 0.75, 0.95) for k in range(n)]
    return np.round(np.asarray(rows, np.float64).reshape(n, 3) * 255).astype(np.uint8)


def mask_to_rgb(mask: np.ndarray, *, background: Sequence[int] = (0, 0, 0)) -> np.ndarray:
    """Colour an instance mask: 0 -> ``background``, k -> ``instance_colors(...)[k-1]``.

    Args:
        mask: (H, W) non-negative integers.

    Returns:
        (H, W, 3) uint8.
    """
    m = np.asarray(mask)
    if m.ndim != 2 or not np.issubdtype(m.dtype, np.integer):
        raise ValueError(f"mask must be (H, W) integer, got shape {m.shape} dtype {m.dtype}")
    if m.size and m.min() < 0:
        raise ValueError("mask has negative values")
    kmax = int(m.max()) if m.size else 0
    lut = np.concatenate([np.asarray(background, np.uint8)[None], instance_colors(kmax)], 0)
    return lut[m]


def nocs_to_rgb(nocs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """NOCS map to colours the usual way: RGB = (nocs + 0.5) * 255, black outside objects.

    Args:
        nocs: (H, W, 3) float in [-0.5, 0.5].
        mask: (H, W) bool/int, optional; pixels with mask == 0 are black. Without it,
            pixels whose NOCS is exactly 0 (the format's "outside" value) are black.

    Returns:
        (H, W, 3) uint8.
    """
    x = np.asarray(nocs, dtype=np.float64)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"nocs must be (H, W, 3), got shape {x.shape}")
    inside = np.any(x != 0, axis=-1) if mask is None else np.asarray(mask) > 0
    rgb = np.round(np.clip(np.nan_to_num(x) + 0.5, 0.0, 1.0) * 255.0).astype(np.uint8)
    rgb[~inside] = 0
    return rgb


def box_corners(size: np.ndarray) -> np.ndarray:
    """Corners of the axis-aligned box of extents ``size`` centred at the origin.

    Args:
        size: (3,) extents.

    Returns:
        (8, 3); corner i has sign bits (x: i & 1, y: i & 2, z: i & 4), set bit = +.
    """
    size = np.asarray(size, np.float64).reshape(3)
    bits = (np.arange(8)[:, None] >> np.arange(3)[None]) & 1
    return (bits * 2.0 - 1.0) * (size / 2.0)


def box_edges() -> list[tuple[int, int]]:
    """The 12 edges of :func:`box_corners` as index pairs (corners differing in one bit)."""
    return [(i, i | b) for i in range(8) for b in (1, 2, 4) if not i & b]


def project_points(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points.

    Args:
        points: (..., 3) with z > 0.
        K: (3, 3).

    Returns:
        (..., 2) pixel coordinates (u, v).
    """
    p = np.asarray(points, np.float64)
    K = np.asarray(K, np.float64)
    z = p[..., 2:3]
    return np.concatenate([K[0, 0] * p[..., 0:1] / z + K[0, 2], K[1, 1] * p[..., 1:2] / z + K[1, 2]], -1)


def _clip_segment(a: np.ndarray, b: np.ndarray, znear: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Clip the 3D segment a-b to z >= znear; None if it lies wholly behind."""
    if a[2] < znear and b[2] < znear:
        return None
    if a[2] < znear or b[2] < znear:
        f = (znear - a[2]) / (b[2] - a[2])
        c = a + f * (b - a)
        return (c, b) if a[2] < znear else (a, c)
    return a, b


def _line(draw: ImageDraw.ImageDraw, a, b, K, color, width: int, znear: float) -> None:
    seg = _clip_segment(np.asarray(a, np.float64), np.asarray(b, np.float64), znear)
    if seg is None:
        return
    (u0, v0), (u1, v1) = project_points(np.stack(seg), K)
    # Clamp far-off coordinates so PIL never sees huge numbers from points near znear.
    lim = 1e5
    pts = [float(np.clip(c, -lim, lim)) for c in (u0, v0, u1, v1)]
    draw.line(pts, fill=tuple(int(c) for c in color), width=width)


def draw_pose(
    image: np.ndarray,
    K: np.ndarray,
    s: float,
    R: np.ndarray,
    t: np.ndarray,
    size: np.ndarray,
    *,
    color: Sequence[int] = (0, 255, 0),
    axes: bool = True,
    width: int = 1,
    znear: float = 1e-3,
) -> np.ndarray:
    """Draw an instance's 3D bounding box and its NOCS axes onto a copy of ``image``.

    The box is the NOCS box of extents ``size`` mapped by x_cam = s R x + t; the axes run
    from the NOCS origin to the box faces along +x (red), +y (green), +z (blue). Segments
    behind the camera are clipped at ``znear``.

    Args:
        image: (H, W, 3) uint8.
        K: (3, 3) intrinsics. s: scale. R: (3, 3). t: (3,) metres. size: (3,) NOCS extents.
        color: box colour; width: line width in pixels.

    Returns:
        (H, W, 3) uint8, a new array.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got shape {img.shape} dtype {img.dtype}")
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3)
    size = np.asarray(size, np.float64).reshape(3)
    if not (np.isfinite(s) and np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.all(np.isfinite(size))):
        raise ValueError("pose and size must be finite")
    pil = Image.fromarray(img.copy())
    draw = ImageDraw.Draw(pil)
    cam = box_corners(size) @ (s * R).T + t
    for i, j in box_edges():
        _line(draw, cam[i], cam[j], K, color, width, znear)
    if axes:
        ends = np.diag(size / 2.0) @ (s * R).T + t
        for e, c in zip(ends, ((255, 0, 0), (0, 255, 0), (0, 0, 255))):
            _line(draw, t, e, K, c, width + 1, znear)
    return np.asarray(pil)


def mask_outline(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W) bool: the mask's pixels with a 4-neighbour outside it (or the border)."""
    m = np.asarray(mask, bool)
    p = np.pad(m, 1, constant_values=False)
    inner = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return m & ~inner


def draw_masks(image: np.ndarray, masks: np.ndarray, colors: np.ndarray, labels: Sequence[str] = (),
               *, alpha: float = 0.35) -> np.ndarray:
    """Instance masks on a copy of ``image`` (H, W, 3) uint8: each filled at ``alpha`` and outlined
    in its colour, ``labels[k]`` written at the top-left of mask k's bounding box.

    masks: (N, H, W) bool; colors: (N, 3) uint8.
    """
    img = np.asarray(image, np.uint8).copy()
    m = np.asarray(masks, bool)
    if m.ndim != 3 or m.shape[1:] != img.shape[:2]:
        raise ValueError(f"masks must be (N, {img.shape[0]}, {img.shape[1]}), got {m.shape}")
    out = img.astype(np.float64)
    for k in range(m.shape[0]):
        c = np.asarray(colors[k], np.float64)
        out[m[k]] = (1 - alpha) * out[m[k]] + alpha * c
        out[mask_outline(m[k])] = c
    img = np.round(out).astype(np.uint8)
    h, w = img.shape[:2]
    for k, text in enumerate(labels[: m.shape[0]]):
        ys, xs = np.nonzero(m[k])
        if not len(xs) or not text:
            continue
        xy = (int(np.clip(xs.min(), 0, max(w - 6 * len(text) - 2, 0))), int(np.clip(ys.min() - 12, 0, max(h - 12, 0))))
        img = draw_text(img, text, xy=xy, color=tuple(int(v) for v in colors[k]))
    return img


def draw_text(image: np.ndarray, text: str, *, xy: tuple[int, int] = (2, 1), color=(255, 255, 255)) -> np.ndarray:
    """Write ``text`` on a dark box at ``xy`` (top-left) of a copy of ``image``."""
    pil = Image.fromarray(np.asarray(image, np.uint8).copy())
    draw = ImageDraw.Draw(pil)
    font = ImageFont.load_default()
    x0, y0, x1, y1 = draw.textbbox(xy, text, font=font)
    draw.rectangle((x0 - 1, y0 - 1, x1 + 1, y1 + 1), fill=(0, 0, 0))
    draw.text(xy, text, fill=tuple(color), font=font)
    return np.asarray(pil)


def draw_text_lines(image: np.ndarray, lines: Sequence[str], *, xy: tuple[int, int] = (2, 1),
                    color=(255, 255, 255)) -> np.ndarray:
    """:func:`draw_text` of each line, stacked downwards from ``xy`` (one font line apart)."""
    img = np.asarray(image, np.uint8)
    x, y = xy
    step = _line_height()
    for k, text in enumerate(lines):
        if text:
            img = draw_text(img, text, xy=(x, y + k * step), color=color)
    return img


def _line_height() -> int:
    font = ImageFont.load_default()
    x0, y0, x1, y1 = ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((0, 0), "Ag", font=font)
    return int(y1) + 3


def crop_square(image: np.ndarray, centre: tuple[float, float], side: float, out: int, *,
                nearest: bool = False) -> np.ndarray:
    """The square window of ``side`` pixels centred at ``centre`` (u, v), resized to ``out`` x ``out``.

    Parts of the window outside the image are black (the window may leave the image, so an
    object at the border stays centred). image: (H, W, 3) uint8 or (H, W) bool/uint8;
    ``nearest`` resamples without blending (masks). Returns (out, out[, 3]) of the input dtype.
    """
    a = np.asarray(image)
    was_bool = a.dtype == bool
    pil = Image.fromarray(a.astype(np.uint8) * 255 if was_bool else a.astype(np.uint8))
    # PIL coordinates: pixel u covers [u, u + 1), so the window's left edge is c - side/2 + 0.5
    u0, v0 = centre[0] - side / 2.0 + 0.5, centre[1] - side / 2.0 + 0.5
    x0, y0 = int(np.floor(u0)), int(np.floor(v0))
    x1, y1 = int(np.ceil(u0 + side)), int(np.ceil(v0 + side))
    window = pil.crop((x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)))  # black where it leaves the image
    res = Image.NEAREST if nearest or was_bool else Image.BILINEAR
    t = np.array(window.resize((int(out), int(out)), res, box=(u0 - x0, v0 - y0, u0 - x0 + side, v0 - y0 + side)))
    return t > 127 if was_bool else t


def crop_intrinsics(K: np.ndarray, centre: tuple[float, float], side: float, out: int) -> np.ndarray:
    """Intrinsics of the window of :func:`crop_square`: K (3, 3) -> (3, 3).

    Pixel centres stay at integers: u' = (u + 0.5 - u0) f - 0.5, with f = out / side and
    u0 = centre_u - side / 2 + 0.5 the window's left edge (pixel u covers [u, u + 1)).
    """
    K = np.asarray(K, np.float64)
    f = float(out) / float(side)
    u0, v0 = centre[0] - side / 2.0 + 0.5, centre[1] - side / 2.0 + 0.5
    Kc = K.copy()
    Kc[0, 0], Kc[1, 1] = K[0, 0] * f, K[1, 1] * f
    Kc[0, 1] = K[0, 1] * f
    Kc[0, 2] = (K[0, 2] - u0 + 0.5) * f - 0.5
    Kc[1, 2] = (K[1, 2] - v0 + 0.5) * f - 0.5
    return Kc


def caption(image: np.ndarray, lines: Sequence[str], *, background=(32, 32, 32), color=(255, 255, 255)
            ) -> np.ndarray:
    """``image`` (H, W, 3) uint8 under a bar holding ``lines`` of text, each wrapped at word
    boundaries to the image's width -> (H + bar, W, 3)."""
    img = np.asarray(image, np.uint8)
    font = ImageFont.load_default()
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    wrapped: list[str] = []
    for text in lines:
        cur = ""
        for word in text.split(" "):
            trial = f"{cur} {word}" if cur else word
            if cur and measure.textlength(trial, font=font) > img.shape[1] - 8:
                wrapped.append(cur)
                cur = word
            else:
                cur = trial
        wrapped.append(cur)
    step = _line_height()
    bar = np.empty((step * len(wrapped) + 4, img.shape[1], 3), np.uint8)
    bar[:] = np.asarray(background, np.uint8)
    pil = Image.fromarray(bar)
    draw = ImageDraw.Draw(pil)
    for k, text in enumerate(wrapped):
        draw.text((4, 2 + k * step), text, fill=tuple(color), font=font)
    return np.concatenate([np.asarray(pil), img], 0)


def montage(
    images: Sequence[np.ndarray],
    *,
    cols: int | None = None,
    gap: int = 2,
    background: Sequence[int] = (255, 255, 255),
    titles: Sequence[str] | None = None,
) -> np.ndarray:
    """Tile images row-major into a grid of equal cells.

    Cells are the largest image's height and width; smaller images sit top-left. The
    result is (rows*Hc + (rows-1)*gap, cols*Wc + (cols-1)*gap, 3).

    Args:
        images: non-empty list of (H, W, 3) uint8 or (H, W) uint8 (grey).
        cols: images per row; default all in one row.
        titles: optional per-image labels drawn inside each cell's top-left corner.

    Returns:
        (Hm, Wm, 3) uint8.
    """
    if len(images) == 0:
        raise ValueError("montage needs at least one image")
    tiles = []
    for k, im in enumerate(images):
        a = np.asarray(im)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=-1)
        if a.ndim != 3 or a.shape[-1] != 3 or a.dtype != np.uint8:
            raise ValueError(f"montage image {k}: need (H, W, 3) or (H, W) uint8, got {a.shape} {a.dtype}")
        if titles is not None and k < len(titles) and titles[k]:
            a = draw_text(a, titles[k])
        tiles.append(a)
    n = len(tiles)
    cols = n if cols is None else int(cols)
    if cols < 1:
        raise ValueError(f"cols must be >= 1, got {cols}")
    if gap < 0:
        raise ValueError(f"gap must be >= 0, got {gap}")
    rows = -(-n // cols)
    hc = max(a.shape[0] for a in tiles)
    wc = max(a.shape[1] for a in tiles)
    out = np.empty((rows * hc + (rows - 1) * gap, cols * wc + (cols - 1) * gap, 3), np.uint8)
    out[:] = np.asarray(background, np.uint8)
    for k, a in enumerate(tiles):
        r, c = divmod(k, cols)
        y, x = r * (hc + gap), c * (wc + gap)
        out[y : y + a.shape[0], x : x + a.shape[1]] = a
    return out
