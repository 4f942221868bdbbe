"""Seeded procedural meshes of the six NOCS categories, in the canonical NOCS frame.

``procedural_mesh(category, seed)`` draws shape parameters from
``np.random.default_rng(seed)`` and builds one watertight, outward-wound triangle mesh:

* bottle, can: solids of revolution about +y.
* bowl, mug: thick-walled solids of revolution (outer wall, rim, inner wall), so the open
  cavity is part of one closed surface. The mug handle is a swept elliptical tube whose two
  ends are stitched into holes cut in the outer wall: body + handle is ONE closed manifold.
* camera: a union of boxes (body, grip or control end, viewfinder hump or finder housing, top
  controls, back screen) built on a shared grid, with a revolved lens stitched into a hole in the
  front face: one closed manifold, with no 180-degree symmetry about the lens or the up axis.
* laptop: the side profile (base + hinged lid, rounded corners) extruded along z: one manifold.

Canonical NOCS frame (docs/datagen.md): right-handed, +y up, tight bbox diagonal 1. bottle/bowl/can/mug have
their symmetry (body) axis on y (x = z = 0) and the bbox centred in y; the mug handle points to
+x. camera/laptop are centred on their bbox; the camera lens points to +x, the laptop hinge runs
along z at the -x side with the keyboard toward +x.

All builders are small pure functions over numpy arrays; trimesh is only the container.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import trimesh

from .config import NOCS_CATEGORIES

__all__ = [
    "NOCS_CATEGORIES",
    "procedural_mesh",
    "revolve_profile",
    "extrude_polygon",
    "triangulate_polygon",
    "box_union",
    "sweep_tube",
    "zip_annulus",
    "normalize_nocs",
]

Mesh = tuple[np.ndarray, np.ndarray]  # vertices (V,3) float64, faces (F,3) int64


# ----------------------------------------------------------------------------- primitives


def _angles(segments: int) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin of 2*pi*j/segments, (S,) each, exact at the quarter turns when S % 4 == 0."""
    t = 2 * np.pi * np.arange(segments) / segments
    c, s = np.cos(t), np.sin(t)
    if segments % 4 == 0:  # exact axis points keep revolved bboxes centred to the last bit
        q = segments // 4
        c[[0, q, 2 * q, 3 * q]] = (1.0, 0.0, -1.0, 0.0)
        s[[0, q, 2 * q, 3 * q]] = (0.0, 1.0, 0.0, -1.0)
    return c, s


def _revolve_grid(profile: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Revolve a (r, y) polyline about +y; points with r == 0 become single pole vertices.

    profile (K,2) ordered counter-clockwise around the solid's (r, y) cross-section (solid on
    the left), so faces wind outward. Vertex (k, j) = (r_k cos t_j, y_k, r_k sin t_j).
    Returns vertices (V,3), faces (F,3), ring (K,S) vertex ids and quad (F,2) = (k, j) of the
    profile segment / angular step each face came from. Open where end points have r > 0.
    """
    c, s = _angles(segments)
    verts, ring = [], np.empty((len(profile), segments), dtype=np.int64)
    n = 0
    for k, (r, y) in enumerate(profile):
        if r == 0.0:
            verts.append(np.array([[0.0, y, 0.0]]))
            ring[k] = n
            n += 1
        else:
            verts.append(np.stack([r * c, np.full(segments, y), r * s], axis=1))
            ring[k] = n + np.arange(segments)
            n += segments
    a, b = ring[:-1], ring[1:]
    a1, b1 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
    t1 = np.stack([a, b, a1], axis=-1)  # (K-1,S,3)
    t2 = np.stack([b, b1, a1], axis=-1)
    kk, jj = np.meshgrid(np.arange(len(profile) - 1), np.arange(segments), indexing="ij")
    kj = np.stack([kk, jj], axis=-1)
    faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
    quad = np.concatenate([kj.reshape(-1, 2), kj.reshape(-1, 2)])
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return np.concatenate(verts), faces[ok], ring, quad[ok]


def revolve_profile(profile: np.ndarray, segments: int = 64) -> Mesh:
    """Closed solid of revolution about +y.

    profile (K,2) of (r, y), K >= 3, from a point on the axis (r = 0) to another one, every other
    point r > 0, ordered counter-clockwise around the solid's cross-section (e.g. bottom centre
    -> outer wall -> top centre). Returns vertices (V,3) and outward faces (F,3).
    """
    p = np.asarray(profile, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError(f"profile must be (K>=3, 2) (r, y), got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("profile has non-finite values")
    if segments < 3:
        raise ValueError(f"segments must be >= 3, got {segments}")
    if p[0, 0] != 0 or p[-1, 0] != 0 or np.any(p[1:-1, 0] <= 0):
        raise ValueError("profile must start and end on the axis (r = 0) with r > 0 in between")
    v, f, _, _ = _revolve_grid(p, segments)
    return v, f


def triangulate_polygon(poly: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon (P,2) -> (P-2,3) counter-clockwise triangles."""
    p = np.asarray(poly, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError(f"polygon must be (P>=3, 2), got shape {p.shape}")
    if _edges_cross(p):
        raise ValueError("polygon is not simple (its edges cross)")
    idx = list(range(len(p)))
    if _signed_area(p) < 0:
        idx.reverse()
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    while len(idx) > 3:
        for i in range(len(idx)):
            a, b, c = idx[i - 1], idx[i], idx[(i + 1) % len(idx)]
            if cross(p[a], p[b], p[c]) <= 1e-14:
                continue  # reflex or flat corner: not an ear
            inside = False
            for q in idx:
                if q in (a, b, c):
                    continue
                if cross(p[a], p[b], p[q]) >= 0 and cross(p[b], p[c], p[q]) >= 0 and cross(p[c], p[a], p[q]) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((a, b, c))
                idx.pop(i)
                break
        else:
            raise ValueError("polygon is not simple (no ear found)")
    tris.append(tuple(idx))
    return np.asarray(tris, dtype=np.int64)


def _edges_cross(p: np.ndarray) -> bool:
    """Whether two non-adjacent edges of the closed polygon (P,2) properly intersect."""
    a, b = p, np.roll(p, -1, axis=0)

    def orient(o, x, y):  # (P,P) signs of cross((x - o), (y - o)) for edge pairs
        u, w = x - o, y - o
        return np.sign(u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0])

    A, B, C, D = a[:, None], b[:, None], a[None], b[None]
    hit = (orient(A, B, C) * orient(A, B, D) < 0) & (orient(C, D, A) * orient(C, D, B) < 0)
    n = len(p)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    adjacent = (i == j) | ((i + 1) % n == j) | ((j + 1) % n == i)
    return bool(np.any(hit & ~adjacent))


def _signed_area(p: np.ndarray) -> float:
    """Shoelace area of a closed polygon (P,2); > 0 for counter-clockwise."""
    return 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def extrude_polygon(poly: np.ndarray, z0: float, z1: float, slices: int = 1) -> Mesh:
    """Prism of a simple polygon (P,2) in the x-y plane from z0 to z1 (> z0).

    The side walls are cut into ``slices`` bands along z (smaller faces for rendering).
    Returns vertices ((slices+1)*P,3) and outward faces (2*P*slices + 2*(P-2),3).
    """
    p = np.asarray(poly, dtype=np.float64)
    if not z1 > z0:
        raise ValueError(f"need z1 > z0, got {z0}, {z1}")
    if _signed_area(p) < 0:
        p = p[::-1]
    n = len(p)
    zs = np.linspace(z0, z1, slices + 1)
    v = np.concatenate([np.column_stack([p, np.full(n, z)]) for z in zs])
    i = np.arange(n)
    i1 = np.roll(i, -1)
    faces = []
    for k in range(slices):
        a, b = k * n + i, k * n + i1
        c, d = (k + 1) * n + i1, (k + 1) * n + i
        faces += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    cap = triangulate_polygon(p)  # counter-clockwise in x-y: normal +z
    faces += [cap + slices * n, cap[:, ::-1]]
    return v, np.concatenate(faces)


def box_union(
    boxes: np.ndarray, lines: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of a union of axis-aligned boxes, on the grid of their faces.

    boxes (B,2,3): [min corner, max corner]. ``lines``: optional extra grid planes (x, y, z
    coordinates) to cut the faces finer. The boxes must overlap or touch face to face (no
    edge-only contacts). Returns vertices (V,3) and outward quads (Q,4) (counter-clockwise seen
    from outside), every quad edge shared by exactly two quads.
    """
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 3 or b.shape[1:] != (2, 3) or np.any(b[:, 1] <= b[:, 0]):
        raise ValueError("boxes must be (B,2,3) with max > min on every axis")
    g = []
    for ax in range(3):
        pts = [b[:, :, ax].ravel()] + ([np.asarray(lines[ax], dtype=np.float64)] if lines is not None else [])
        g.append(np.unique(np.concatenate(pts)))
    cen = [0.5 * (x[1:] + x[:-1]) for x in g]
    cx, cy, cz = np.meshgrid(*cen, indexing="ij")
    occ = np.zeros(cx.shape, dtype=bool)
    for lo, hi in b:
        occ |= (cx > lo[0]) & (cx < hi[0]) & (cy > lo[1]) & (cy < hi[1]) & (cz > lo[2]) & (cz < hi[2])
    occ = np.pad(occ, 1)  # occ[i+1] is cell i; padding = outside
    nx, ny, nz = (len(x) for x in g)

    def vid(i, j, k):
        return (i * ny + j) * nz + k

    quads = []
    # faces normal to x at plane i: between padded cells i and i+1 along x
    d = occ[1:, 1:-1, 1:-1].astype(int) - occ[:-1, 1:-1, 1:-1].astype(int)  # (nx, ny-1, nz-1)
    for i, j, k in zip(*np.nonzero(d)):
        q = [vid(i, j, k), vid(i, j + 1, k), vid(i, j + 1, k + 1), vid(i, j, k + 1)]  # ccw seen from +x
        quads.append(q if d[i, j, k] < 0 else q[::-1])  # d < 0: solid on the low side, normal +x
    d = occ[1:-1, 1:, 1:-1].astype(int) - occ[1:-1, :-1, 1:-1].astype(int)
    for i, j, k in zip(*np.nonzero(d)):
        q = [vid(i, j, k), vid(i, j, k + 1), vid(i + 1, j, k + 1), vid(i + 1, j, k)]  # ccw seen from +y
        quads.append(q if d[i, j, k] < 0 else q[::-1])
    d = occ[1:-1, 1:-1, 1:].astype(int) - occ[1:-1, 1:-1, :-1].astype(int)
    for i, j, k in zip(*np.nonzero(d)):
        q = [vid(i, j, k), vid(i + 1, j, k), vid(i + 1, j + 1, k), vid(i, j + 1, k)]  # ccw seen from +z
        quads.append(q if d[i, j, k] < 0 else q[::-1])
    gx, gy, gz = np.meshgrid(*g, indexing="ij")
    v = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    return v, np.asarray(quads, dtype=np.int64).reshape(-1, 4)


def sweep_tube(
    points: np.ndarray, normals: np.ndarray, binormals: np.ndarray, radii: tuple[float, float], segments: int = 16
) -> Mesh:
    """Open elliptical tube along a path (a torus section when the path is a circular arc).

    points, normals, binormals (P,3): path samples and an orthonormal cross-section frame
    (normal x binormal = tangent direction). radii (a, b): semi-axes along normal / binormal.
    Ring i, vertex j = points[i] + a cos(t_j) normals[i] + b sin(t_j) binormals[i].
    Returns vertices (P*segments,3) and outward side faces (2*(P-1)*segments,3); ends open.
    """
    p, n, bn = (np.asarray(x, dtype=np.float64) for x in (points, normals, binormals))
    c, s = _angles(segments)
    v = p[:, None] + radii[0] * c[None, :, None] * n[:, None] + radii[1] * s[None, :, None] * bn[:, None]
    ring = np.arange(len(p) * segments).reshape(len(p), segments)
    a, b = ring[:-1], ring[1:]
    a1, b1 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
    f = np.concatenate([np.stack([a, a1, b], -1).reshape(-1, 3), np.stack([a1, b1, b], -1).reshape(-1, 3)])
    return v.reshape(-1, 3), f


def zip_annulus(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """Triangulate the ring between two closed 2-D loops, inner inside outer.

    outer (M,2), inner (N,2): loop vertices in either orientation. Each inner edge is fanned to
    the outer vertex nearest in angle around the inner loop's centroid, so it needs an outer loop
    that is star-shaped around, and well clear of, the inner one (e.g. a rectangle >= 1.3x
    a centred circle). Returns (M+N,3) counter-clockwise triangles indexing [outer; inner].
    """
    o, q = np.asarray(outer, dtype=np.float64), np.asarray(inner, dtype=np.float64)
    m, n = len(o), len(q)
    oi = np.arange(m) if _signed_area(o) > 0 else np.arange(m)[::-1]
    ii = np.arange(n) if _signed_area(q) > 0 else np.arange(n)[::-1]
    c = q.mean(axis=0)
    ao = np.arctan2(*(o[oi] - c).T[::-1])
    mid = 0.5 * (q[ii] + q[np.roll(ii, -1)]) - c
    am = np.arctan2(mid[:, 1], mid[:, 0])
    near = np.argmin(np.abs(np.angle(np.exp(1j * (am[:, None] - ao[None, :])))), axis=1)  # (N,) into oi
    steps = (np.roll(near, -1) - near) % m
    if steps.sum() != m:
        raise ValueError("zip_annulus: outer loop is not star-shaped around the inner one")
    tris = []
    for j in range(n):
        cj, cj1 = m + ii[j], m + ii[(j + 1) % n]
        tris.append((cj1, cj, oi[near[j]]))
        k = near[j]
        for _ in range(steps[j]):  # outer vertices passed while moving to the next inner edge
            tris.append((cj1, oi[k], oi[(k + 1) % m]))
            k = (k + 1) % m
    return np.asarray(tris, dtype=np.int64)


def _orient_to(v: np.ndarray, f: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Faces (F,3) flipped as a whole if their summed normal points against ``direction`` (3,)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return f if np.cross(b - a, c - a).sum(0) @ direction > 0 else f[:, ::-1]


def _compact(v: np.ndarray, f: np.ndarray) -> Mesh:
    """Drop unreferenced vertices, renumber faces."""
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def normalize_nocs(v: np.ndarray, axis_symmetric: bool) -> np.ndarray:
    """Canonical placement and scale, (V,3) -> (V,3).

    axis_symmetric: keep x = z = 0 on the body axis (y) and centre only y on the bbox;
    else centre the bbox. Then scale so the origin-centred box (extents 2 max|v|) has
    diagonal 1: the tight bbox diagonal for centred shapes, and SPD's rule for mugs, whose
    origin lies on the body axis (so file and procedural mugs agree, and NOCS ``size`` =
    2 max|v| is the box the evaluation uses).
    """
    lo, hi = v.min(0), v.max(0)
    shift = 0.5 * (lo + hi)
    if axis_symmetric:
        shift[[0, 2]] = 0.0
    out = v - shift
    return out / np.linalg.norm(2.0 * np.abs(out).max(0))


def _arc(center, radius: float, a0: float, a1: float, n: int) -> np.ndarray:
    """n points on a circular arc from angle a0 to a1 (radians), (n,2)."""
    t = np.linspace(a0, a1, n)
    return np.asarray(center) + radius * np.stack([np.cos(t), np.sin(t)], 1)


# ----------------------------------------------------------------------------- categories


def _bottle(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """Solid bottle, height 1 before normalisation: punt, bevel, body, shoulder, neck, lip."""
    R = rng.uniform(0.13, 0.21)  # body radius
    taper = rng.uniform(0.92, 1.0)  # bottom radius / body radius
    bevel = rng.uniform(0.05, 0.15) * R
    punt = rng.uniform(0.0, 0.025)
    shoulder = rng.uniform(0.08, 0.26)  # height of the shoulder blend
    shoulder_exp = rng.uniform(0.6, 1.6)  # < 1: round shoulder, > 1: long taper
    neck_r = max(rng.uniform(0.22, 0.5) * R, 0.03)
    neck_len = rng.uniform(0.06, 0.26)
    lip_h = rng.uniform(0.02, 0.05)
    lip_r = neck_r * rng.uniform(1.05, 1.25)
    body_h = 1.0 - shoulder - neck_len - lip_h
    if body_h < 0.35:  # keep a real body: shrink shoulder and neck together
        k = (1.0 - 0.35 - lip_h) / (shoulder + neck_len)
        shoulder, neck_len, body_h = shoulder * k, neck_len * k, 0.35
    rb = R * taper
    pts = [(0.0, punt), (0.6 * rb, 0.0)]
    pts += [tuple(x) for x in _arc((rb - bevel, bevel), bevel, -np.pi / 2, 0.0, 5)]
    pts += [(R, body_h)]
    t = np.linspace(0, 1, 12)[1:] ** shoulder_exp
    # cosine blend from the body radius down to the neck; t ** exp moves where it bends
    sr = neck_r + (R - neck_r) * 0.5 * (1 + np.cos(np.pi * t))
    pts += list(zip(sr, body_h + shoulder * np.linspace(0, 1, 12)[1:]))
    yn = body_h + shoulder + neck_len
    pts += [(neck_r, yn), (lip_r, yn + 0.3 * lip_h), (lip_r, 1.0 - 0.2 * lip_h), (lip_r - 0.2 * lip_h, 1.0), (0.0, 1.0)]
    params = dict(body_radius=R, bottom_taper=taper, bevel=bevel, punt=punt, body_height=body_h,
                  shoulder=shoulder, shoulder_exp=shoulder_exp, neck_radius=neck_r, neck_length=neck_len,
                  lip_height=lip_h, lip_radius=lip_r)
    return revolve_profile(np.asarray(pts), 48), params


def _offset(curve: np.ndarray, d: float) -> np.ndarray:
    """Offset a polyline (K,2) by d along its left normal (per-vertex averaged)."""
    t = np.gradient(curve, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return curve + d * np.stack([-t[:, 1], t[:, 0]], 1)


def _bowl(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """Thick-walled bowl, rim radius 1: elliptic wall, rounded lip, optional foot ring."""
    H = rng.uniform(0.42, 0.85)  # wall height above the outer bottom
    flat = rng.uniform(0.15, 0.45)  # flat bottom radius
    flare = np.radians(rng.uniform(60.0, 88.0))  # 90: vertical at the rim
    w = rng.uniform(0.025, 0.06)  # wall thickness
    has_foot = bool(rng.uniform() < 0.7)
    foot_r = rng.uniform(0.35, 0.6)
    foot_w = rng.uniform(0.04, 0.1)
    foot_h = rng.uniform(0.03, 0.08) if has_foot else 0.0
    phi = np.linspace(0, flare, 16)
    wall = np.stack([flat + (1 - flat) * np.sin(phi) / np.sin(flare),
                     H - H * (np.cos(phi) - np.cos(flare)) / (1 - np.cos(flare))], 1)
    shell = np.concatenate([[[0.0, 0.0]], wall])  # outer surface of the shell, r increasing
    inner = _offset(shell, w)
    inner[0, 0] = 0.0  # the flat bottom makes this 0 up to rounding; the pole must be exact
    tang = wall[-1] - wall[-2]
    tang /= np.linalg.norm(tang)
    nl = np.array([-tang[1], tang[0]])
    lipc = wall[-1] + 0.5 * w * nl
    psi = np.linspace(0, np.pi, 7)[1:-1]
    lip = lipc + 0.5 * w * (np.cos(psi)[:, None] * -nl + np.sin(psi)[:, None] * tang)
    if has_foot:
        y_at = float(np.interp(foot_r, shell[:, 0], shell[:, 1]))
        outer = [(0.0, 0.0), (foot_r - foot_w, 0.0), (foot_r - foot_w + 0.01, -foot_h),
                 (foot_r - 0.01, -foot_h), (foot_r, y_at)]
        outer += [tuple(p) for p in shell if p[0] > foot_r + 1e-3]
    else:
        outer = [tuple(p) for p in shell]
    prof = np.concatenate([np.asarray(outer), lip, inner[::-1]])
    params = dict(height=H, flat_radius=flat, flare_deg=float(np.degrees(flare)), wall=w, foot=has_foot,
                  foot_radius=foot_r if has_foot else 0.0, foot_width=foot_w if has_foot else 0.0, foot_height=foot_h)
    return revolve_profile(prof, 64), params


def _can(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """Solid can, radius 1: domed bottom with a bevel ring, body, top bevel ring, rim, recessed lid."""
    H = rng.uniform(2.5, 4.2)
    bot_r = rng.uniform(0.78, 0.92)  # bottom bevel ring: radius at the base
    bot_h = rng.uniform(0.06, 0.3)
    top_r = rng.uniform(0.8, 0.95)  # top bevel ring (neck): rim radius
    top_h = rng.uniform(0.08, 0.35)
    rim_h = rng.uniform(0.03, 0.06)
    rim_w = rng.uniform(0.04, 0.08)
    lid = rng.uniform(0.07, 0.14)  # lid recess below the rim top
    dome = rng.uniform(0.04, 0.15)
    foot_w = rng.uniform(0.04, 0.1)
    s = np.linspace(0, 1, 6)[1:]
    pts = [(0.0, dome)] + list(zip((bot_r - foot_w) * s, dome * (1 - s ** 2)))
    pts += [(bot_r, 0.0), (1.0, bot_h), (1.0, H - top_h), (top_r, H - rim_h), (top_r, H - 0.4 * rim_h),
            (top_r - 0.25 * rim_w, H), (top_r - 0.75 * rim_w, H), (top_r - rim_w, H - 0.5 * rim_h),
            (top_r - rim_w - 0.01, H - lid), (0.0, H - lid)]
    params = dict(height=H, bottom_ring_radius=bot_r, bottom_ring_height=bot_h, top_ring_radius=top_r,
                  top_ring_height=top_h, rim_height=rim_h, rim_width=rim_w, lid_depth=lid, dome=dome, foot_width=foot_w)
    return revolve_profile(np.asarray(pts), 64), params


def _mug(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """Thick-walled mug, rim radius 1, handle toward +x stitched into the outer wall."""
    S = 48
    H = rng.uniform(1.6, 2.9)
    taper = rng.uniform(0.78, 1.0)  # bottom radius / rim radius
    w = rng.uniform(0.05, 0.12)
    wb = rng.uniform(0.06, 0.16)  # bottom thickness
    bev = rng.uniform(0.03, 0.1)
    square = bool(rng.uniform() < 0.5)  # handle: half-ellipse (torus section) or rounded square loop
    span = rng.uniform(0.5, 0.8)  # attach-point distance / wall height
    centre = rng.uniform(0.45, 0.55)
    tr = rng.uniform(0.07, 0.13)  # tube half thickness, radial (in the handle plane)
    tz = tr * rng.uniform(1.0, 1.6)  # tube half width along z
    stub = rng.uniform(0.05, 0.18)
    reach = rng.uniform(0.65, 1.1)  # handle's outermost point beyond the rim radius
    corner = rng.uniform(0.3, 0.7)

    rb = taper
    y_wall0, y_wall1 = bev, H - 0.5 * w  # outer wall rings between these heights
    nw = 18
    wy = np.linspace(y_wall0, y_wall1, nw)
    wr = rb + (1 - rb) * (wy - y_wall0) / (y_wall1 - y_wall0)

    def r_out(y):
        return rb + (1 - rb) * (np.asarray(y) - y_wall0) / (y_wall1 - y_wall0)

    bev_arc = _arc((rb - bev, bev), bev, -np.pi / 2, 0.0, 4)[:-1]
    rim = _arc((1 - 0.5 * w, y_wall1), 0.5 * w, 0.0, np.pi, 7)[1:-1]
    iy = np.linspace(y_wall1, wb + 0.5 * w, 8)
    ir = r_out(iy) - w
    fil = _arc((r_out(wb + 0.5 * w) - w - 0.5 * w, wb + 0.5 * w), 0.5 * w, 0.0, -np.pi / 2, 4)[1:]
    prof = np.concatenate([[[0.0, 0.0]], bev_arc, np.stack([wr, wy], 1), rim, np.stack([ir, iy], 1), fil, [[0.0, wb]]])
    k_wall0 = 1 + len(bev_arc)  # profile index of the first wall ring
    v, f, ring, quad = _revolve_grid(prof, S)

    # handle attach heights: a wall patch spans 1.8 tube radii (+ one ring) around each; the
    # ranges above keep two patches and the gap between them shorter than the straight wall
    dy = wy[1] - wy[0]
    wall_h = y_wall1 - y_wall0
    pad = 1.8 * tr + dy
    if 4 * pad > wall_h:
        raise RuntimeError("mug: handle too thick for the wall")
    h = float(np.clip(span * wall_h, 2 * pad, wall_h - 2 * pad))
    ym = float(np.clip(y_wall0 + centre * wall_h, y_wall0 + pad + h / 2, y_wall1 - pad - h / 2))
    ya, yb = ym + h / 2, ym - h / 2
    # bbox fit: with body radius 1 and handle extent b along +x, b <= tight diagonal / 2
    b_max = (1 + np.sqrt(16 + 3 * H ** 2)) / 3 - 1e-3
    x1 = max(r_out(ya), r_out(yb)) + stub  # where the loop leaves the straight stubs
    reach = min(reach, b_max - 1)
    e = max(1 + reach - tr - x1, 2 * tr)  # loop bulge beyond x1 (centre line)
    loop, tr = _handle_loop(x1, ya, yb, e, tr, square, corner)
    tz = min(tz, 1.6 * tr)
    path = np.concatenate([[[float(r_out(ya)), ya]], loop, [[float(r_out(yb)), yb]]])
    path = _resample(path, 44)
    t = np.gradient(path, axis=0)
    t[0], t[-1] = (1.0, 0.0), (-1.0, 0.0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    pts3 = np.column_stack([path, np.zeros(len(path))])
    nrm = np.column_stack([-t[:, 1], t[:, 0], np.zeros(len(t))])
    bin_ = np.tile([0.0, 0.0, 1.0], (len(t), 1))
    ts = 16
    tv, tf = sweep_tube(pts3, nrm, bin_, (tr, tz), ts)
    tv = tv.reshape(len(path), ts, 3)
    for i in (0, -1):  # end rings onto the (conical) outer wall surface
        tv[i, :, 0] = np.sqrt(r_out(tv[i, :, 1]) ** 2 - tv[i, :, 2] ** 2)
    tv = tv.reshape(-1, 3)

    # cut a block of wall quads around each attach point and stitch the tube end into it
    keep = np.ones(len(f), dtype=bool)
    patches = []
    dtheta = 2 * np.pi / S
    for y0, ring_ids in ((ya, np.arange(ts)), (yb, (len(path) - 1) * ts + np.arange(ts))):
        rr = float(r_out(y0))
        mcol = int(np.ceil(1.8 * tz / (rr * dtheta)))
        k_rel0 = int(np.floor((y0 - 1.8 * tr - y_wall0) / dy))
        k_rel1 = int(np.ceil((y0 + 1.8 * tr - y_wall0) / dy))
        k0, k1 = k_wall0 + k_rel0, k_wall0 + k_rel1
        js = np.arange(-mcol, mcol)
        block = np.isin(quad[:, 0], np.arange(k0, k1)) & np.isin(quad[:, 1], js % S)
        keep &= ~block
        loop_kj = ([(k0, j) for j in range(-mcol, mcol)] + [(k, mcol) for k in range(k0, k1)]
                   + [(k1, j) for j in range(mcol, -mcol, -1)] + [(k, -mcol) for k in range(k1, k0, -1)])
        ob = np.array([ring[k, j % S] for k, j in loop_kj])
        ouv = np.array([(j * dtheta * rr / tz, (prof[k, 1] - y0) / tr) for k, j in loop_kj])
        hole = tv[ring_ids]
        iuv = np.stack([np.arctan2(hole[:, 2], hole[:, 0]) * rr / tz, (hole[:, 1] - y0) / tr], 1)
        tri = zip_annulus(ouv, iuv)
        ids = np.concatenate([ob, len(v) + ring_ids])
        patches.append(ids[tri])
    allv = np.concatenate([v, tv])
    pf = _orient_to(allv, np.concatenate(patches), np.array([1.0, 0.0, 0.0]))
    faces = np.concatenate([f[keep], len(v) + tf, pf])
    params = dict(height=H, bottom_taper=taper, wall=w, bottom=wb, bevel=bev, handle="square" if square else "round",
                  handle_top=ya, handle_bottom=yb, handle_thickness=tr, handle_width=tz, handle_stub=stub,
                  handle_reach=float(x1 + e + tr - 1))
    return _compact(allv, faces), params


def _handle_loop(
    x1: float, ya: float, yb: float, e: float, tr: float, square: bool, corner: float
) -> tuple[np.ndarray, float]:
    """Centre line (K,2) in the x-y plane of a mug handle from (x1, ya) out to x1 + e and back to (x1, yb).

    square: rounded rectangle with corner radius ``corner`` * min(e, half height), else a
    half ellipse (a torus section when e equals the half height). Returns the line and the tube
    half thickness, reduced where needed so the tube's inner side never folds (bend radius > 1.3 tr).
    """
    hh = 0.5 * (ya - yb)
    if square:
        rc = float(np.clip(corner * min(e, hh), 1.3 * tr, min(e, hh)))
        c1 = _arc((x1 + e - rc, ya - rc), rc, np.pi / 2, 0.0, 9)
        c2 = _arc((x1 + e - rc, yb + rc), rc, 0.0, -np.pi / 2, 9)
        return np.concatenate([[[x1, ya]], c1, c2, [[x1, yb]]]), tr
    tr = min(tr, min(e ** 2 / hh, hh ** 2 / e) / 1.3)  # smallest radius of curvature of the ellipse
    psi = np.linspace(0, np.pi, 40)
    return np.stack([x1 + e * np.sin(psi), 0.5 * (ya + yb) + hh * np.cos(psi)], 1), tr


def _resample(path: np.ndarray, n: int) -> np.ndarray:
    """Resample a polyline (K,2) to n points evenly spaced in arc length (ends kept)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    path, s = path[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-12])])
    u = np.linspace(0, s[-1], n)
    return np.stack([np.interp(u, s, path[:, 0]), np.interp(u, s, path[:, 1])], 1)


def _laptop(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """Laptop, base depth 1: base slab + lid hinged at the base's back-top edge (x = 0), extruded along z."""
    W = rng.uniform(1.25, 1.6)  # width along z
    tb = rng.uniform(0.04, 0.09)  # base thickness
    angle = np.radians(rng.uniform(70.0, 130.0))  # opening angle between keyboard and screen
    L = rng.uniform(0.85, 1.0)  # lid length
    tl = rng.uniform(0.02, 0.05)
    tl = min(tl, 0.8 * tb / max(abs(np.cos(angle)), 1e-6))  # lid's back edge stays above the floor
    u = np.array([np.cos(angle), np.sin(angle)])
    n = np.array([-u[1], u[0]])  # lid back side (away from the keyboard)
    hinge = np.array([0.0, tb])
    rf, rl = 0.3 * tb, 0.45 * tl
    poly = [np.array([[0.0, 0.0]])]
    poly.append(_arc((1 - rf, rf), rf, -np.pi / 2, 0.0, 4))
    poly.append(_arc((1 - rf, tb - rf), rf, 0.0, np.pi / 2, 4))
    poly.append(hinge[None])
    a_u = angle  # direction of u; the lid's top corners turn +90 deg each (-n -> u -> n)
    poly.append(_arc(hinge + (L - rl) * u + rl * n, rl, a_u - np.pi / 2, a_u, 4))
    poly.append(_arc(hinge + (L - rl) * u + (tl - rl) * n, rl, a_u, a_u + np.pi / 2, 4))
    poly.append((hinge + tl * n)[None])
    poly = np.concatenate(poly)
    v, f = extrude_polygon(poly, -W / 2, W / 2, slices=24)
    params = dict(width=W, base_thickness=tb, lid_angle_deg=float(np.degrees(angle)), lid_length=L, lid_thickness=tl)
    return (v, f), params


def _grid_lines(boxes: np.ndarray, keep: tuple, step: float = 0.07) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """box_union grid planes: the boxes' faces plus cuts about every ``step``, for rendering.

    boxes (B,2,3). keep: per axis None or an interval (lo, hi) whose ends become planes and whose
    inside stays uncut (the lens cell, one face). Returns three sorted (L,) arrays.
    """
    lines = []
    for ax in range(3):
        g = np.unique(np.concatenate([boxes[:, :, ax].ravel(), keep[ax] if keep[ax] is not None else []]))
        extra = []
        for a, b in zip(g[:-1], g[1:]):
            if keep[ax] is not None and np.isclose(a, keep[ax][0]) and np.isclose(b, keep[ax][1]):
                continue
            extra += list(np.linspace(a, b, int(np.ceil((b - a) / step)) + 1))
        lines.append(np.unique(np.concatenate([g, extra])))
    return tuple(lines)


def _merge_close(boxes: np.ndarray, anchors: tuple, tol: float) -> np.ndarray:
    """boxes (B,2,3) with, per axis, coordinates closer than ``tol`` merged into one.

    Independently drawn part edges that nearly coincide would leave sliver faces between their
    grid planes. anchors: per axis (K,) coordinates kept exactly (body faces, lens cell); a run
    of close coordinates takes its anchor's value, else its lowest.
    """
    out = boxes.copy()
    for ax in range(3):
        c = np.unique(np.concatenate([boxes[:, :, ax].ravel(), anchors[ax]]))
        run = np.concatenate([[0], np.cumsum(np.diff(c) >= tol)])  # (C,) run id of each coordinate
        rep = c[np.searchsorted(run, np.arange(run[-1] + 1))]  # lowest of each run
        for a in anchors[ax]:
            rep[run[np.searchsorted(c, a)]] = a
        out[:, :, ax] = rep[run[np.searchsorted(c, boxes[:, :, ax])]]
    return out


def _camera(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """Camera, body width 1 along z, lens to +x; the user's right hand (grip, controls) at +z.

    Body box; lens below the middle, toward -z; at the +z end a front grip (70 %) or a flat
    control end; on top a viewfinder hump over the lens (60 %) or a finder/flash housing over
    the -z end, plus a shutter button and a dial at the +z end; a raised screen on the back.
    As on real cameras these parts break the 180-degree turns about the lens axis (top/bottom,
    grip side) and the up axis (front/back): tests/test_procedural.py bounds the Chamfer
    distance of each camera to its turned self from below.
    """
    H = rng.uniform(0.34, 0.62)  # body height (y)
    D = rng.uniform(0.17, 0.37)  # body depth (x)
    lens_r = H * rng.uniform(0.28, 0.4)
    lens_len = rng.uniform(0.22, 0.5)
    ring_k = rng.uniform(0.92, 1.12)  # front ring radius / barrel radius
    has_grip = bool(rng.uniform() < 0.7)
    grip_w = rng.uniform(0.14, 0.24)
    grip_d = lens_len * rng.uniform(0.5, 0.8)
    has_hump = bool(rng.uniform() < 0.6)
    hump_h = H * rng.uniform(0.3, 0.52)
    hump_d = D * rng.uniform(0.45, 0.75)
    hump_k = rng.uniform(1.0, 1.3)
    y_off = rng.uniform(-0.1, -0.02)  # lens centre below the body's middle
    z_off = rng.uniform(-0.16, -0.04)  # lens centre from the middle of the body left of the +z end
    end_w = rng.uniform(0.14, 0.22)  # width of the +z control end without a grip
    btn, btn_h = rng.uniform(0.05, 0.08), rng.uniform(0.03, 0.05)  # shutter button side, height
    dial, dial_h, dial_u = rng.uniform(0.09, 0.15), rng.uniform(0.03, 0.06), rng.uniform()
    fw, fh, fd = rng.uniform(0.18, 0.34), H * rng.uniform(0.3, 0.46), D * rng.uniform(0.5, 0.8)  # finder housing
    scr_t = rng.uniform(0.012, 0.025)  # screen thickness
    scr_m = rng.uniform(0.04, 0.1, size=4)  # screen margins: bottom, top, -z side, toward the +z end

    cw = grip_w if has_grip else end_w  # the +z end: grip or control deck, lens and hump stay clear
    m = 0.12 * lens_r + 0.01  # clearance between the lens and the edges of its front-face cell
    sq = lens_r + m
    yc = float(np.clip(y_off, -H / 2 + sq, H / 2 - sq))
    z_end = 0.5 - cw - 0.02  # lens cell, hump and finder end here, clear of the +z end
    zc = float(np.clip(-0.5 * cw + z_off, -0.5 + sq, z_end - sq))
    hw = min(hump_k * sq, 0.5 + zc, z_end - zc)  # >= sq: the hump's sides never cut the lens cell
    top = H / 2
    boxes = [[[-D / 2, -H / 2, -0.5], [D / 2, H / 2, 0.5]]]
    if has_grip:
        boxes.append([[D / 2, -H / 2, 0.5 - grip_w], [D / 2 + grip_d, H / 2, 0.5]])
    if has_hump:
        boxes.append([[D / 2 - hump_d, top, zc - hw], [D / 2, top + hump_h, zc + hw]])
    else:  # viewfinder/flash housing on the -z end of the top (rangefinder, compact)
        fz1 = -0.5 + fw if -0.5 + fw <= zc - sq else max(-0.5 + fw, zc + sq)  # beside or over the lens cell
        boxes.append([[D / 2 - fd, top, -0.5], [D / 2, top + fh, fz1]])
    # top controls on the +z end, clear of the lens cell and hump (z >= z_end), off the front edge
    xb = D / 2 - 0.015
    zb = 0.5 - 0.5 * cw
    boxes.append([[xb - btn, top, zb - btn / 2], [xb, top + btn_h, zb + btn / 2]])
    # dial behind it; gaps >= 0.015 (> the merge tolerance) keep parts from touching edge to edge
    dz0 = z_end + 0.015 + dial_u * max(0.49 - dial - z_end - 0.015, 0.0)
    dx1 = min(-D / 2 + 0.015 + dial, xb - btn - 0.02)
    boxes.append([[-D / 2 + 0.015, top, dz0], [dx1, top + dial_h, min(dz0 + dial, 0.49)]])
    # raised screen on the back, spanning at least the lens cell's rows and columns (every grid
    # plane cuts the whole surface, so its edges must not fall inside that cell)
    sy0, sy1 = min(-H / 2 + scr_m[0] * H, yc - sq), max(H / 2 - scr_m[1] * H, yc + sq)
    sz0, sz1 = min(-0.5 + scr_m[2], zc - sq), max(z_end - scr_m[3], zc + sq)
    boxes.append([[-D / 2 - scr_t, sy0, sz0], [-D / 2, sy1, sz1]])
    anchors = ([-D / 2, D / 2], [-H / 2, H / 2, yc - sq, yc + sq], [-0.5, 0.5, zc - sq, zc + sq])
    boxes = _merge_close(np.asarray(boxes), anchors, 0.008)
    bv, bq = box_union(boxes, _grid_lines(boxes, (None, (yc - sq, yc + sq), (zc - sq, zc + sq))))
    qv = bv[bq]  # (Q,4,3)
    front = np.all(np.isclose(qv[:, :, 0], D / 2), axis=1)
    on_square = np.isclose(np.abs(qv[:, :, 1] - yc), sq) & np.isclose(np.abs(qv[:, :, 2] - zc), sq)
    cell = front & np.all(on_square, axis=1)
    if cell.sum() != 1:
        raise RuntimeError("camera: lens cell not found on the front face")
    corners = bq[cell][0]
    bq = bq[~cell]
    bf = np.concatenate([bq[:, [0, 1, 2]], bq[:, [0, 2, 3]]])

    # lens: revolved about the local axis, then axes (x, y, z) -> (z, x, y) so it points +x
    r2 = ring_k * lens_r
    glass = 0.75 * min(lens_r, r2)
    prof = np.array([(lens_r, 0.0), (lens_r, 0.55 * lens_len), (r2, 0.6 * lens_len), (r2, lens_len),
                     (0.85 * min(lens_r, r2), lens_len), (glass, lens_len - 0.03), (0.0, lens_len - 0.03)])
    lv, lf, lring, _ = _revolve_grid(prof, 48)
    lv = np.stack([D / 2 + lv[:, 1], yc + lv[:, 2], zc + lv[:, 0]], 1)
    def uv(p):  # front-face coordinates in lens radii
        return np.stack([(p[:, 1] - yc) / lens_r, (p[:, 2] - zc) / lens_r], 1)

    tri = zip_annulus(uv(bv[corners]), uv(lv[lring[0]]))
    allv = np.concatenate([bv, lv])
    ids = np.concatenate([corners, len(bv) + lring[0]])
    af = _orient_to(allv, ids[tri], np.array([1.0, 0.0, 0.0]))
    faces = np.concatenate([bf, len(bv) + lf, af])
    params = dict(body_height=H, body_depth=D, lens_radius=lens_r, lens_length=lens_len, lens_ring=ring_k,
                  lens_y=yc, lens_z=zc, grip=has_grip, grip_width=grip_w if has_grip else 0.0,
                  grip_depth=grip_d if has_grip else 0.0, hump=has_hump, hump_height=hump_h if has_hump else 0.0,
                  hump_depth=hump_d if has_hump else 0.0, hump_half_width=hw if has_hump else 0.0,
                  control_end_width=cw, shutter_size=btn, dial_size=dial,
                  finder_width=0.0 if has_hump else fz1 + 0.5, finder_height=0.0 if has_hump else fh,
                  screen_height=sy1 - sy0, screen_width=sz1 - sz0, screen_thickness=scr_t)
    return _compact(allv, faces), params


_BUILDERS: dict[str, tuple[Callable[[np.random.Generator], tuple[Mesh, dict]], bool]] = {
    "bottle": (_bottle, True),
    "bowl": (_bowl, True),
    "camera": (_camera, False),
    "can": (_can, True),
    "laptop": (_laptop, False),
    "mug": (_mug, True),
}


def procedural_mesh(category: str, seed: int) -> trimesh.Trimesh:
    """A seeded, watertight mesh of a NOCS category in the canonical NOCS frame.

    Deterministic for (category, seed). metadata['params'] holds the drawn shape parameters
    (in the builder's units before normalisation: bottle height 1, bowl/can/mug rim radius 1,
    laptop base depth 1, camera body width 1). Raises ValueError for an unknown category or a
    seed that is not a non-negative integer.
    """
    if category not in _BUILDERS:
        raise ValueError(f"unknown procedural category '{category}'; valid: {', '.join(NOCS_CATEGORIES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    build, axis_symmetric = _BUILDERS[category]
    (v, f), params = build(np.random.default_rng(int(seed)))
    v = normalize_nocs(v, axis_symmetric)
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    mesh.metadata["params"] = {k: (float(x) if isinstance(x, (float, np.floating)) else x) for k, x in params.items()}
    mesh.metadata["category"] = category
    mesh.metadata["seed"] = int(seed)
    return mesh
