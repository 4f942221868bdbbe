"""``drpose-data validate``: check a rendered dataset against docs/shard-format.md.

Three layers, each reported as plain failure lines that name shard, frame and instance:

1. Files: ``dataset.json`` parses and has the documented keys; every listed shard exists
   and matches its sha256; no unlisted ``shard-*.h5`` lies beside them.
2. Structure (every shard): attributes, required keys with their shapes and dtypes (from
   format version 2 each with fletcher32 chunk checksums), and the per-instance tables (ids
   in range, models present, rotations orthonormal, ...).
3. Content (every frame, or those picked by ``frames``): mask => depth, NOCS zero outside
   the mask and inside [-0.5, 0.5], ``visible_pixels`` equals the mask count, and three
   geometric checks per instance:
   - *pose*: Umeyama from the instance's NOCS pixels to its back-projected depth must
     give the stored s, R, t. This proves NOCS, depth and pose agree with each other,
     but a renderer that used a different pose for the image than the one it stored
     (and derived NOCS from depth with the stored one) would pass it;
   - *surface*: the NOCS pixels must lie on the model's stored complete points. NOCS
     derived with a wrong pose, or the wrong model, lands off the surface;
   - *projection* (non-circular): the model's points, moved by the stored pose and
     projected with K, must land on the instance's mask where not hidden by nearer
     depth. This compares the stored pose and points with the rendered mask/depth
     without using NOCS at all.

Nothing here raises on a bad dataset: every problem becomes a line in the report (the
CLI turns a non-empty list into a non-zero exit). Bad *arguments* (a malformed
``frames`` string) raise ValueError.
"""
from __future__ import annotations

import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from drpose.data.format import (  # noqa: F401  (re-exported: the names validate has always had)
    CHECKSUM_VERSION, FORMAT_NAME, SHARD_GLOB, SHARD_RE, SUPPORTED_FORMAT_VERSIONS, sha256_file, sidecar_path,
)

MIN_MODEL_POINTS = 2048

__all__ = [
    "DatasetError",
    "InstanceRecord",
    "ModelRecord",
    "Tolerances",
    "ValidationReport",
    "check_frame",
    "check_manifest",
    "fit_uncertainty",
    "load_manifest",
    "parse_frames",
    "sha256_file",
    "surface_threshold",
    "validate_dataset",
]


class DatasetError(ValueError):
    """The dataset directory or its dataset.json cannot be used at all."""


@dataclass(frozen=True)
class Tolerances:
    """Thresholds of the content checks (metres, degrees, fractions).

    Pose: the stored s, R, t must match the Umeyama fit within ``rotation_deg``,
    ``translation_m``, ``scale_rel`` -- half the smallest error the check must catch
    (1 deg, 2 mm, 1 %), and several times what uint16-millimetre depth rounding (0.29 mm
    rms) costs a fit on a few hundred pixels. Where the fit itself is less certain than
    that (few pixels, a thin or flat visible patch, depth noise) each tolerance widens to
    ``pose_sigmas`` standard deviations of the fit, estimated from its residual (see
    :func:`fit_uncertainty`), so a correct dataset never fails on noise.
    """

    rotation_deg: float = 0.5
    translation_m: float = 0.001
    scale_rel: float = 0.005
    pose_sigmas: float = 6.0
    max_residual_m: float = 0.001  # fit residual rms without depth noise (rounding alone: 0.29 mm)
    min_pose_pixels: int = 50  # below this a fit is too noisy to judge the pose
    nocs_slack: float = 1e-3  # float16 rounding near 0.5 is 2.4e-4-4.9e-4 (1-2 ulp)
    surface_factor: float = 3.0  # x mean model point spacing, see surface_threshold
    surface_floor: float = 1e-3
    min_surface_pixels: int = 10
    occlusion_margin_m: float = 0.005
    projection_min_fraction: float = 0.95
    projection_min_points: int = 20
    projection_dilate_px: int = 1
    rotation_orthonormal_tol: float = 1e-6
    size_diag_tol: float = 0.01  # NOCS size is the tight bbox: its diagonal is 1
    size_points_slack: float = 1e-3  # model points may not stick out of the box ``size``


@dataclass
class ValidationReport:
    """Outcome of :func:`validate_dataset`.

    ``failures``: one line per problem (at most ``max_failures`` kept; ``failures_total``
    counts all). ``warnings``: things worth knowing that do not make the dataset invalid.
    ``checked``: how many of each thing were checked.
    """

    root: Path
    failures: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=dict)
    failures_total: int = 0
    max_failures: int = 1000

    @property
    def ok(self) -> bool:
        return self.failures_total == 0

    def fail(self, line: str) -> None:
        self.failures_total += 1
        if len(self.failures) < self.max_failures:
            self.failures.append(line)

    def count(self, key: str, n: int = 1) -> None:
        self.checked[key] = self.checked.get(key, 0) + n

    def summary(self, max_lines: int = 25) -> str:
        c = self.checked
        head = (
            f"{self.root}: {'OK' if self.ok else 'FAILED'} -- "
            f"{c.get('shards', 0)} shards, {c.get('frames', 0)} frames, {c.get('instances', 0)} instances; "
            f"pose fits {c.get('pose_checks', 0)}, surface {c.get('surface_checks', 0)}, "
            f"projection {c.get('projection_checks', 0)} "
            f"(skipped: {c.get('pose_skipped_small', 0)} instances < min pixels for a pose fit, "
            f"{c.get('projection_skipped', 0)} with too few unoccluded projected points)"
        )
        lines = [head]
        if self.failures_total:
            lines.append(f"{self.failures_total} failure(s):")
            lines += [f"  {f}" for f in self.failures[:max_lines]]
            if self.failures_total > max_lines:
                lines.append(f"  ... {self.failures_total - max_lines} more")
        if self.warnings:
            lines.append(f"{len(self.warnings)} warning(s):")
            lines += [f"  {w}" for w in self.warnings[:max_lines]]
        return "\n".join(lines)


# ----------------------------------------------------------------------- manifest
def load_manifest(root: Path) -> dict[str, Any]:
    """Read ``root/dataset.json``.

    Raises:
        DatasetError: missing directory/file, unreadable or not a JSON object.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    path = root / "dataset.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing (not a drpose-shards dataset directory?)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read: {e}") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: top level must be a JSON object")
    return meta


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_manifest(meta: dict[str, Any]) -> list[str]:
    """Problems with a parsed dataset.json (empty list = fine). Pure function."""
    return _manifest_problems(meta)[0]


def _manifest_problems(meta: dict[str, Any]) -> tuple[list[str], bool]:
    """(problems, fatal): fatal when the shards cannot be interpreted at all."""
    p: list[str] = []
    dj = "dataset.json"
    if meta.get("format") != FORMAT_NAME:
        p.append(f"{dj}: 'format' is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("format_version") not in SUPPORTED_FORMAT_VERSIONS:
        p.append(
            f"{dj}: format_version {meta.get('format_version')!r} is not supported "
            f"(this reader knows {list(SUPPORTED_FORMAT_VERSIONS)})"
        )
        return p, True  # the rest of the layout may differ; stop here
    required = {
        "generator": str, "split": str, "seed": int, "config": dict, "categories": list,
        "intrinsics": list, "image_size": list, "num_frames": int, "frames_per_shard": int,
        "shards": list, "complete": bool, "skipped_meshes": list, "models": dict,
    }  # fmt: skip
    for key, typ in required.items():
        if key not in meta:
            p.append(f"{dj}: missing key '{key}'")
        elif typ is int and not _is_int(meta[key]) or typ is not int and not isinstance(meta[key], typ):
            p.append(f"{dj}: '{key}' must be {typ.__name__}, got {type(meta[key]).__name__}")
    if p:
        return p, True
    if meta["split"] not in ("train", "val", "test"):
        p.append(f"{dj}: split {meta['split']!r} is not one of train, val, test")
    cats = meta["categories"]
    for i, c in enumerate(cats):
        if not isinstance(c, dict) or set(c) < {"id", "name", "symmetry"}:
            p.append(f"{dj}: categories[{i}] must have id, name, symmetry")
            continue
        if c["id"] != i + 1:
            p.append(f"{dj}: categories[{i}] has id {c['id']!r}, expected {i + 1} (1-based, in order)")
        if c["symmetry"] not in ("none", "y"):
            p.append(f"{dj}: categories[{i}] ({c.get('name')}) symmetry {c['symmetry']!r} is not none or y")
    names = [c.get("name") for c in cats if isinstance(c, dict)]
    if len(set(names)) != len(names):
        p.append(f"{dj}: duplicate category names {names}")
    fatal = False
    try:
        Kf = np.asarray(meta["intrinsics"], np.float64)
        if Kf.shape != (3, 3) or not np.all(np.isfinite(Kf)):
            raise ValueError
        if not (Kf[0, 0] > 0 and Kf[1, 1] > 0 and Kf[1, 0] == 0 and Kf[2, 0] == 0 and Kf[2, 1] == 0 and Kf[2, 2] == 1):
            p.append(f"{dj}: intrinsics {Kf.tolist()} is not [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
            fatal = True
    except (TypeError, ValueError):
        p.append(f"{dj}: intrinsics must be a 3x3 list of numbers, got {meta['intrinsics']!r}")
        fatal = True
    size = meta["image_size"]
    if len(size) != 2 or not all(_is_int(v) and v > 0 for v in size):
        p.append(f"{dj}: image_size must be [W, H] positive integers, got {size!r}")
        fatal = True
    if meta["num_frames"] < 0 or meta["frames_per_shard"] < 1:
        p.append(f"{dj}: num_frames must be >= 0 and frames_per_shard >= 1")
    expect_first = 0
    files = set()
    for i, sh in enumerate(meta["shards"]):
        where = f"{dj}: shards[{i}]"
        if not isinstance(sh, dict) or set(sh) < {"file", "first_frame", "frames", "sha256"}:
            p.append(f"{where} must have file, first_frame, frames, sha256")
            continue
        f = sh["file"]
        if not isinstance(f, str) or not SHARD_RE.match(f):
            p.append(f"{where}: file {f!r} is not a plain shard-NNNNN.h5 name")
        elif f in files:
            p.append(f"{where}: {f} is listed twice")
        files.add(f)
        if not (_is_int(sh["frames"]) and 1 <= sh["frames"] <= meta["frames_per_shard"]):
            p.append(f"{where} ({f}): frames {sh['frames']!r} not in 1..frames_per_shard={meta['frames_per_shard']}")
        ff = sh["first_frame"]
        if meta["complete"] and ff != expect_first:
            p.append(f"{where} ({f}): first_frame {ff!r}, expected {expect_first} (shards are contiguous)")
        elif not meta["complete"] and not (_is_int(ff) and ff >= expect_first and ff % meta["frames_per_shard"] == 0):
            p.append(f"{where} ({f}): first_frame {ff!r} is not an ascending multiple of frames_per_shard")
        if _is_int(sh["frames"]):
            expect_first = (ff if _is_int(ff) else expect_first) + sh["frames"]
            if not meta["complete"] and _is_int(ff) and sh["frames"] != min(meta["frames_per_shard"], meta["num_frames"] - ff):
                p.append(f"{where} ({f}): frames {sh['frames']} does not fit first_frame {ff} and num_frames")
        if not (isinstance(sh["sha256"], str) and re.fullmatch(r"[0-9a-f]{64}", sh["sha256"])):
            p.append(f"{where} ({f}): sha256 is not 64 lowercase hex digits")
    if meta["complete"] and expect_first != meta["num_frames"]:
        p.append(f"{dj}: shards hold {expect_first} frames but num_frames is {meta['num_frames']}")
    if not meta["complete"]:
        p.append(
            f"{dj}: complete is false ({len(meta['shards'])} shards listed; other partitions pending or rendering "
            "interrupted: rerun drpose-data render to finish)"
        )
    for key, m in meta["models"].items():
        if not isinstance(m, dict) or not {"category", "source", "split"} <= set(m):
            p.append(f"{dj}: models[{key!r}] must have category, source, split")
    return p, fatal


def parse_frames(spec: str | None, num_frames: int) -> np.ndarray:
    """Global frame indices picked by ``spec``.

    ``spec``: comma-separated items, each an index ``i`` or a Python-style slice
    ``a:b`` / ``a:b:step`` (parts optional, negative counts from the end), e.g.
    ``"0:100"``, ``"::10"``, ``"3,7,20:30"``. None = all frames.

    Returns:
        (K,) sorted unique int64 indices in [0, num_frames).

    Raises:
        ValueError: malformed item or index out of range.
    """
    if spec is None:
        return np.arange(num_frames, dtype=np.int64)
    out: set[int] = set()
    for item in str(spec).split(","):
        item = item.strip()
        if not item:
            raise ValueError(f"frames {spec!r}: empty item")
        try:
            if ":" in item:
                parts = item.split(":")
                if len(parts) > 3:
                    raise ValueError
                a, b, c = (int(x) if x.strip() else None for x in parts + [""] * (3 - len(parts)))
                if c == 0:
                    raise ValueError
                out.update(range(num_frames)[slice(a, b, c)])
            else:
                i = int(item)
                j = i + num_frames if i < 0 else i
                if not 0 <= j < num_frames:
                    raise IndexError
                out.add(j)
        except IndexError:
            raise ValueError(f"frames {spec!r}: index {item} outside 0..{num_frames - 1}") from None
        except ValueError:
            raise ValueError(f"frames {spec!r}: {item!r} is not an index or a:b[:step] slice") from None
    return np.array(sorted(out), dtype=np.int64)


# ---------------------------------------------------------------- content checks
def surface_threshold(points: np.ndarray, factor: float = 3.0, floor: float = 1e-3) -> float:
    """Largest allowed mean distance from a NOCS pixel to its nearest model point.

    For ``P`` points spread area-uniformly (a Poisson process of density P/A on a surface
    of area A) the mean distance from a point of the surface to its nearest sample is
    ~0.5 sqrt(A/P), and (Slivnyak) so is the mean nearest-neighbour distance *between*
    the samples, which we can measure without knowing A. Evenly spaced (blue-noise)
    samples only raise that self distance. The threshold is ``factor`` (3) times it,
    ~1.5 sqrt(A/P): a correct NOCS map sits ~1/3 of the way there, while NOCS from a wrong
    pose or model is off by a sizeable fraction of the object. The floor keeps float16
    rounding of NOCS (<= 2.4e-4) from mattering for very dense point sets.

    Args:
        points: (P, 3) model points, P >= 2.

    Returns:
        threshold in NOCS units.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64)
    d, _ = cKDTree(pts).query(pts, k=2)
    return max(factor * float(d[:, 1].mean()), floor)


def fit_uncertainty(dst: np.ndarray, residual_rms: float, lever: float) -> tuple[float, float, float]:
    """First-order standard deviations of an Umeyama fit's rotation, translation, scale.

    With per-point noise sigma on N target points of covariance C (eigenvalues
    l1 <= l2 <= l3), the rotation's information about its worst axis is N (l1 + l2) /
    sigma^2, the scale's (relative) N (l1 + l2 + l3) / sigma^2, and the translation is the
    centroid's error sigma / sqrt(N) plus the rotation's and scale's errors times the lever
    arm from the centroid to the NOCS origin. sigma is taken as the residual's full rms norm
    (conservative: depth rounding and sensor noise lie mostly along the viewing ray, so
    the per-axis noise can be as large as that).

    Args:
        dst: (N, 3) target points (metres). residual_rms: rms residual norm of the fit.
        lever: |s R mean(src)|, metres.

    Returns:
        (rotation std in radians, translation std in metres, relative scale std).
        A collinear patch gives an infinite rotation std (unresolvable, not a failure).
    """
    n = len(dst)
    c = dst - dst.mean(0)
    lam = np.clip(np.linalg.eigvalsh(c.T @ c / n), 0.0, None)
    sigma = float(residual_rms)
    rot = sigma / math.sqrt(n * (lam[0] + lam[1])) if lam[0] + lam[1] > 0 else math.inf
    scale = sigma / math.sqrt(n * lam.sum()) if lam.sum() > 0 else math.inf
    return rot, sigma / math.sqrt(n) + (rot + scale) * lever, scale


@dataclass
class ModelRecord:
    """A shard's model: complete NOCS points, a KD-tree over them, the surface threshold."""

    points: np.ndarray  # (P, 3) float64
    category: str
    tree: Any = None
    threshold: float = 0.0


@dataclass
class InstanceRecord:
    """One row of a shard's instance table (``row`` = its position in the table)."""

    row: int
    index: int
    category: int
    model: str
    s: float
    R: np.ndarray
    t: np.ndarray
    visible_pixels: int

    def label(self, categories: list[str]) -> str:
        if self.category == 0:
            name = "distractor"
        elif 1 <= self.category <= len(categories):
            name = categories[self.category - 1]
        else:
            name = f"category {self.category}?"
        return f"instance {self.index} (row {self.row}, {name}, model {self.model})"


def _dilate(m: np.ndarray, r: int) -> np.ndarray:
    """Binary dilation by a (2r+1)^2 square (Chebyshev distance <= r)."""
    if r <= 0:
        return m
    h, w = m.shape
    p = np.pad(m, r)
    out = np.zeros_like(m)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= p[r + dy : r + dy + h, r + dx : r + dx + w]
    return out


def _first_pixel(sel: np.ndarray) -> str:
    v, u = np.argwhere(sel)[0]
    return f"first at (u={u}, v={v})"


def check_frame(
    depth_m: np.ndarray,
    mask: np.ndarray,
    nocs: np.ndarray,
    instances: list[InstanceRecord],
    K: np.ndarray,
    models: dict[str, ModelRecord],
    categories: list[str],
    tol: Tolerances,
    count: Callable[[str], None] = lambda key: None,
    depth_noise: bool = False,
) -> list[str]:
    """All content checks of one frame; returns failure messages (without shard prefix).

    Args:
        depth_m: (H, W) float64 metres, 0 = no depth.
        mask: (H, W) integer instance ids. nocs: (H, W, 3) float.
        instances: the frame's rows of the instance table.
        K: (3, 3). models: key -> model (points, KD-tree, surface threshold).
        count: called with a counter name for every check run (statistics).
        depth_noise: the dataset has sensor noise on depth (config noise.enabled): mask
            pixels may then lack depth (dropout, holes) and the fit residual is not
            bounded by rounding alone.
    """
    import torch

    from drpose.geometry import backproject, project, rotation_angle_deg, umeyama, umeyama_is_degenerate

    out: list[str] = []
    H, W = mask.shape
    has_depth = depth_m > 0
    fg = mask > 0
    bad = fg & ~has_depth
    if depth_noise:
        count("mask_depth_skipped_noise")
    elif bad.any():
        out.append(f"{int(bad.sum())} mask pixels (mask > 0) have no depth, {_first_pixel(bad)}")
    finite = np.all(np.isfinite(nocs), axis=-1)
    if not finite.all():
        out.append(f"{int((~finite).sum())} NOCS pixels are NaN/inf, {_first_pixel(~finite)}")
    outside = ~fg & np.any(nocs != 0, axis=-1)
    if outside.any():
        out.append(f"{int(outside.sum())} NOCS pixels are non-zero outside the mask, {_first_pixel(outside)}")
    rng = fg & finite & np.any(np.abs(nocs) > 0.5 + tol.nocs_slack, axis=-1)
    if rng.any():
        worst = float(np.abs(nocs[rng]).max())
        out.append(f"{int(rng.sum())} NOCS pixels outside [-0.5, 0.5] (max |x| {worst:.4f}), {_first_pixel(rng)}")
    ids = set(np.unique(mask[fg]).tolist())
    missing = sorted(ids - {i.index for i in instances})
    if missing:
        out.append(f"mask values {missing} have no row in instances/")

    depth_t = torch.from_numpy(depth_m)
    K_t = torch.from_numpy(np.asarray(K, np.float64))
    for inst in instances:
        lab = inst.label(categories)
        sel = (mask == inst.index) & has_depth
        n = int(sel.sum())
        count("instances")
        if n != inst.visible_pixels:
            out.append(f"{lab}: visible_pixels is {inst.visible_pixels} but {n} pixels have mask == {inst.index} and depth")
        model = models.get(inst.model)
        if n >= tol.min_pose_pixels:
            count("pose_checks")
            pts, pix = backproject(depth_t, K_t, torch.from_numpy(sel))
            src = torch.from_numpy(np.ascontiguousarray(nocs[pix[:, 0].numpy(), pix[:, 1].numpy()], dtype=np.float64))
            if not bool(torch.isfinite(src).all()):
                out.append(f"{lab}: NOCS not finite; pose not checked")
            elif bool(umeyama_is_degenerate(src)):
                out.append(f"{lab}: all {n} NOCS pixels are the same point; pose cannot be fitted")
            else:
                s_fit, R_fit, t_fit = umeyama(src, pts)
                R_st = torch.from_numpy(inst.R)
                rot = float(rotation_angle_deg(R_fit, R_st))
                dt = float(np.linalg.norm(t_fit.numpy() - inst.t))
                ds = abs(float(s_fit) / inst.s - 1.0)
                resid = float((s_fit * src @ R_fit.T + t_fit - pts).norm(dim=-1).square().mean().sqrt())
                lever = float((s_fit * R_fit @ src.mean(0)).norm())
                sd_rot, sd_t, sd_s = fit_uncertainty(pts.numpy(), resid, lever)
                z = tol.pose_sigmas
                tol_rot = max(tol.rotation_deg, z * math.degrees(sd_rot))
                tol_t = max(tol.translation_m, z * sd_t)
                tol_s = max(tol.scale_rel, z * sd_s)
                fit = f"(Umeyama fit of NOCS to depth on {n} pixels, residual {resid * 1e3:.2f} mm)"
                if rot > tol_rot:
                    out.append(f"{lab}: rotation differs from depth+NOCS by {rot:.3f} deg > {tol_rot:.3f} deg {fit}")
                if dt > tol_t:
                    out.append(f"{lab}: translation differs from depth+NOCS by {dt * 1e3:.3f} mm > {tol_t * 1e3:.3f} mm {fit}")
                if ds > tol_s:
                    out.append(f"{lab}: scale differs from depth+NOCS by {ds * 100:.3f} % > {tol_s * 100:.3f} % {fit}")
                if not depth_noise and resid > tol.max_residual_m:
                    out.append(
                        f"{lab}: NOCS and depth are not related by one similarity: fit residual {resid * 1e3:.2f} mm "
                        f"> {tol.max_residual_m * 1e3:g} mm without depth noise"
                    )
        else:
            count("pose_skipped_small")
        if model is None:
            continue  # reported by the structure check
        if n >= tol.min_surface_pixels:
            count("surface_checks")
            q = nocs[sel].astype(np.float64)
            q = q[np.all(np.isfinite(q), axis=-1)]
            if len(q):
                d, _ = model.tree.query(q, k=1)
                mean = float(d.mean())
                if mean > model.threshold:
                    out.append(
                        f"{lab}: NOCS pixels lie off the model's surface points: mean nearest-point distance "
                        f"{mean:.4f} > {model.threshold:.4f} (NOCS units)"
                    )
        # Non-circular: stored pose + model points + K against the rendered mask/depth.
        X = inst.s * model.points @ inst.R.T + inst.t
        X = X[X[:, 2] > 1e-3]
        if len(X):
            uv = project(torch.from_numpy(X), K_t).numpy()
            u = np.rint(uv[:, 0]).astype(np.int64)
            v = np.rint(uv[:, 1]).astype(np.int64)
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            u, v, z = u[inside], v[inside], X[inside, 2]
            d_px = depth_m[v, u]
            visible = ~((d_px > 0) & (z > d_px + tol.occlusion_margin_m))
            m = int(visible.sum())
        else:
            m = 0
        if m < tol.projection_min_points:
            count("projection_skipped")
            continue
        count("projection_checks")
        near = _dilate(mask == inst.index, tol.projection_dilate_px)
        frac = float(near[v[visible], u[visible]].mean())
        if frac < tol.projection_min_fraction:
            out.append(
                f"{lab}: only {frac * 100:.1f} % of {m} unoccluded projected model points land on its mask "
                f"(need {tol.projection_min_fraction * 100:g} %): stored pose, model points, K and rendering disagree"
            )
    return out


# ------------------------------------------------------------------ structure
_INT, _FLOAT, _BOOL, _STR = "integer", "float", "bool", "string"


def _dtype_ok(ds, want) -> bool:
    import h5py

    dt = ds.dtype
    if want == _INT:
        return dt.kind in "iu"
    if want == _FLOAT:
        return dt.kind == "f"
    if want == _BOOL:
        return dt.kind == "b"
    if want == _STR:
        return h5py.check_string_dtype(dt) is not None
    return any(dt == np.dtype(w) for w in want)


def _check_dataset(h, key: str, shape: tuple, want, where: str) -> str | None:
    import h5py

    if key not in h:
        return f"{where}: missing dataset '{key}'"
    ds = h[key]
    if not isinstance(ds, h5py.Dataset):
        return f"{where}: '{key}' is not a dataset"
    if tuple(ds.shape) != tuple(shape):
        return f"{where}: '{key}' has shape {tuple(ds.shape)}, expected {tuple(shape)}"
    if not _dtype_ok(ds, want):
        exp = want if isinstance(want, str) else " or ".join(str(np.dtype(w)) for w in want)
        return f"{where}: '{key}' has dtype {ds.dtype}, expected {exp}"
    return None


def _attr_equal(got, want) -> bool:
    if isinstance(got, bytes):
        got = got.decode(errors="replace")
    if isinstance(want, str):
        return isinstance(got, str) and got == want
    try:
        return np.ndim(got) == 0 and bool(np.isclose(float(got), float(want), rtol=1e-9, atol=0))
    except (TypeError, ValueError):
        return False


def _rigid_problems(R: np.ndarray, tol: float) -> np.ndarray:
    """(M,) bool: rotation (M,3,3) not orthonormal with det +1."""
    eye = np.eye(3)
    err = np.abs(np.einsum("mji,mjk->mik", R, R) - eye).max(axis=(1, 2)) if len(R) else np.zeros(0)
    det = np.linalg.det(R) if len(R) else np.zeros(0)
    return ~(np.isfinite(err) & (err < tol) & (det > 0))


def _check_structure(h, name: str, entry: dict, meta: dict, rep: ValidationReport, tol: Tolerances):
    """Attributes, keys/shapes/dtypes and instance tables of one open shard.

    Returns (instances by frame index, models by key, K, depth_unit) if the content checks
    can run, else None (the reasons are already in ``rep``).
    """
    import h5py
    from scipy.spatial import cKDTree

    W, H = meta["image_size"]
    N = entry["frames"]
    attrs = dict(h.attrs)
    expected_attrs = {
        "format_version": meta["format_version"], "split": meta["split"], "first_frame": entry["first_frame"],
        "num_frames": N, "width": W, "height": H, "depth_unit": 0.001,
    }  # fmt: skip
    for key, want in expected_attrs.items():
        if key not in attrs:
            rep.fail(f"{name}: missing attribute '{key}'")
            continue
        got = attrs[key]
        if not _attr_equal(got, want):
            shown = got.tolist() if isinstance(got, np.generic | np.ndarray) else got
            rep.fail(f"{name}: attribute {key} = {shown!r}, expected {want!r} (from dataset.json)")
    if _is_int(meta["format_version"]) and meta["format_version"] >= CHECKSUM_VERSION:
        unchecked: list[str] = []

        def no_checksum(key, obj) -> None:  # visititems stops at the first non-None return
            if isinstance(obj, h5py.Dataset) and not obj.fletcher32:
                unchecked.append(key)

        h.visititems(no_checksum)
        if unchecked:
            rep.fail(f"{name}: format_version {meta['format_version']} needs fletcher32 chunk checksums on every "
                     f"dataset; {len(unchecked)} have none, e.g. '{unchecked[0]}'")
    K = None
    try:
        K = np.asarray(attrs["K"], np.float64)
        if K.shape != (3, 3) or not np.allclose(K, np.asarray(meta["intrinsics"], np.float64), rtol=1e-9, atol=1e-9):
            rep.fail(f"{name}: attribute K = {K.tolist()} differs from dataset.json intrinsics")
            K = None
    except KeyError:
        rep.fail(f"{name}: missing attribute 'K'")
    except (TypeError, ValueError):
        rep.fail(f"{name}: attribute K is not a 3x3 numeric array")
    try:
        unit = float(attrs["depth_unit"])
    except (KeyError, TypeError, ValueError):
        unit = None  # reported above
    if K is None or unit is None or not unit > 0:
        return None

    fails_before = rep.failures_total

    core = {
        "color": ((N, H, W, 3), ("uint8",)),
        "depth": ((N, H, W), ("uint16",)),
        "mask": ((N, H, W), ("uint8",)),
        "nocs": ((N, H, W, 3), ("float16", "float32")),
        "frame_index": ((N,), _INT),
        "camera_pose": ((N, 4, 4), _FLOAT),
    }
    for key, (shape, want) in core.items():
        if (msg := _check_dataset(h, key, shape, want, name)) is not None:
            rep.fail(msg)
    if "instances/frame" not in h or not isinstance(h["instances/frame"], h5py.Dataset):
        rep.fail(f"{name}: missing dataset 'instances/frame'")
        return None
    M = h["instances/frame"].shape[0] if h["instances/frame"].ndim == 1 else -1
    table = {
        "frame": ((M,), _INT), "index": ((M,), _INT), "category": ((M,), _INT), "model": ((M,), _STR),
        "R": ((M, 3, 3), _FLOAT), "t": ((M, 3), _FLOAT), "s": ((M,), _FLOAT), "size": ((M, 3), _FLOAT),
        "handle_visible": ((M,), _BOOL), "visible_pixels": ((M,), _INT),
    }  # fmt: skip
    for key, (shape, want) in table.items():
        if (msg := _check_dataset(h, f"instances/{key}", shape, want, name)) is not None:
            rep.fail(msg)
    if rep.failures_total > fails_before:
        return None  # shapes are wrong: value checks would only repeat the same news

    fi = h["frame_index"][()]
    if not np.array_equal(fi, np.arange(entry["first_frame"], entry["first_frame"] + N)):
        rep.fail(f"{name}: frame_index is not {entry['first_frame']}..{entry['first_frame'] + N - 1}")
    cp = h["camera_pose"][()]
    bad = _rigid_problems(cp[:, :3, :3], 1e-6) | ~np.all(np.isclose(cp[:, 3], [0, 0, 0, 1]), axis=1)
    for i in np.nonzero(bad)[0]:
        rep.fail(f"{name} frame {i}: camera_pose is not a rigid camera-to-world transform")

    g = h["instances"]
    frame = g["frame"][()].astype(np.int64)
    index = g["index"][()].astype(np.int64)
    cat = g["category"][()].astype(np.int64)
    model = list(g["model"].asstr()[()]) if M else []
    R, t, s, size = g["R"][()], g["t"][()], g["s"][()], g["size"][()]
    handle = g["handle_visible"][()]
    vis = g["visible_pixels"][()].astype(np.int64)
    cats = [c["name"] for c in meta["categories"]]
    rep.count("table_rows", M)

    # Models: present, well-formed; point extents bound by each instance's size.
    models: dict[str, ModelRecord] = {}
    mg = h.get("models")
    for key in sorted(set(model)):
        where = f"{name}: models/{key}"
        if mg is None or key not in mg or "points" not in mg[key]:
            rep.fail(f"{where}/points: missing (referenced by instances)")
            continue
        ds = mg[key]["points"]
        if ds.ndim != 2 or ds.shape[1] != 3 or ds.dtype != np.float32:
            rep.fail(f"{where}/points has shape {ds.shape} dtype {ds.dtype}, expected (P, 3) float32")
            continue
        pts = ds[()].astype(np.float64)
        if len(pts) < MIN_MODEL_POINTS:
            rep.fail(f"{where}/points has {len(pts)} points, need >= {MIN_MODEL_POINTS}")
            continue
        if not np.all(np.isfinite(pts)):
            rep.fail(f"{where}/points contains NaN/inf")
            continue
        if np.abs(pts).max() > 0.5 + tol.nocs_slack:
            rep.fail(f"{where}/points leave [-0.5, 0.5]^3 (max |x| {np.abs(pts).max():.4f})")
        a = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in mg[key].attrs.items()}
        for req in ("category", "source"):
            if req not in a:
                rep.fail(f"{where}: missing attribute '{req}'")
        if key not in meta["models"]:
            rep.fail(f"{where}: not listed in dataset.json models")
        thr = surface_threshold(pts, tol.surface_factor, tol.surface_floor)
        models[key] = ModelRecord(pts, str(a.get("category", "")), cKDTree(pts), thr)

    seen: set[tuple[int, int]] = set()
    bad_R = _rigid_problems(R, tol.rotation_orthonormal_tol)
    by_frame: dict[int, list[InstanceRecord]] = {}
    for j in range(M):
        inst = InstanceRecord(j, int(index[j]), int(cat[j]), model[j], float(s[j]), R[j], t[j], int(vis[j]))
        where = f"{name} frame {frame[j]} {inst.label(cats)}"
        problems = []
        if not 0 <= frame[j] < N:
            problems.append(f"frame {frame[j]} outside 0..{N - 1}")
        if not 1 <= index[j] <= 255:
            problems.append(f"index {index[j]} outside 1..255")
        if (frame[j], index[j]) in seen:
            problems.append("duplicate (frame, index)")
        seen.add((int(frame[j]), int(index[j])))
        if not 0 <= cat[j] <= len(cats):
            problems.append(f"category {cat[j]} outside 0..{len(cats)}")
        elif cat[j] > 0 and inst.model in models and models[inst.model].category != cats[cat[j] - 1]:
            problems.append(f"model category {models[inst.model].category!r} differs from {cats[cat[j] - 1]!r}")
        if bad_R[j]:
            problems.append("R is not a rotation (orthonormal, det +1)")
        if not (np.isfinite(s[j]) and s[j] > 0):
            problems.append(f"s = {s[j]} is not positive")
        if not (np.all(np.isfinite(t[j])) and t[j][2] > 0):
            problems.append(f"t = {t[j].tolist()} is not finite in front of the camera")
        sz = size[j]
        if not (np.all(np.isfinite(sz)) and np.all(sz > 0)):
            problems.append(f"size {sz.tolist()} is not positive")
        elif abs(np.linalg.norm(sz) - 1.0) > tol.size_diag_tol:
            problems.append(f"size {np.round(sz, 4).tolist()} has diagonal {np.linalg.norm(sz):.4f}, expected 1")
        elif inst.model in models:
            ext = 2.0 * np.abs(models[inst.model].points).max(axis=0)  # size is the origin-centred box
            if np.any(ext > sz + tol.size_points_slack):
                problems.append(f"model points reach 2 max|x| = {np.round(ext, 4).tolist()}, beyond size {np.round(sz, 4).tolist()}")
        if 1 <= cat[j] <= len(cats) and cats[cat[j] - 1] != "mug" and not handle[j]:
            problems.append("handle_visible is false for a category without a handle")
        if vis[j] < 0:
            problems.append(f"visible_pixels {vis[j]} < 0")
        for pmsg in problems:
            rep.fail(f"{where}: {pmsg}")
        if 0 <= frame[j] < N:  # content checks still run: they say more about what is wrong
            by_frame.setdefault(int(frame[j]), []).append(inst)
    return by_frame, models, K, unit


# ------------------------------------------------------------------ driver
def validate_dataset(
    root: Path,
    *,
    frames: str | None = None,
    progress: bool = True,
    tolerances: Tolerances | None = None,
    max_failures: int = 1000,
) -> ValidationReport:
    """Validate a dataset directory; never raises for a bad dataset.

    Args:
        root: dataset directory (holds dataset.json).
        frames: which global frames get the content checks (see :func:`parse_frames`);
            files and structure of every shard are always checked.
        progress: show a tqdm bar on stderr.
        tolerances: thresholds; defaults are documented on :class:`Tolerances`.
        max_failures: failure lines kept (all are counted).

    Returns:
        ValidationReport (``ok`` iff no failures).

    Raises:
        ValueError: ``frames`` is malformed or out of range.
    """
    import h5py
    from tqdm import tqdm

    tol = tolerances or Tolerances()
    root = Path(root)
    rep = ValidationReport(root=root, max_failures=max_failures)
    try:
        meta = load_manifest(root)
    except DatasetError as e:
        rep.fail(str(e))
        return rep
    problems, fatal = _manifest_problems(meta)
    for p in problems:
        rep.fail(p)
    if fatal:
        return rep
    shards = [
        s for s in meta["shards"] if isinstance(s, dict) and isinstance(s.get("file"), str) and SHARD_RE.match(s["file"])
    ]
    selected = parse_frames(frames, int(meta["num_frames"]))
    cats = [c["name"] for c in meta["categories"]]
    noise_cfg = meta["config"].get("noise") if isinstance(meta["config"], dict) else None
    depth_noise = bool(isinstance(noise_cfg, dict) and noise_cfg.get("enabled", False))
    if depth_noise:
        rep.warnings.append(
            "depth noise is enabled (config noise.enabled): mask pixels without depth are allowed and pose "
            "tolerances widen with the fit residual"
        )

    listed = {s["file"] for s in shards}
    for p in sorted(root.glob(SHARD_GLOB)):
        if p.name not in listed:
            rep.fail(f"{p.name}: shard file not listed in dataset.json")
    tmp = sorted(p.name for p in root.glob(".tmp-*"))
    if tmp:
        rep.warnings.append(f"{len(tmp)} leftover temporary file(s) from an interrupted run, e.g. {tmp[0]}")
    if meta["skipped_meshes"]:
        rep.warnings.append(f"{len(meta['skipped_meshes'])} mesh(es) were skipped by the generator (see dataset.json)")

    todo = sum(int(np.sum((selected >= s["first_frame"]) & (selected < s["first_frame"] + s["frames"]))) for s in shards)
    bar = tqdm(total=todo, desc="validate", unit="frame", disable=not progress, file=sys.stderr)
    try:
        for entry in shards:
            name = entry["file"]
            path = root / name
            if not path.is_file():
                rep.fail(f"{name}: listed in dataset.json but missing")
                continue
            rep.count("shards")
            try:
                digest = sha256_file(path)
            except OSError as e:
                rep.fail(f"{name}: cannot read: {e}")
                continue
            side = sidecar_path(path)  # the writer's record of the digest
            if side.is_file():
                try:
                    side_digest = side.read_text().strip()
                except OSError:
                    side_digest = ""
                if side_digest != entry["sha256"]:
                    rep.fail(f"{name}: sidecar {side.name} disagrees with dataset.json's sha256")
            if digest != entry["sha256"]:
                # Not opened: the HDF5 library can hang or crash on arbitrary corruption.
                rep.fail(
                    f"{name}: sha256 {digest[:12]}... does not match dataset.json {entry['sha256'][:12]}... "
                    "(file changed or corrupt; not opened, regenerate it)"
                )
                bar.update(int(np.sum((selected >= entry["first_frame"]) & (selected < entry["first_frame"] + entry["frames"]))))
                continue
            picks = selected[(selected >= entry["first_frame"]) & (selected < entry["first_frame"] + entry["frames"])]
            _validate_shard(path, name, entry, meta, cats, picks, rep, tol, bar, depth_noise)
    finally:
        bar.close()
    return rep


def _validate_shard(path, name, entry, meta, cats, picks, rep, tol, bar, depth_noise: bool) -> None:
    import h5py

    try:
        h = h5py.File(path, "r")
    except Exception as e:  # any h5py/HDF5 failure means the file is not a readable shard
        rep.fail(f"{name}: cannot be opened as HDF5 ({type(e).__name__}: {e})")
        bar.update(len(picks))
        return
    with h:
        try:
            res = _check_structure(h, name, entry, meta, rep, tol)
        except Exception as e:  # corrupt metadata/chunks surface as assorted h5py errors
            rep.fail(f"{name}: unreadable structure ({type(e).__name__}: {e})")
            res = None
        if res is None:
            if len(picks):
                rep.fail(f"{name}: content checks skipped for {len(picks)} frame(s) because of the problems above")
            bar.update(len(picks))
            return
        by_frame, models, K, unit = res
        for g in picks:
            i = int(g - entry["first_frame"])
            where = f"{name} frame {i} (global {int(g)})"
            try:
                depth = h["depth"][i].astype(np.float64) * unit
                mask = h["mask"][i]
                nocs = h["nocs"][i].astype(np.float64)
                h["color"][i]  # read it once so a corrupt colour chunk is noticed
            except Exception as e:  # corrupt chunk: report, keep going with the next frame
                rep.fail(f"{where}: cannot read frame data ({type(e).__name__}: {e})")
                bar.update(1)
                continue
            rep.count("frames")
            try:
                msgs = check_frame(
                    depth, mask, nocs, by_frame.get(i, []), K, models, cats, tol, count=rep.count, depth_noise=depth_noise
                )
            except Exception as e:  # values so broken that a check itself failed: still one line
                msgs = [f"checks could not run ({type(e).__name__}: {e})"]
            for m in msgs:
                rep.fail(f"{where}: {m}")
            bar.update(1)
