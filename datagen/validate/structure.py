"""Layer 2 of ``drpose-data validate``: the structure of each shard (docs/shard-format.md).

The attributes of ``drpose.data.format.SHARD_ATTRS`` agree with dataset.json; every dataset
of the format's schema is there with its shape and dtype, from format version 2 each with
fletcher32 chunk checksums; then the small tables' values: ``frame_index``, ``camera_pose``
(rigid), the referenced models (P >= MIN_MODEL_POINTS finite points in [-0.5, 0.5]^3, their
category) and every row of the instance table (ids in range and unique, R a rotation, s > 0,
t in front of the camera, unit-diagonal ``size`` holding the model, ``handle_visible``).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from drpose.data.format import (
    CHECKSUM_VERSION, DEPTH_UNIT, MANIFEST, MIN_MODEL_POINTS, MODEL_ATTRS, MODEL_POINTS, SHARD_ATTRS,
    dataset_problems,
)

from .content import InstanceRecord, ModelRecord, Tolerances, surface_threshold
from .report import ValidationReport

__all__ = ["check_structure"]


def check_structure(h, name: str, entry: dict, meta: dict, rep: ValidationReport, tol: Tolerances):
    """Attributes, datasets and instance tables of one open shard (``h``, listed as ``entry``).

    Returns (instances by frame index, models by key, K, depth_unit) if the content checks
    can run, else None (the reasons are already in ``rep``).
    """
    K, unit = _check_attrs(h, name, entry, meta, rep)
    _check_checksums(h, name, meta, rep)
    if K is None or unit is None or not unit > 0:
        return None

    fails_before = rep.failures_total
    W, H = meta["image_size"]
    N = entry["frames"]
    sizes = {"N": N, "H": H, "W": W}
    for why in dataset_problems(h, sizes):
        rep.fail(f"{name}: {why}")
    if rep.failures_total > fails_before:
        return None  # shapes are wrong: value checks would only repeat the same news

    _check_frames(h, name, entry, rep)
    g = h["instances"]
    M = sizes["M"]
    model = list(g["model"].asstr()[()]) if M else []
    rep.count("table_rows", M)
    models = _check_models(h, name, sorted(set(model)), meta, rep, tol)
    return _check_rows(g, name, model, models, N, meta, rep, tol), models, K, unit


def _check_attrs(h, name: str, entry: dict, meta: dict, rep: ValidationReport):
    """Every attribute of SHARD_ATTRS against its dataset.json fact; returns (K, depth_unit), None where unusable."""
    W, H = meta["image_size"]
    expected = {
        "format_version": meta["format_version"], "split": meta["split"], "first_frame": entry["first_frame"],
        "num_frames": entry["frames"], "width": W, "height": H, "depth_unit": DEPTH_UNIT, "K": meta["intrinsics"],
    }  # fmt: skip
    attrs = dict(h.attrs)
    K = None
    for key in SHARD_ATTRS:
        if key not in attrs:
            rep.fail(f"{name}: missing attribute '{key}'")
        elif key == "K":
            K = _intrinsics(attrs["K"], expected["K"], name, rep)
        elif not _attr_equal(attrs[key], expected[key]):
            got = attrs[key]
            shown = got.tolist() if isinstance(got, np.generic | np.ndarray) else got
            rep.fail(f"{name}: attribute {key} = {shown!r}, expected {expected[key]!r} (from {MANIFEST})")
    try:
        unit = float(attrs["depth_unit"])
    except (KeyError, TypeError, ValueError):
        unit = None  # reported above
    return K, unit


def _intrinsics(value, listed, name: str, rep: ValidationReport) -> Optional[np.ndarray]:
    """Attribute K as (3, 3) float64 if it equals dataset.json's intrinsics ``listed``, else None (reported)."""
    try:
        K = np.asarray(value, np.float64)
        if K.shape != (3, 3) or not np.allclose(K, np.asarray(listed, np.float64), rtol=1e-9, atol=1e-9):
            rep.fail(f"{name}: attribute K = {K.tolist()} differs from {MANIFEST} intrinsics")
            return None
    except (TypeError, ValueError):
        rep.fail(f"{name}: attribute K is not a 3x3 numeric array")
        return None
    return K


def _attr_equal(got, want) -> bool:
    if isinstance(got, bytes):
        got = got.decode(errors="replace")
    if isinstance(want, str):
        return isinstance(got, str) and got == want
    try:
        return np.ndim(got) == 0 and bool(np.isclose(float(got), float(want), rtol=1e-9, atol=0))
    except (TypeError, ValueError):
        return False


def _check_checksums(h, name: str, meta: dict, rep: ValidationReport) -> None:
    """From format version 2 every dataset carries fletcher32 chunk checksums."""
    import h5py

    version = meta["format_version"]
    if not (isinstance(version, int) and version >= CHECKSUM_VERSION):
        return
    unchecked: list[str] = []

    def no_checksum(key, obj) -> None:  # visititems stops at the first non-None return
        if isinstance(obj, h5py.Dataset) and not obj.fletcher32:
            unchecked.append(key)

    h.visititems(no_checksum)
    if unchecked:
        rep.fail(f"{name}: format_version {version} needs fletcher32 chunk checksums on every "
                 f"dataset; {len(unchecked)} have none, e.g. '{unchecked[0]}'")


def _rigid_problems(R: np.ndarray, tol: float) -> np.ndarray:
    """(M,) bool: rotation (M,3,3) not orthonormal with det +1."""
    eye = np.eye(3)
    err = np.abs(np.einsum("mji,mjk->mik", R, R) - eye).max(axis=(1, 2)) if len(R) else np.zeros(0)
    det = np.linalg.det(R) if len(R) else np.zeros(0)
    return ~(np.isfinite(err) & (err < tol) & (det > 0))


def _check_frames(h, name: str, entry: dict, rep: ValidationReport) -> None:
    """``frame_index`` counts up from ``first_frame``; each ``camera_pose`` is rigid."""
    first, N = entry["first_frame"], entry["frames"]
    if not np.array_equal(h["frame_index"][()], np.arange(first, first + N)):
        rep.fail(f"{name}: frame_index is not {first}..{first + N - 1}")
    cp = h["camera_pose"][()]
    bad = _rigid_problems(cp[:, :3, :3], 1e-6) | ~np.all(np.isclose(cp[:, 3], [0, 0, 0, 1]), axis=1)
    for i in np.nonzero(bad)[0]:
        rep.fail(f"{name} frame {i}: camera_pose is not a rigid camera-to-world transform")


def _check_models(h, name: str, keys: list[str], meta: dict, rep: ValidationReport,
                  tol: Tolerances) -> dict[str, ModelRecord]:
    """The models the instance table references: present and well-formed; returns the usable ones."""
    from scipy.spatial import cKDTree

    models: dict[str, ModelRecord] = {}
    want = f"({', '.join(map(str, MODEL_POINTS.dims))}) {' or '.join(MODEL_POINTS.accept)}"
    for key in keys:
        where = f"{name}: {MODEL_POINTS.key.format(key=key)}"
        group = h.get(f"models/{key}")
        if group is None or "points" not in group:
            rep.fail(f"{where}: missing (referenced by instances)")
            continue
        ds = group["points"]
        shape_ok = ds.ndim == len(MODEL_POINTS.dims) and ds.shape[1] == MODEL_POINTS.dims[1]
        if not (shape_ok and MODEL_POINTS.accepts(ds.dtype)):
            rep.fail(f"{where} has shape {ds.shape} dtype {ds.dtype}, expected {want}")
            continue
        pts = ds[()].astype(np.float64)
        if len(pts) < MIN_MODEL_POINTS:
            rep.fail(f"{where} has {len(pts)} points, need >= {MIN_MODEL_POINTS}")
            continue
        if not np.all(np.isfinite(pts)):
            rep.fail(f"{where} contains NaN/inf")
            continue
        if np.abs(pts).max() > 0.5 + tol.nocs_slack:
            rep.fail(f"{where} leave [-0.5, 0.5]^3 (max |x| {np.abs(pts).max():.4f})")
        a = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in group.attrs.items()}
        for req in MODEL_ATTRS:
            if req not in a:
                rep.fail(f"{name}: models/{key}: missing attribute '{req}'")
        if key not in meta["models"]:
            rep.fail(f"{name}: models/{key}: not listed in {MANIFEST} models")
        thr = surface_threshold(pts, tol.surface_factor, tol.surface_floor)
        models[key] = ModelRecord(pts, str(a.get("category", "")), cKDTree(pts), thr)
    return models


def _check_rows(g, name: str, model: list[str], models: dict[str, ModelRecord], N: int, meta: dict,
                rep: ValidationReport, tol: Tolerances) -> dict[int, list[InstanceRecord]]:
    """Every row of the instance table ``g``; returns the rows by frame (those with a frame in 0..N-1)."""
    frame = g["frame"][()].astype(np.int64)
    index = g["index"][()].astype(np.int64)
    cat = g["category"][()].astype(np.int64)
    R, t, s, size = g["R"][()], g["t"][()], g["s"][()], g["size"][()]
    handle = g["handle_visible"][()]
    vis = g["visible_pixels"][()].astype(np.int64)
    cats = [c["name"] for c in meta["categories"]]
    seen: set[tuple[int, int]] = set()
    bad_R = _rigid_problems(R, tol.rotation_orthonormal_tol)
    by_frame: dict[int, list[InstanceRecord]] = {}
    for j in range(len(model)):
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
    return by_frame
