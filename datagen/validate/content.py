"""Layer 3 of ``drpose-data validate``: the content of each frame (docs/shard-format.md).

Per frame, :func:`check_pixels`: mask => depth (without depth noise), NOCS finite, zero
outside the mask and inside [-0.5, 0.5], every mask value has a table row. Per instance,
``visible_pixels`` equals its mask count, and three geometric checks:

- :func:`check_pose`: Umeyama from the instance's NOCS pixels to its back-projected depth
  must give the stored s, R, t. This proves NOCS, depth and pose agree with each other, but
  a renderer that used a different pose for the image than the one it stored (and derived
  NOCS from depth with the stored one) would pass it;
- :func:`check_surface`: the NOCS pixels must lie on the model's stored complete points.
  NOCS derived with a wrong pose, or the wrong model, lands off the surface;
- :func:`check_projection` (non-circular): the model's points, moved by the stored pose and
  projected with K, must land on the instance's mask where not hidden by nearer depth. This
  compares the stored pose and points with the rendered mask/depth without using NOCS at all.

Each returns failure messages without the shard/frame/instance prefix; :func:`check_frame`
runs them all and prefixes the instance.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

__all__ = ["InstanceRecord", "ModelRecord", "Tolerances", "check_frame", "check_pixels", "check_pose",
           "check_projection", "check_surface", "fit_uncertainty", "surface_threshold"]

Count = Callable[[str], None]


def _no_count(key: str) -> None:
    pass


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
    count: Count = _no_count,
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
    out = check_pixels(depth_m, mask, nocs, instances, tol, count, depth_noise)
    has_depth = depth_m > 0
    for inst in instances:
        sel = (mask == inst.index) & has_depth
        n = int(sel.sum())
        count("instances")
        msgs = []
        if n != inst.visible_pixels:
            msgs.append(f"visible_pixels is {inst.visible_pixels} but {n} pixels have mask == {inst.index} and depth")
        msgs += check_pose(inst, sel, depth_m, nocs, K, tol, count, depth_noise)
        model = models.get(inst.model)
        if model is not None:  # a missing model is reported by the structure check
            msgs += check_surface(nocs[sel], model, tol, count)
            msgs += check_projection(inst, model, depth_m, mask, K, tol, count)
        lab = inst.label(categories)
        out += [f"{lab}: {m}" for m in msgs]
    return out


def check_pixels(depth_m: np.ndarray, mask: np.ndarray, nocs: np.ndarray, instances: list[InstanceRecord],
                 tol: Tolerances, count: Count = _no_count, depth_noise: bool = False) -> list[str]:
    """Pixel rules of a frame: mask => depth (not with depth noise), NOCS finite, zero outside the
    mask and inside [-0.5, 0.5] (``tol.nocs_slack``), a table row for every mask value.

    Args:
        depth_m: (H, W) metres, 0 = no depth. mask: (H, W) ids. nocs: (H, W, 3).
    """
    out: list[str] = []
    fg = mask > 0
    bad = fg & ~(depth_m > 0)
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
    return out


def check_pose(inst: InstanceRecord, sel: np.ndarray, depth_m: np.ndarray, nocs: np.ndarray, K: np.ndarray,
               tol: Tolerances, count: Count = _no_count, depth_noise: bool = False) -> list[str]:
    """The stored s, R, t against the Umeyama fit of the instance's NOCS pixels to its depth.

    Skipped below ``tol.min_pose_pixels``. Each tolerance widens to ``tol.pose_sigmas``
    standard deviations of the fit (:func:`fit_uncertainty`); without depth noise the fit's
    residual must also stay below ``tol.max_residual_m``.

    Args:
        sel: (H, W) bool, the instance's pixels with depth. depth_m: (H, W) metres.
        nocs: (H, W, 3). K: (3, 3).
    """
    import torch

    from drpose.geometry import backproject, rotation_angle_deg, umeyama, umeyama_is_degenerate

    n = int(sel.sum())
    if n < tol.min_pose_pixels:
        count("pose_skipped_small")
        return []
    count("pose_checks")
    K_t = torch.from_numpy(np.asarray(K, np.float64))
    pts, pix = backproject(torch.from_numpy(depth_m), K_t, torch.from_numpy(sel))
    src = torch.from_numpy(np.ascontiguousarray(nocs[pix[:, 0].numpy(), pix[:, 1].numpy()], dtype=np.float64))
    if not bool(torch.isfinite(src).all()):
        return ["NOCS not finite; pose not checked"]
    if bool(umeyama_is_degenerate(src)):
        return [f"all {n} NOCS pixels are the same point; pose cannot be fitted"]
    out = []
    s_fit, R_fit, t_fit = umeyama(src, pts)
    rot = float(rotation_angle_deg(R_fit, torch.from_numpy(inst.R)))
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
        out.append(f"rotation differs from depth+NOCS by {rot:.3f} deg > {tol_rot:.3f} deg {fit}")
    if dt > tol_t:
        out.append(f"translation differs from depth+NOCS by {dt * 1e3:.3f} mm > {tol_t * 1e3:.3f} mm {fit}")
    if ds > tol_s:
        out.append(f"scale differs from depth+NOCS by {ds * 100:.3f} % > {tol_s * 100:.3f} % {fit}")
    if not depth_noise and resid > tol.max_residual_m:
        out.append(f"NOCS and depth are not related by one similarity: fit residual {resid * 1e3:.2f} mm "
                   f"> {tol.max_residual_m * 1e3:g} mm without depth noise")
    return out


def check_surface(nocs_px: np.ndarray, model: ModelRecord, tol: Tolerances, count: Count = _no_count) -> list[str]:
    """The instance's NOCS pixels must lie on the model's points (mean nearest-point distance
    below ``model.threshold``, see :func:`surface_threshold`); skipped below ``tol.min_surface_pixels``.

    Args:
        nocs_px: (n, 3) the NOCS of the instance's pixels with depth.
    """
    if len(nocs_px) < tol.min_surface_pixels:
        return []
    count("surface_checks")
    q = nocs_px.astype(np.float64)
    q = q[np.all(np.isfinite(q), axis=-1)]
    if not len(q):
        return []
    d, _ = model.tree.query(q, k=1)
    mean = float(d.mean())
    if mean > model.threshold:
        return [f"NOCS pixels lie off the model's surface points: mean nearest-point distance "
                f"{mean:.4f} > {model.threshold:.4f} (NOCS units)"]
    return []


def check_projection(inst: InstanceRecord, model: ModelRecord, depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray,
                     tol: Tolerances, count: Count = _no_count) -> list[str]:
    """Non-circular: the model's points moved by the stored pose and projected with K must land on
    the instance's mask (within ``tol.projection_dilate_px``) where nearer depth does not hide them.

    Skipped with fewer than ``tol.projection_min_points`` unoccluded points in the image.

    Args:
        depth_m: (H, W) metres. mask: (H, W) ids. K: (3, 3).
    """
    import torch

    from drpose.geometry import project

    H, W = mask.shape
    X = inst.s * model.points @ inst.R.T + inst.t
    X = X[X[:, 2] > 1e-3]
    m = 0
    if len(X):
        uv = project(torch.from_numpy(X), torch.from_numpy(np.asarray(K, np.float64))).numpy()
        u = np.rint(uv[:, 0]).astype(np.int64)
        v = np.rint(uv[:, 1]).astype(np.int64)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, z = u[inside], v[inside], X[inside, 2]
        d_px = depth_m[v, u]
        visible = ~((d_px > 0) & (z > d_px + tol.occlusion_margin_m))
        m = int(visible.sum())
    if m < tol.projection_min_points:
        count("projection_skipped")
        return []
    count("projection_checks")
    near = _dilate(mask == inst.index, tol.projection_dilate_px)
    frac = float(near[v[visible], u[visible]].mean())
    if frac < tol.projection_min_fraction:
        return [f"only {frac * 100:.1f} % of {m} unoccluded projected model points land on its mask "
                f"(need {tol.projection_min_fraction * 100:g} %): stored pose, model points, K and rendering disagree"]
    return []
