"""Tiny synthetic ``drpose-shards`` datasets built by exact ray casting (no renderer).

Objects are unions of analytic primitives (boxes, y-axis cylinders, spheres) defined in
the NOCS frame (tight bbox diagonal 1). For every pixel ray the nearest hit gives the
depth, the instance mask and the exact NOCS coordinate, so a fixture dataset satisfies
every consistency check of ``datagen.validate`` up to uint16-millimetre depth rounding
(the same rounding a real shard has). Complete model points are area-uniform samples of
the union's surface. The layout follows docs/shard-format.md exactly.

Helpers to corrupt a dataset on purpose (``edit_shard``, ``flip_byte``,
``refresh_checksums``) live here too.
"""
from __future__ import annotations

import json
import math
import shutil
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from drpose.data.format import FORMAT_NAME, FORMAT_VERSION, sha256_file

CATEGORIES = [
    {"id": 1, "name": "can", "symmetry": "y"},
    {"id": 2, "name": "camera", "symmetry": "none"},
    {"id": 3, "name": "mug", "symmetry": "none"},
]
HANDLE_MIN_PIXELS = 10


# ----------------------------------------------------------------------------- shapes
@dataclass(frozen=True)
class Prim:
    """A primitive in NOCS: kind 'box' (half = half extents (3,)), 'cyl' (axis y,
    half = (radius, half height, radius)) or 'sphere' (half = (r, r, r))."""

    kind: str
    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    tag: str = ""  # 'handle' marks a mug handle


@dataclass(frozen=True)
class Shape:
    key: str
    category: str  # category name, 'distractor' for category-0 shapes
    prims: tuple[Prim, ...]

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.min([np.subtract(p.centre, p.half) for p in self.prims], axis=0)
        hi = np.max([np.add(p.centre, p.half) for p in self.prims], axis=0)
        return lo, hi

    def size(self) -> np.ndarray:
        """NOCS size: extents of the origin-centred box, 2 max|x| per axis (SPD's
        convention; the tight extents for shapes whose bbox is centred at the origin)."""
        lo, hi = self.bbox()
        return 2.0 * np.maximum(np.abs(lo), np.abs(hi))


def can_shape(key: str, q: float) -> Shape:
    """Cylinder with half height / radius = q; diag^2 = 8 r^2 + 4 h^2 = 1."""
    r = 1.0 / math.sqrt(8.0 + 4.0 * q * q)
    return Shape(key, "can", (Prim("cyl", (0.0, 0.0, 0.0), (r, q * r, r)),))


def camera_shape(key: str, ext: tuple[float, float, float]) -> Shape:
    e = np.asarray(ext, np.float64) / np.linalg.norm(ext)
    return Shape(key, "camera", (Prim("box", (0.0, 0.0, 0.0), tuple(e / 2)),))


def mug_shape(key: str, q: float, p: float) -> Shape:
    """Body cylinder on the y axis (the origin) plus a box handle toward +x of width p r.

    bbox x in [-r, r + p r]; the origin-centred box has diag^2 = r^2 (4 (1 + p)^2 + 4 q^2 + 4) = 1.
    """
    r = 1.0 / math.sqrt(4.0 * (1.0 + p) ** 2 + 4.0 * q * q + 4.0)
    h = q * r
    body = Prim("cyl", (0.0, 0.0, 0.0), (r, h, r))
    # The handle starts 0.1 r inside the body so the union is one closed solid.
    x0, x1 = 0.9 * r, r + p * r
    handle = Prim("box", ((x0 + x1) / 2, 0.0, 0.0), ((x1 - x0) / 2, 0.6 * h, 0.2 * r), tag="handle")
    return Shape(key, "mug", (body, handle))


def sphere_shape(key: str) -> Shape:
    r = 1.0 / (2.0 * math.sqrt(3.0))
    return Shape(key, "distractor", (Prim("sphere", (0.0, 0.0, 0.0), (r, r, r)),))


def default_shapes() -> dict[str, Shape]:
    shapes = [
        can_shape("can_000", 1.2),
        can_shape("can_001", 0.8),
        camera_shape("camera_000", (1.0, 0.65, 0.45)),
        camera_shape("camera_001", (1.0, 0.8, 0.6)),
        mug_shape("mug_000", 1.0, 0.5),
        mug_shape("mug_001", 0.8, 0.6),
        sphere_shape("sphere_000"),
    ]
    return {s.key: s for s in shapes}


# ----------------------------------------------------------------------- ray casting
def _hit_prim(p: Prim, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Entry distance along rays o + lam d (o (3,), d (P,3)); inf where missed."""
    c = np.asarray(p.centre)
    oc = o - c
    inf = np.full(d.shape[0], np.inf)
    if p.kind == "box":
        h = np.asarray(p.half)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-h - oc) / d
            t2 = (h - oc) / d
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        ok = (tmax >= tmin) & (tmin > 0)
        return np.where(ok, tmin, inf)
    if p.kind == "sphere":
        r = p.half[0]
        a = (d * d).sum(1)
        b = 2 * d @ oc
        cc = oc @ oc - r * r
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore"):
            lam = (-b - np.sqrt(disc)) / (2 * a)
        return np.where((disc >= 0) & (lam > 0), lam, inf)
    if p.kind == "cyl":
        r, hh = p.half[0], p.half[1]
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        b = 2 * (oc[0] * d[:, 0] + oc[2] * d[:, 2])
        cc = oc[0] ** 2 + oc[2] ** 2 - r * r
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            side = (-b - np.sqrt(disc)) / (2 * a)
        y = oc[1] + side * d[:, 1]
        best = np.where((disc >= 0) & (side > 0) & (np.abs(y) <= hh), side, inf)
        for cap in (-hh, hh):
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = (cap - oc[1]) / d[:, 1]
            x = oc[0] + lam * d[:, 0]
            z = oc[2] + lam * d[:, 2]
            ok = (lam > 0) & (x * x + z * z <= r * r)
            best = np.where(ok & (lam < best), lam, best)
        return best
    raise ValueError(p.kind)


def ray_cast(shape: Shape, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Union entry distance (P,) and index of the primitive hit (P,) (-1 = miss)."""
    lams = np.stack([_hit_prim(p, o, d) for p in shape.prims], 0)
    idx = np.argmin(lams, 0)
    lam = lams[idx, np.arange(d.shape[0])]
    return lam, np.where(np.isfinite(lam), idx, -1)


def _inside(p: Prim, x: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Strictly inside primitive (points (P,3))."""
    q = x - np.asarray(p.centre)
    if p.kind == "box":
        return np.all(np.abs(q) < np.asarray(p.half) - eps, axis=1)
    if p.kind == "sphere":
        return (q * q).sum(1) < (p.half[0] - eps) ** 2
    r, hh = p.half[0], p.half[1]
    return (q[:, 0] ** 2 + q[:, 2] ** 2 < (r - eps) ** 2) & (np.abs(q[:, 1]) < hh - eps)


def _sample_prim(p: Prim, n: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """n area-uniform points on the primitive's surface, and its area."""
    c = np.asarray(p.centre)
    if p.kind == "box":
        h = np.asarray(p.half)
        areas = np.array([4 * h[1] * h[2], 4 * h[0] * h[2], 4 * h[0] * h[1]] * 2)
        face = rng.choice(6, size=n, p=areas / areas.sum())
        x = rng.uniform(-1, 1, size=(n, 3)) * h
        ax = face % 3
        x[np.arange(n), ax] = np.where(face < 3, -1.0, 1.0) * h[ax]
        return x + c, float(areas.sum())
    if p.kind == "sphere":
        r = p.half[0]
        v = rng.normal(size=(n, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True) * r + c, 4 * math.pi * r * r
    r, hh = p.half[0], p.half[1]
    a_side, a_cap = 2 * math.pi * r * 2 * hh, math.pi * r * r
    part = rng.choice(3, size=n, p=np.array([a_side, a_cap, a_cap]) / (a_side + 2 * a_cap))
    phi = rng.uniform(0, 2 * math.pi, n)
    rad = np.where(part == 0, r, r * np.sqrt(rng.uniform(0, 1, n)))
    y = np.where(part == 0, rng.uniform(-hh, hh, n), np.where(part == 1, -hh, hh))
    x = np.stack([rad * np.cos(phi), y, rad * np.sin(phi)], 1)
    return x + c, a_side + 2 * a_cap


def surface_points(shape: Shape, n: int, rng: np.random.Generator) -> np.ndarray:
    """n area-uniform points on the surface of the union (float32 (n,3)).

    Every primitive is sampled at the same density, points inside another primitive are
    dropped (they are not on the union's surface), and n are drawn from the rest.
    """
    areas = np.array([_sample_prim(p, 1, rng)[1] for p in shape.prims])
    factor = 2.0
    while True:
        pool = []
        for i, p in enumerate(shape.prims):
            x, _ = _sample_prim(p, int(math.ceil(factor * n * areas[i] / areas.sum())), rng)
            for j, other in enumerate(shape.prims):
                if j != i:
                    x = x[~_inside(other, x)]
            pool.append(x)
        pool = np.concatenate(pool, 0)
        if len(pool) >= n:
            return pool[rng.choice(len(pool), size=n, replace=False)].astype(np.float32)
        factor *= 2


# ---------------------------------------------------------------------- scene + frame
def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world (4,4), OpenCV axes (x right, y down, z forward), world +y up."""
    f = target - eye
    f = f / np.linalg.norm(f)
    right = np.cross(f, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, f], 1)
    T[:3, 3] = eye
    return T


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


@dataclass
class Frame:
    color: np.ndarray
    depth: np.ndarray  # uint16 mm
    mask: np.ndarray
    nocs: np.ndarray  # float32, exact
    camera_pose: np.ndarray
    instances: list[dict] = field(default_factory=list)


def render_frame(
    shapes: list[Shape],
    categories: list[int],
    poses_w: list[tuple[float, np.ndarray, np.ndarray]],
    T_wc: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    table_half: float = 0.5,
) -> Frame:
    """Ray cast one frame. poses_w: (s, R_world, t_world) per object."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    T_cw = np.linalg.inv(T_wc)
    # Table plane y = 0 (world); lam is the camera z because d_z = 1.
    C, dw = T_wc[:3, 3], d @ T_wc[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_t = -C[1] / dw[:, 1]
    pw = C + lam_t[:, None] * dw
    on_table = (lam_t > 0) & (np.abs(pw[:, 0]) <= table_half) & (np.abs(pw[:, 2]) <= table_half)
    lams = [np.where(on_table, lam_t, np.inf)]
    prim_idx, cam_poses, onoc, dnoc = [], [], [], []
    for shape, (s, Rw, tw) in zip(shapes, poses_w):
        R = T_cw[:3, :3] @ Rw
        t = T_cw[:3, :3] @ tw + T_cw[:3, 3]
        o_n = -R.T @ t / s
        d_n = d @ R / s  # rows R^T d / s
        lam, idx = ray_cast(shape, o_n, d_n)
        lams.append(lam)
        prim_idx.append(idx)
        cam_poses.append((s, R, t))
        onoc.append(o_n)
        dnoc.append(d_n)
    L = np.stack(lams, 0)
    near = np.argmin(L, 0)
    lam = L[near, np.arange(L.shape[1])]
    hit = np.isfinite(lam)
    depth_m = np.where(hit, lam, 0.0)
    owner = np.where(hit, near, 0)  # 0 = table/none, i+1 = object i
    nocs = np.zeros((d.shape[0], 3))
    for i in range(len(shapes)):
        sel = owner == i + 1
        nocs[sel] = onoc[i] + lam[sel, None] * dnoc[i][sel]
    # Keep only visible objects, numbered 1.. in order.
    mask = np.zeros(d.shape[0], np.uint8)
    instances = []
    for i, shape in enumerate(shapes):
        sel = owner == i + 1
        if not sel.any():
            continue
        k = len(instances) + 1
        mask[sel] = k
        s, R, t = cam_poses[i]
        handle_px = int(np.sum(sel & np.isin(prim_idx[i], [j for j, p in enumerate(shape.prims) if p.tag == "handle"])))
        instances.append(
            {
                "index": k,
                "category": categories[i],
                "model": shape.key,
                "s": float(s),
                "R": R,
                "t": t,
                "size": shape.size(),
                "handle_visible": bool(handle_px >= HANDLE_MIN_PIXELS) if shape.category == "mug" else True,
                "visible_pixels": int(sel.sum()),
            }
        )
    depth_mm = np.round(depth_m * 1000.0).astype(np.uint16)
    # Colour: sky, checkered table, objects tinted by NOCS (only cosmetic).
    col = np.empty((d.shape[0], 3))
    col[:] = (150, 180, 220)
    tab = (owner == 0) & hit
    checker = ((np.floor(pw[tab, 0] / 0.05) + np.floor(pw[tab, 2] / 0.05)) % 2) > 0
    col[tab] = np.where(checker[:, None], 170.0, 120.0)
    base = np.array([[220, 60, 60], [60, 200, 80], [70, 90, 230], [230, 200, 40], [200, 80, 220]], np.float64)
    for inst in instances:
        sel = mask == inst["index"]
        col[sel] = 0.55 * base[(inst["index"] - 1) % len(base)] + 0.45 * (nocs[sel] + 0.5) * 255.0
    return Frame(
        color=np.clip(np.round(col), 0, 255).astype(np.uint8).reshape(height, width, 3),
        depth=depth_mm.reshape(height, width),
        mask=mask.reshape(height, width),
        nocs=nocs.reshape(height, width, 3).astype(np.float32),
        camera_pose=T_wc,
        instances=instances,
    )


def sample_scene(rng: np.random.Generator, shapes: dict[str, Shape]):
    """Random camera + 2-3 objects (one of each category at most) + maybe a sphere."""
    cat_ids = {c["name"]: c["id"] for c in CATEGORIES}
    names = list(rng.permutation(["can", "camera", "mug"]))[: int(rng.integers(2, 4))]
    keys = [f"{n}_{int(rng.integers(0, 2)):03d}" for n in names]
    cats = [cat_ids[n] for n in names]
    if rng.random() < 0.5:
        keys.append("sphere_000")
        cats.append(0)
    n = len(keys)
    base = rng.uniform(0, 2 * math.pi)
    poses = []
    for i, key in enumerate(keys):
        shape = shapes[key]
        s = rng.uniform(0.11, 0.16)
        Rw = _rot_y(rng.uniform(-math.pi, math.pi)) @ _rot_x(math.radians(rng.uniform(-6, 6)))
        ang = base + 2 * math.pi * i / n
        rad = rng.uniform(0.11, 0.14) if n > 1 else 0.0
        lo, hi = shape.bbox()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        y0 = -np.min((s * corners @ Rw.T)[:, 1])
        poses.append((s, Rw, np.array([rad * math.cos(ang), y0, rad * math.sin(ang)])))
    az = rng.uniform(-math.pi, math.pi)
    el = math.radians(rng.uniform(35, 60))
    dist = rng.uniform(0.55, 0.7)
    target = np.array([rng.uniform(-0.02, 0.02), 0.03, rng.uniform(-0.02, 0.02)])
    eye = target + dist * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    return [shapes[k] for k in keys], cats, poses, look_at(eye, target)


# ------------------------------------------------------------------------ writing
@dataclass
class FixtureInfo:
    root: Path
    num_frames: int
    width: int
    height: int
    K: np.ndarray
    instances: list[dict]  # per instance: shard, frame (global), index, category, model, visible_pixels, handle_visible


def make_dataset(
    root: Path,
    *,
    num_frames: int = 4,
    frames_per_shard: int = 2,
    width: int = 160,
    height: int = 120,
    seed: int = 0,
    points_per_model: int = 2048,
    nocs_dtype=np.float16,
    split: str = "train",
    depth_noise: float = 0.0,
    dropout: float = 0.0,
    format_version: int = FORMAT_VERSION,
) -> FixtureInfo:
    """Write a complete fixture dataset into ``root`` (created) and describe it.

    format_version 1 writes the old layout: no fletcher32 checksums, a variable-length
    ``instances/model``; 2 (the current) checksums every dataset.

    depth_noise > 0 mimics the generator's sensor noise: Gaussian noise of std
    ``depth_noise`` (1 + 1.9 z^2 scaled, metres) on the stored depth and a fraction
    ``dropout`` of object pixels with depth removed; NOCS stays exact, visible_pixels
    counts pixels with mask and depth, and dataset.json says noise is enabled.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    f = 577.5 * width / 640.0
    K = np.array([[f, 0, (width - 1) / 2.0], [0, f, (height - 1) / 2.0], [0, 0, 1.0]])
    shapes = default_shapes()
    points = {k: surface_points(s, points_per_model, rng) for k, s in shapes.items()}
    shards, all_inst = [], []
    for si, first in enumerate(range(0, num_frames, frames_per_shard)):
        n = min(frames_per_shard, num_frames - first)
        frames = [render_frame(*sample_scene(rng, shapes), K=K, width=width, height=height) for _ in range(n)]
        if depth_noise > 0:
            for fr in frames:
                _add_noise(fr, rng, depth_noise, dropout)
        name = f"shard-{si:05d}.h5"
        _write_shard(root / name, frames, first, K, width, height, split, shapes, points, nocs_dtype, format_version)
        shards.append({"file": name, "first_frame": first, "frames": n, "sha256": sha256_file(root / name)})
        for fi, fr in enumerate(frames):
            for inst in fr.instances:
                all_inst.append(
                    {
                        "shard": name,
                        "frame": first + fi,
                        **{k: inst[k] for k in ("index", "category", "model", "visible_pixels", "handle_visible")},
                    }
                )
    meta = {
        "format": FORMAT_NAME,
        "format_version": format_version,
        "generator": "drpose-data test-fixture",
        "split": split,
        "seed": seed,
        "config": {"fixture": True, "noise": {"enabled": depth_noise > 0}},
        "categories": CATEGORIES,
        "intrinsics": K.tolist(),
        "image_size": [width, height],
        "num_frames": num_frames,
        "frames_per_shard": frames_per_shard,
        "shards": shards,
        "complete": True,
        "skipped_meshes": [],
        "models": {k: {"category": s.category, "source": "analytic", "split": split} for k, s in shapes.items()},
    }
    (root / "dataset.json").write_text(json.dumps(meta, indent=2))
    return FixtureInfo(root, num_frames, width, height, K, all_inst)


def _add_noise(fr: Frame, rng: np.random.Generator, sigma: float, dropout: float) -> None:
    z = fr.depth.astype(np.float64) / 1000.0
    valid = z > 0
    z[valid] += rng.normal(size=int(valid.sum())) * sigma * (1.0 + 1.9 * z[valid] ** 2)
    z[(fr.mask > 0) & (rng.uniform(size=z.shape) < dropout)] = 0.0
    fr.depth = np.round(np.clip(z, 0, None) * 1000.0).astype(np.uint16)
    for inst in fr.instances:
        inst["visible_pixels"] = int(np.sum((fr.mask == inst["index"]) & (fr.depth > 0)))


def _write_shard(path, frames, first, K, width, height, split, shapes, points, nocs_dtype, version) -> None:
    n = len(frames)
    chunk = lambda shape: (1,) + tuple(shape[1:])  # noqa: E731
    ck = {"fletcher32": version >= 2}
    with h5py.File(path, "w") as h:
        h.attrs.update(
            format_version=version, split=split, first_frame=first, num_frames=n, K=K,
            depth_unit=0.001, width=width, height=height,
        )  # fmt: skip
        for key, arr in (
            ("color", np.stack([f.color for f in frames])),
            ("depth", np.stack([f.depth for f in frames])),
            ("mask", np.stack([f.mask for f in frames])),
            ("nocs", np.stack([f.nocs for f in frames]).astype(nocs_dtype)),
        ):
            h.create_dataset(key, data=arr, chunks=chunk(arr.shape), compression="lzf", **ck)
        h.create_dataset("frame_index", data=np.arange(first, first + n, dtype=np.int64), **ck)
        h.create_dataset("camera_pose", data=np.stack([f.camera_pose for f in frames]).astype(np.float64), **ck)
        rows = [(fi, inst) for fi, fr in enumerate(frames) for inst in fr.instances]
        g = h.create_group("instances")
        g.create_dataset("frame", data=np.array([fi for fi, _ in rows], np.int32), **ck)
        g.create_dataset("index", data=np.array([i["index"] for _, i in rows], np.uint8), **ck)
        g.create_dataset("category", data=np.array([i["category"] for _, i in rows], np.int32), **ck)
        if version >= 2:  # fixed-length UTF-8: HDF5 cannot checksum variable-length strings
            raw = [i["model"].encode() for _, i in rows]
            w = max([len(b) for b in raw] + [1])
            ds = g.create_dataset("model", shape=(len(raw),), dtype=h5py.string_dtype("utf-8", w), **ck)
            if raw:
                ds.id.write(h5py.h5s.ALL, h5py.h5s.ALL, np.array(raw, f"S{w}"), mtype=ds.id.get_type())
        else:
            g.create_dataset("model", data=[i["model"] for _, i in rows], dtype=h5py.string_dtype())
        g.create_dataset("R", data=np.array([i["R"] for _, i in rows], np.float64).reshape(-1, 3, 3), **ck)
        g.create_dataset("t", data=np.array([i["t"] for _, i in rows], np.float64).reshape(-1, 3), **ck)
        g.create_dataset("s", data=np.array([i["s"] for _, i in rows], np.float64), **ck)
        g.create_dataset("size", data=np.array([i["size"] for _, i in rows], np.float64).reshape(-1, 3), **ck)
        g.create_dataset("handle_visible", data=np.array([i["handle_visible"] for _, i in rows], bool), **ck)
        g.create_dataset("visible_pixels", data=np.array([i["visible_pixels"] for _, i in rows], np.int32), **ck)
        m = h.create_group("models")
        for key in sorted({i["model"] for _, i in rows}):
            mg = m.create_group(key)
            mg.create_dataset("points", data=points[key], **ck)
            mg.attrs["category"] = shapes[key].category
            mg.attrs["source"] = "analytic"


# ----------------------------------------------------------------------- corruption
def refresh_checksums(root: Path) -> None:
    """Recompute every listed shard's sha256 in dataset.json (after a deliberate edit)."""
    meta = json.loads((root / "dataset.json").read_text())
    for sh in meta["shards"]:
        sh["sha256"] = sha256_file(root / sh["file"])
    (root / "dataset.json").write_text(json.dumps(meta, indent=2))


@contextmanager
def edit_shard(root: Path, name: str = "shard-00000.h5") -> Iterator[h5py.File]:
    """Open a shard read-write; checksums are refreshed afterwards so only the edit shows."""
    with h5py.File(Path(root) / name, "r+") as h:
        yield h
    refresh_checksums(Path(root))


def flip_byte(path: Path, offset: int | None = None) -> int:
    """XOR one byte (default: the middle of the file) with 0xFF; returns the offset."""
    data = bytearray(Path(path).read_bytes())
    offset = len(data) // 2 if offset is None else offset
    data[offset] ^= 0xFF
    Path(path).write_bytes(bytes(data))
    return offset


def flip_chunk(path: Path, key: str, chunk: int = 0, nbytes: int = 48) -> int:
    """XOR ``nbytes`` bytes in the middle of chunk ``chunk`` of dataset ``key`` (its stored,
    compressed data, not the file's metadata) with 0xFF; returns the first offset flipped."""
    with h5py.File(path, "r") as h:
        info = h[key].id.get_chunk_info(chunk)
    nbytes = min(nbytes, info.size)
    start = info.byte_offset + (info.size - nbytes) // 2
    data = bytearray(Path(path).read_bytes())
    for i in range(start, start + nbytes):
        data[i] ^= 0xFF
    Path(path).write_bytes(bytes(data))
    return start


def copy_dataset(info: FixtureInfo, dest: Path) -> Path:
    """A fresh copy of a fixture dataset at ``dest`` (for a test to damage); returns ``dest``."""
    shutil.copytree(info.root, dest)
    return Path(dest)
