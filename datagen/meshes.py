"""Mesh loading, cleaning and normalisation into the canonical NOCS frame, with a disk cache.

Canonical frame (docs/DESIGN): right-handed, +y up, front +x, origin at the tight
bounding-box centre (mugs: on the body axis, handle toward +x) and unit diagonal of the
origin-centred box that encloses the mesh, so every vertex lies in [-0.5, 0.5]^3.

Pipeline of :func:`load_canonical` for file meshes:
read (scene nodes flattened with their transforms, textures dropped) -> validate ->
rotate the file's up/front axes onto +y/+x -> clean with pymeshlab (merge close vertices,
drop duplicate / zero-area faces and unreferenced vertices) -> quadric decimation to
``max_faces`` -> normalise -> cache. Every failure on the way is a :class:`BadMeshError`.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import trimesh

from datagen.config import CategoryConfig, MeshConfig
from datagen.sources import MESH_SUFFIXES, ModelSpec  # noqa: F401  (re-exported)
from drpose.utils.io import atomic_path

# Bump when the processing below changes what a cached mesh contains.
CODE_VERSION = "meshes-1"
_AXIS_NAMES = "xyz"
# An axis whose extent is below this fraction of the largest extent is degenerate (flat mesh).
_FLAT_TOL = 1e-9


class BadMeshError(Exception):
    """A mesh that cannot be used: ``str()`` is ``'<path>: <reason>'``."""

    def __init__(self, path: str | Path, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"

    def __reduce__(self):  # picklable across worker processes despite the 2-arg __init__
        return (type(self), (self.path, self.reason))


# ----------------------------------------------------------------------------- axes


def axis_vector(axis: str) -> np.ndarray:
    """'+x' | '-x' | '+y' | '-y' | '+z' | '-z' -> unit vector (3,) float64."""
    if len(axis) != 2 or axis[0] not in "+-" or axis[1] not in _AXIS_NAMES:
        raise ValueError(f"axis '{axis}': expected one of +x, -x, +y, -y, +z, -z")
    v = np.zeros(3)
    v[_AXIS_NAMES.index(axis[1])] = 1.0 if axis[0] == "+" else -1.0
    return v


def axes_rotation(up: str, front: str) -> np.ndarray:
    """Rotation (3,3) taking a file's ``up`` axis to +y and its ``front`` axis to +x.

    With u = up, f = front (orthonormal), R = [f; u; f x u] as rows: R f = e_x, R u = e_y
    and R (f x u) = e_x x e_y = e_z. The rows form a right-handed triad, so det R = +1
    (no mirror, whatever the two axes).
    """
    u, f = axis_vector(up), axis_vector(front)
    if abs(float(u @ f)) > 0.5:
        raise ValueError(f"up {up} and front {front} must be different axes")
    return np.stack([f, u, np.cross(f, u)])


# ShapeNetCore v2 frame. NOCS built CAMERA from ShapeNetCore models in their (already
# canonicalised) orientation, but its Unity-rendered NOCS frame is that model with z
# negated; SPD negates z again on the CAMERA models, so SPD's mean shapes
# (reference/spd_mean_shapes.npy: mug handle toward +x, laptop hinge at -x along z,
# camera width along z) are in the plain ShapeNet frame. We read ShapeNet files
# directly, so no mirror is involved and the proper rotation is the identity: ShapeNet's
# +y is our up and its +x is what we call front. That is exactly the CategoryConfig
# default (up '+y', front '+x'); a ShapeNet category uses its up/front like a folder
# does, so the defaults are right and an override still works.


# ----------------------------------------------------------------------------- reading


def _flatten_scene(scene: trimesh.Scene, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """All triangle geometry of a scene in world coordinates -> (V,3) float64, (F,3) int64."""
    verts, faces, offset = [], [], 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue  # point clouds, paths, empty parts carry no surface
        v = np.asarray(geom.vertices, dtype=np.float64)
        f = np.asarray(geom.faces, dtype=np.int64)
        if f.ndim != 2 or f.shape[1] != 3:
            raise BadMeshError(path, f"faces of part '{geom_name}' have shape {f.shape}, expected (F, 3)")
        if f.min() < 0 or f.max() >= len(v):
            raise BadMeshError(path, f"face index out of range in part '{geom_name}'")
        transform = np.asarray(transform, dtype=np.float64)
        v = v @ transform[:3, :3].T + transform[:3, 3]
        if np.linalg.det(transform[:3, :3]) < 0:
            f = f[:, ::-1]  # a mirroring node would turn the part inside out
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    if not faces:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(verts), np.concatenate(faces)


def read_mesh_file(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read any trimesh-supported mesh file as raw geometry, no cleaning.

    Multi-part files (OBJ groups, GLB/glTF node trees) are concatenated with their node
    transforms applied; textures and materials are dropped (only geometry is used).
    Returns vertices (V,3) float64 and faces (F,3) int64; raises BadMeshError.
    """
    path = Path(path)
    if not path.is_file():
        raise BadMeshError(path, "file not found")
    try:
        # A scene keeps the node transforms explicit; process=False leaves NaNs and
        # duplicates for the checks and the cleaning below instead of hiding them.
        scene = trimesh.load(path, force="scene", process=False)
        return _flatten_scene(scene, path)
    except BadMeshError:
        raise
    except ImportError as e:
        # trimesh falls back to an optional charset detector when text is not UTF-8; for a
        # mesh file that means binary garbage, not a missing dependency of ours.
        raise BadMeshError(path, f"unreadable mesh file (content is not valid {path.suffix} data)") from e
    except Exception as e:  # trimesh raises many types on bad files
        raise BadMeshError(path, f"unreadable mesh file ({type(e).__name__}: {e})") from e


def _check_geometry(path, vertices: np.ndarray, faces: np.ndarray, stage: str = "") -> None:
    """Raise BadMeshError for no faces, non-finite or flat geometry (over referenced vertices).

    Axis names in 'zero extent along <axis>' are those of the arrays given (load_canonical
    checks the file's own axes, before rotating, so the message matches what a viewer shows).
    """
    where = f" {stage}" if stage else ""
    if len(faces) == 0:
        raise BadMeshError(path, f"empty mesh (no faces){where}")
    used = vertices[np.unique(faces)]
    bad = ~np.isfinite(used).all(axis=1)
    if bad.any():
        raise BadMeshError(path, f"non-finite vertex coordinates ({int(bad.sum())} vertices){where}")
    ext = used.max(axis=0) - used.min(axis=0)
    flat = np.flatnonzero(ext <= _FLAT_TOL * float(ext.max()))  # all three when ext.max() == 0
    if len(flat):
        raise BadMeshError(path, f"zero extent along {_AXIS_NAMES[int(flat[0])]}{where}")


# ----------------------------------------------------------------------------- cleaning


def clean_mesh(
    vertices: np.ndarray, faces: np.ndarray, mesh_cfg: MeshConfig, path: str | Path = "<mesh>"
) -> tuple[np.ndarray, np.ndarray]:
    """pymeshlab cleaning + quadric decimation to ``mesh_cfg.max_faces``.

    vertices (V,3), faces (F,3) -> cleaned (V',3) float64, (F',3) int64. The merge
    tolerance is ``merge_tolerance`` times the bbox diagonal of the referenced vertices.
    Raises BadMeshError (never a raw pymeshlab exception), including when the result has
    no faces or more than ``hard_face_cap``.
    """
    import pymeshlab

    used = vertices[np.unique(faces)]
    diag = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    try:
        ms = pymeshlab.MeshSet()
        ms.add_mesh(
            pymeshlab.Mesh(
                vertex_matrix=np.ascontiguousarray(vertices, dtype=np.float64),
                face_matrix=np.ascontiguousarray(faces, dtype=np.int32),
            )
        )
        ms.meshing_remove_unreferenced_vertices()
        if mesh_cfg.merge_tolerance > 0:
            ms.meshing_merge_close_vertices(threshold=pymeshlab.PureValue(mesh_cfg.merge_tolerance * diag))
        else:
            ms.meshing_remove_duplicate_vertices()
        ms.meshing_remove_duplicate_faces()
        ms.meshing_remove_null_faces()
        ms.meshing_remove_unreferenced_vertices()
        if ms.current_mesh().face_number() > mesh_cfg.max_faces:
            ms.meshing_decimation_quadric_edge_collapse(
                targetfacenum=mesh_cfg.max_faces,
                preservenormal=True,
                planarquadric=True,  # keeps flat CAD panels from collapsing into slivers
                autoclean=True,
            )
            ms.meshing_remove_unreferenced_vertices()
        m = ms.current_mesh()
        v_out = np.array(m.vertex_matrix(), dtype=np.float64)
        f_out = np.array(m.face_matrix(), dtype=np.int64).reshape(-1, 3)
    except Exception as e:
        raise BadMeshError(path, f"cleaning failed ({type(e).__name__}: {e})") from e
    _check_geometry(path, v_out, f_out, stage="after cleaning")
    if len(f_out) > mesh_cfg.hard_face_cap:
        raise BadMeshError(
            path, f"{len(f_out)} faces after decimation exceed hard_face_cap {mesh_cfg.hard_face_cap}"
        )
    return v_out, f_out


# ----------------------------------------------------------------------------- normalising


def normalize_vertices(vertices: np.ndarray, mug_body_axis: bool = False) -> np.ndarray:
    """Move to the canonical origin and scale to unit diagonal: (V,3) -> (V,3) float64.

    Origin: the tight bbox centre (for y-symmetric revolved shapes this is on the axis).
    ``mug_body_axis`` (SPD's rule for mugs, +y up, handle toward +x): after centring, shift
    x so the body axis is at x = 0, assuming a round body whose diameter is the z-range and
    whose -x side is the body wall: x_shift = (min_z - max_z) / 2 - min_x.
    Scale: 1 / diagonal of 2 * max|v| per axis, the origin-centred box around the mesh.
    For a bbox-centred mesh this is the tight bbox diagonal; for a mug it is SPD's
    normalisation and keeps every vertex in [-0.5, 0.5]^3 (the tight box would not).
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = v - (lo + hi) / 2
    if mug_body_axis:
        v[:, 0] += (v[:, 2].min() - v[:, 2].max()) / 2 - v[:, 0].min()
    diag = float(np.linalg.norm(2 * np.abs(v).max(axis=0)))
    return v / diag


def canonical_extents(vertices: np.ndarray) -> np.ndarray:
    """NOCS size of a canonical mesh: extents 2 * max|v| of the origin-centred box, (3,)."""
    return 2 * np.abs(np.asarray(vertices)).max(axis=0)


# ----------------------------------------------------------------------------- cache


def cache_key(spec: ModelSpec, cat: CategoryConfig, mesh_cfg: MeshConfig) -> str:
    """Hex hash of everything a file mesh's canonical form depends on."""
    assert spec.path is not None
    st = Path(spec.path).stat()
    payload = {
        "code": CODE_VERSION,
        "path": str(Path(spec.path).resolve()),
        "mtime_ns": st.st_mtime_ns,
        "size": st.st_size,
        "up": cat.up,
        "front": cat.front,
        "mug": _is_mug_rule(spec),
        "max_faces": mesh_cfg.max_faces,
        "hard_face_cap": mesh_cfg.hard_face_cap,
        "merge_tolerance": mesh_cfg.merge_tolerance,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def cache_path(spec: ModelSpec, cat: CategoryConfig, mesh_cfg: MeshConfig, cache_dir: Path) -> Path:
    return Path(cache_dir) / f"{spec.key}-{cache_key(spec, cat, mesh_cfg)[:20]}.npz"


def _read_cache(path: Path) -> trimesh.Trimesh | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            v, f = np.asarray(z["vertices"], np.float64), np.asarray(z["faces"], np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
            return None
        return trimesh.Trimesh(v, f, process=False)
    except Exception:  # truncated / foreign file: rebuild it
        return None


def _write_cache(path: Path, mesh: trimesh.Trimesh) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:  # a file object stops np.savez from renaming the file
            np.savez(fh, vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces))


# ----------------------------------------------------------------------------- public


def _is_mug_rule(spec: ModelSpec) -> bool:
    # Procedural mugs are built body-axis-centred; file mugs get SPD's re-centring.
    return spec.category == "mug" and spec.source in ("shapenet", "folder")


def _procedural(spec: ModelSpec) -> trimesh.Trimesh:
    from datagen.procedural import procedural_mesh  # lazy: optional sibling module

    name = f"procedural:{spec.category}:{spec.seed}"
    try:
        mesh = procedural_mesh(spec.category, int(spec.seed))
    except Exception as e:
        raise BadMeshError(name, f"procedural generation failed ({type(e).__name__}: {e})") from e
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or (len(f) and (f.min() < 0 or f.max() >= len(v))):
        raise BadMeshError(name, "procedural mesh has invalid faces")
    _check_geometry(name, v, f)
    # The generator owns its normalisation; we only enforce the shard contract (NOCS in the unit cube).
    if np.abs(v).max() > 0.5 + 1e-6:
        raise BadMeshError(name, f"procedural mesh leaves [-0.5, 0.5]^3 (max |v| = {np.abs(v).max():.6f})")
    return trimesh.Trimesh(v, f, process=False)


def load_canonical(
    spec: ModelSpec, cat: CategoryConfig, mesh_cfg: MeshConfig, cache_dir: Path | None = None
) -> trimesh.Trimesh:
    """The canonical (NOCS-frame, unit-diagonal, cleaned) mesh of one model.

    File meshes (shapenet/folder) are cached in ``cache_dir`` (None: no cache) under a
    hash of the file path, mtime, size, up/front, cleaning parameters and CODE_VERSION.
    Procedural meshes are generated (cheap, deterministic) and not cached.
    Raises BadMeshError for any unusable mesh, ValueError when spec and cat disagree.
    """
    if spec.category != cat.name:
        raise ValueError(f"model '{spec.key}' is of category '{spec.category}', not '{cat.name}'")
    if spec.source == "procedural":
        return _procedural(spec)
    if spec.path is None:
        raise ValueError(f"model '{spec.key}': source '{spec.source}' needs a path")
    path = Path(spec.path)
    if not path.is_file():
        raise BadMeshError(path, "file not found")
    cpath = cache_path(spec, cat, mesh_cfg, cache_dir) if cache_dir is not None else None
    if cpath is not None and cpath.is_file():
        cached = _read_cache(cpath)
        if cached is not None:
            return cached
    vertices, faces = read_mesh_file(path)
    _check_geometry(path, vertices, faces)
    vertices = vertices @ axes_rotation(cat.up, cat.front).T
    vertices, faces = clean_mesh(vertices, faces, mesh_cfg, path)
    mesh = trimesh.Trimesh(normalize_vertices(vertices, _is_mug_rule(spec)), faces, process=False)
    if cpath is not None:
        _write_cache(cpath, mesh)
    return mesh


def sample_surface_points(mesh: trimesh.Trimesh, n: int, seed: int | np.random.Generator) -> np.ndarray:
    """``n`` area-uniform points on the surface, (n,3) float32, deterministic for ``seed``.

    Faces are drawn with probability proportional to their area, then a uniform point in
    the triangle from folded barycentric coordinates (u + v <= 1).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]  # (F,3,3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    if not np.isfinite(total) or total <= 0:
        raise ValueError("mesh has no surface area to sample")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    idx = rng.choice(len(tri), size=n, p=area / total)
    uv = rng.random((n, 2))
    fold = uv.sum(axis=1) > 1
    uv[fold] = 1 - uv[fold]
    a, b, c = tri[idx, 0], tri[idx, 1], tri[idx, 2]
    pts = a + uv[:, :1] * (b - a) + uv[:, 1:] * (c - a)
    return pts.astype(np.float32)


def double_sided(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Append each face reversed so back-face culling never opens holes.

    vertices (V,3), faces (F,3) -> the same vertices (V,3), faces (2F,3).
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    return vertices, np.concatenate([faces, faces[:, ::-1]], axis=0)
