"""Mesh sources, loading, cleaning, normalisation and caching (datagen.sources / datagen.meshes)."""
from __future__ import annotations

import itertools
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from datagen import meshes
from datagen.config import CategoryConfig, DataConfig, MeshConfig
from datagen.meshes import (
    BadMeshError,
    axes_rotation,
    canonical_extents,
    double_sided,
    load_canonical,
    sample_surface_points,
)
from datagen.sources import ModelSpec, list_models, procedural_seed, split_assignment, split_models

KEY_OK = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")


def _spec(path: Path, category: str = "thing", source: str = "folder") -> ModelSpec:
    return ModelSpec(f"{category}-{path.stem}", category, source, path, None, "train")


def _cat(name: str = "thing", **kw) -> CategoryConfig:
    kw.setdefault("source", "folder")
    kw.setdefault("folder", Path("/nonexistent"))
    kw.setdefault("scale", (0.1, 0.2))
    return CategoryConfig(name=name, **kw)


def _load(path: Path, cat: CategoryConfig | None = None, mesh_cfg: MeshConfig | None = None, cache=None):
    cat = cat or _cat()
    return load_canonical(_spec(path, cat.name), cat, mesh_cfg or MeshConfig(), cache)


def _assert_canonical(mesh: trimesh.Trimesh, centred: bool = True) -> None:
    v = np.asarray(mesh.vertices)
    assert np.isfinite(v).all()
    # float64, a few affine steps on unit-scale coordinates: errors are ~1e-15 on any BLAS
    # kernel, so 1e-9 (here and below) leaves six orders of magnitude of margin.
    assert np.abs(v).max() <= 0.5 + 1e-9
    assert np.linalg.norm(canonical_extents(v)) == pytest.approx(1.0, abs=1e-6)
    if centred:
        lo, hi = v.min(0), v.max(0)
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-6)


def _write_obj(path: Path, vertices, faces) -> Path:
    lines = [f"v {x} {y} {z}" for x, y, z in vertices] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


# ----------------------------------------------------------------------------- rotation


def test_axes_rotation_is_proper_and_maps_up_front():
    axes = ["+x", "-x", "+y", "-y", "+z", "-z"]
    n = 0
    for up, front in itertools.product(axes, axes):
        if up[1] == front[1]:
            with pytest.raises(ValueError):
                axes_rotation(up, front)
            continue
        R = axes_rotation(up, front)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)  # 3x3 float64 with entries 0/±1: ~1e-16
        np.testing.assert_allclose(R @ meshes.axis_vector(up), [0, 1, 0])
        np.testing.assert_allclose(R @ meshes.axis_vector(front), [1, 0, 0])
        n += 1
    assert n == 24
    np.testing.assert_array_equal(axes_rotation("+y", "+x"), np.eye(3))  # ShapeNet frame = ours


# ----------------------------------------------------------------------------- loading formats


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".off", ".obj"])
def test_single_file_formats_canonical(tmp_path, suffix):
    box = trimesh.creation.box((0.3, 0.5, 0.2))
    box.apply_translation([1.0, -2.0, 0.5])
    path = tmp_path / f"box{suffix}"
    box.export(path)
    mesh = _load(path)
    _assert_canonical(mesh)
    ext = mesh.vertices.max(0) - mesh.vertices.min(0)
    np.testing.assert_allclose(ext, np.array([0.3, 0.5, 0.2]) / np.linalg.norm([0.3, 0.5, 0.2]), atol=1e-6)  # STL is float32
    assert len(mesh.faces) == 12 and len(mesh.vertices) == 8


def test_multipart_glb_keeps_node_transforms(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((1, 1, 1)), node_name="a")
    scene.add_geometry(
        trimesh.creation.box((1, 1, 1)), node_name="b",
        transform=trimesh.transformations.translation_matrix([3.0, 0, 0]),
    )
    path = tmp_path / "two.glb"
    scene.export(path)
    mesh = _load(path)
    _assert_canonical(mesh)
    assert len(mesh.faces) == 24
    ext = mesh.vertices.max(0) - mesh.vertices.min(0)
    np.testing.assert_allclose(ext, np.array([4.0, 1, 1]) / np.sqrt(18), atol=1e-6)


def test_textured_obj_geometry_kept(tmp_path):
    box = trimesh.creation.box((0.4, 0.2, 0.1))
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (8, 8), (200, 20, 20)))
    path = tmp_path / "tex.obj"
    box.export(path)
    assert list(tmp_path.glob("*.mtl")) and list(tmp_path.glob("*.png"))
    mesh = _load(path)
    _assert_canonical(mesh)
    assert len(mesh.faces) == 12
    ext = mesh.vertices.max(0) - mesh.vertices.min(0)
    np.testing.assert_allclose(ext / ext.max(), [1.0, 0.5, 0.25], atol=1e-9)


def test_z_up_file_comes_out_y_up(tmp_path):
    # File frame: up +z, front -y. A marker block on the file's +x side must land at
    # canonical -z (R rows = [front, up, front x up] => z_canon = -x_file).
    body = trimesh.creation.box((0.3, 0.5, 1.0))
    marker = trimesh.creation.box((0.1, 0.1, 0.1))
    marker.apply_translation([0.2, 0, 0])
    path = tmp_path / "zup.ply"
    trimesh.util.concatenate([body, marker]).export(path)
    mesh = _load(path, _cat(up="+z", front="-y"))
    _assert_canonical(mesh, centred=True)
    v = mesh.vertices
    ext = v.max(0) - v.min(0)
    assert np.argmax(ext) == 1  # the tall file-z axis is now y
    assert ext[0] == pytest.approx(0.5 / 1.0 * ext[1], rel=1e-9)  # file y extent along x
    # The face at canonical min z is the small marker (file +x), the one at max z the body.
    at_min = v[np.isclose(v[:, 2], v[:, 2].min(), atol=1e-9)]
    at_max = v[np.isclose(v[:, 2], v[:, 2].max(), atol=1e-9)]
    assert np.ptp(at_min[:, 1]) == pytest.approx(0.1 * ext[1], rel=1e-6)
    assert np.ptp(at_max[:, 1]) == pytest.approx(ext[1], rel=1e-6)


def test_cleaning_merges_duplicates_and_drops_degenerate(tmp_path):
    box = trimesh.creation.box((1, 2, 3))
    v = box.vertices[box.faces].reshape(-1, 3)  # every face with its own 3 vertices
    f = np.arange(len(v)).reshape(-1, 3)
    v = v + np.random.default_rng(1).normal(scale=1e-9, size=v.shape)  # below the merge tolerance
    far = len(v)
    v = np.vstack([v, [[100.0, 100.0, 100.0]]])  # unreferenced: must not affect the bbox
    f = np.vstack([f, f[:3], f[[5]][:, ::-1], [[0, 0, 1]], [[0, 1, 1]]])  # duplicates + degenerate
    assert far not in f
    path = _write_obj(tmp_path / "dup.obj", v, f)
    mesh = _load(path)
    assert len(mesh.vertices) == 8
    assert len(mesh.faces) == 12
    _assert_canonical(mesh)
    ext = mesh.vertices.max(0) - mesh.vertices.min(0)
    np.testing.assert_allclose(ext, np.array([1, 2, 3]) / np.sqrt(14), atol=1e-6)


def test_decimation_to_max_faces(tmp_path):
    path = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=4).export(path)  # 5120 faces
    mesh = _load(path, mesh_cfg=MeshConfig(max_faces=1000))
    assert 500 <= len(mesh.faces) <= 1000
    _assert_canonical(mesh)


def test_mug_from_folder_is_recentred_on_body_axis(tmp_path):
    body = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32)
    body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # axis z -> y
    handle = trimesh.creation.box((0.03, 0.05, 0.01))
    handle.apply_translation([0.055, 0, 0])
    mug = trimesh.util.concatenate([body, handle])
    mug.apply_translation([0.3, 0.1, -0.2])
    path = tmp_path / "mug.obj"
    mug.export(path)
    mesh = load_canonical(_spec(path, "mug"), _cat("mug", scale=None), MeshConfig())
    _assert_canonical(mesh, centred=False)
    v = mesh.vertices
    r = (v[:, 2].max() - v[:, 2].min()) / 2
    assert v[:, 2].max() == pytest.approx(r, abs=1e-9)  # z centred
    assert v[:, 0].min() == pytest.approx(-r, abs=1e-9)  # body wall at -r: axis at x = 0
    assert v[:, 0].max() == pytest.approx(r * 0.07 / 0.04, rel=1e-6)  # handle tip toward +x
    y = v[:, 1]
    assert y.max() == pytest.approx(-y.min(), abs=1e-9)
    # Same file as another category: plain bbox centring, no shift.
    other = _load(path)
    _assert_canonical(other)


# ----------------------------------------------------------------------------- bad meshes


def _bad_cases(tmp_path: Path):
    noise = np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes()
    garbage = tmp_path / "garbage.obj"
    garbage.write_bytes(noise)
    garbage_glb = tmp_path / "garbage.glb"
    garbage_glb.write_bytes(noise)
    garbage_ply = tmp_path / "garbage.ply"
    garbage_ply.write_bytes(noise)
    empty = tmp_path / "empty.obj"
    empty.write_text("# no geometry\n")
    nan = _write_obj(tmp_path / "nan.obj", [[0, 0, 0], [1, 0, 0], [float("nan"), 1, 0], [0, 0, 1]],
                     [[0, 1, 2], [0, 1, 3]])
    plane = tmp_path / "plane.stl"
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], [[0, 1, 2], [0, 2, 3]]).export(plane)
    big = tmp_path / "big.ply"
    trimesh.creation.icosphere(subdivisions=3).export(big)  # 1280 faces
    return [
        (garbage, MeshConfig(), ("unreadable mesh file",)),
        (garbage_glb, MeshConfig(), ("unreadable mesh file",)),
        (garbage_ply, MeshConfig(), ("unreadable mesh file",)),
        (empty, MeshConfig(), ("empty",)),
        (nan, MeshConfig(), ("non-finite",)),
        (plane, MeshConfig(), ("zero extent along y",)),
        (big, MeshConfig(max_faces=1000, hard_face_cap=100), ("hard_face_cap",)),
        (tmp_path / "missing.obj", MeshConfig(), ("not found",)),
    ]


def test_bad_meshes_raise_named_errors(tmp_path):
    for path, mesh_cfg, reasons in _bad_cases(tmp_path):
        with pytest.raises(BadMeshError) as info:
            _load(path, mesh_cfg=mesh_cfg, cache=tmp_path / "cache")
        err = info.value
        assert Path(err.path) == path, path
        assert any(r in err.reason for r in reasons), (path, err.reason)
        assert str(err) == f"{path}: {err.reason}"
    assert not list(tmp_path.rglob("*.npz"))  # failures are never cached


def test_zero_extent_names_axis(tmp_path):
    path = _write_obj(tmp_path / "flatx.obj", [[0, 0, 0], [0, 1, 0], [0, 1, 1]], [[0, 1, 2]])
    with pytest.raises(BadMeshError, match="zero extent along x"):
        _load(path)


def test_bad_mesh_error_pickles():
    import pickle  # only to check worker-process transport of the exception

    err = pickle.loads(pickle.dumps(BadMeshError("a.obj", "empty mesh")))
    assert (err.path, err.reason, str(err)) == ("a.obj", "empty mesh", "a.obj: empty mesh")


# ----------------------------------------------------------------------------- cache


def test_cache_reused_and_invalidated(tmp_path, monkeypatch):
    path = tmp_path / "box.ply"
    trimesh.creation.box((0.3, 0.5, 0.2)).export(path)
    cache = tmp_path / "cache"
    cat, cfg = _cat(), MeshConfig()
    first = _load(path, cat, cfg, cache)
    files = list(cache.glob("*.npz"))
    assert len(files) == 1 and not list(cache.glob(".tmp-*"))

    calls = []
    real = meshes.read_mesh_file
    monkeypatch.setattr(meshes, "read_mesh_file", lambda p: calls.append(p) or real(p))
    second = _load(path, cat, cfg, cache)
    assert calls == []  # served from the cache
    np.testing.assert_array_equal(second.vertices, first.vertices)
    np.testing.assert_array_equal(second.faces, first.faces)

    _load(path, cat, MeshConfig(merge_tolerance=1e-5), cache)  # cleaning parameter changed
    assert len(calls) == 1
    _load(path, _cat(up="+z", front="+x"), cfg, cache)  # axes changed
    assert len(calls) == 2
    st = path.stat()
    trimesh.creation.box((0.3, 0.5, 0.4)).export(path)  # file changed
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    third = _load(path, cat, cfg, cache)
    assert len(calls) == 3
    assert not np.allclose(np.ptp(third.vertices, 0), np.ptp(first.vertices, 0))
    assert len(list(cache.glob("*.npz"))) == 4

    # A corrupt cache file is rebuilt, not trusted.
    target = meshes.cache_path(_spec(path), cat, cfg, cache)
    target.write_bytes(b"not an npz")
    again = _load(path, cat, cfg, cache)
    assert len(calls) == 4
    np.testing.assert_array_equal(again.vertices, third.vertices)


# ----------------------------------------------------------------------------- sources


def _fake_shapenet(root: Path, synset: str, ids: list[str]) -> None:
    for i, mid in enumerate(ids):
        d = root / synset / mid / "models"
        d.mkdir(parents=True)
        trimesh.creation.box((0.2 + 0.01 * i, 0.3, 0.1)).export(d / "model_normalized.obj")
    (root / synset / "zz-no-model").mkdir()  # entry without the normalised model: skipped


def test_list_models_all_sources(tmp_path):
    root = tmp_path / "ShapeNetCore.v2"
    _fake_shapenet(root, "03797390", [f"m{i:02d}" for i in range(5)])
    _fake_shapenet(root, "02876657", ["b1", "b0", "b2"])
    folder = tmp_path / "drills"
    (folder / "sub").mkdir(parents=True)
    for name in ["a.stl", "sub/a.ply", "my drill.obj", "b.OFF", ".hidden.obj"]:
        trimesh.creation.box((0.1, 0.2, 0.3)).export(folder / name, file_type=Path(name).suffix[1:].lower())
    (folder / "notes.txt").write_text("not a mesh")
    cfg = DataConfig(
        seed=7,
        categories=[
            CategoryConfig(name="mug", source="shapenet", models=4),
            CategoryConfig(name="bottle", source="shapenet", symmetry="y"),
            CategoryConfig(name="drill", source="folder", folder=folder, scale=(0.1, 0.3)),
            CategoryConfig(name="can", source="procedural", models=6, symmetry="y"),
        ],
        meshes=MeshConfig(shapenet_root=root, val_fraction=0.25),
    )
    models = list_models(cfg)
    assert models == list_models(cfg)  # deterministic
    by_cat = {c: [m for m in models if m.category == c] for c in ("mug", "bottle", "drill", "can")}
    assert [m.key for m in by_cat["mug"]] == [f"mug-sn-m{i:02d}" for i in range(4)]  # sorted, capped
    assert [m.key for m in by_cat["bottle"]] == ["bottle-sn-b0", "bottle-sn-b1", "bottle-sn-b2"]
    assert all(m.path.name == "model_normalized.obj" and m.path.is_file() for m in by_cat["mug"])
    drills = by_cat["drill"]
    assert len(drills) == 4 and all(m.source == "folder" and m.seed is None for m in drills)
    assert {m.path.name for m in drills} == {"a.stl", "a.ply", "my drill.obj", "b.OFF"}
    cans = by_cat["can"]
    assert [m.key for m in cans] == [f"can-proc-{i:04d}" for i in range(6)]
    assert all(m.path is None and isinstance(m.seed, int) and m.seed >= 0 for m in cans)
    assert len({m.seed for m in cans}) == 6
    assert cans[2].seed == procedural_seed(7, "can", 2)

    keys = [m.key for m in models]
    assert len(set(keys)) == len(keys)
    assert all(set(k) <= KEY_OK and "/" not in k for k in keys)
    # Two files with stem 'a' get distinct hashed keys; the space is sanitised.
    a_keys = sorted(m.key for m in drills if m.path.stem == "a")
    assert len(a_keys) == 2 and all(k.startswith("drill-a-") for k in a_keys)
    assert any(k.startswith("drill-my_drill-") for k in keys)

    for ms in by_cat.values():
        val = [m for m in ms if m.split == "val"]
        assert 1 <= len(val) <= len(ms) - 1
    assert sum(m.split == "val" for m in cans) == round(0.25 * 6)
    assert split_models(models, "test") == split_models(models, "val")
    assert set(split_models(models, "train")) | set(split_models(models, "val")) == set(models)
    assert not set(split_models(models, "train")) & set(split_models(models, "val"))
    with pytest.raises(ValueError, match="split"):
        split_models(models, "holdout")

    # Another seed: same instances, different procedural seeds.
    other = list_models(cfg.model_copy(update={"seed": 8}))
    assert [m.key for m in other] == keys
    assert [m.seed for m in other if m.category == "can"] != [m.seed for m in cans]

    # Every listed file mesh loads into the canonical frame.
    cats = {c.name: c for c in cfg.categories}
    for m in models:
        if m.source != "procedural":
            _assert_canonical(load_canonical(m, cats[m.category], cfg.meshes), centred=m.category != "mug")


def test_procedural_seed_stable_values():
    # Pinned values: must not change across processes, runs or platforms.
    s = [procedural_seed(0, "bottle", i) for i in range(3)]
    assert s == [procedural_seed(0, "bottle", i) for i in range(3)]
    assert len(set(s)) == 3 and procedural_seed(0, "bowl", 0) != s[0]
    assert procedural_seed(-1, "bottle", 0) == procedural_seed(2**64 - 1, "bottle", 0)
    import subprocess
    import sys

    code = "from datagen.sources import procedural_seed as p; print(p(0, 'bottle', 0), p(0, 'bottle', 1))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1],
                         env={**os.environ, "PYTHONHASHSEED": "123"}).stdout.split()
    assert [int(x) for x in out] == s[:2]


def test_split_assignment_properties():
    for n in range(0, 30):
        for frac in (0.0, 0.1, 0.25, 0.5, 0.9):
            a = split_assignment(n, frac, 3, "mug")
            assert a == split_assignment(n, frac, 3, "mug") and len(a) == n
            n_val = a.count("val")
            if n < 2 or frac == 0:
                assert n_val == 0
            else:
                assert n_val == min(max(round(frac * n), 1), n - 1)
    picks = {tuple(split_assignment(20, 0.25, s, "mug")) for s in range(5)}
    assert len(picks) > 1  # the permutation depends on the seed


def test_list_models_missing_sources(tmp_path):
    root = tmp_path / "sn"
    cfg = DataConfig(categories=[CategoryConfig(name="mug", source="shapenet")],
                     meshes=MeshConfig(shapenet_root=root))
    with pytest.raises(FileNotFoundError, match=str(root)):
        list_models(cfg)
    root.mkdir()
    with pytest.raises(FileNotFoundError, match="03797390"):
        list_models(cfg)
    cfg = DataConfig(categories=[CategoryConfig(name="mug", source="shapenet")])
    with pytest.raises(ValueError, match="shapenet_root"):
        list_models(cfg)
    missing = tmp_path / "nowhere"
    cfg = DataConfig(categories=[CategoryConfig(name="drill", source="folder", folder=missing, scale=(0.1, 0.2))])
    with pytest.raises(FileNotFoundError, match=str(missing)):
        list_models(cfg)
    (tmp_path / "emptyfolder").mkdir()
    cfg = DataConfig(categories=[CategoryConfig(name="drill", source="folder", folder=tmp_path / "emptyfolder",
                                                scale=(0.1, 0.2))])
    with pytest.raises(FileNotFoundError, match="no mesh files"):
        list_models(cfg)


def test_load_canonical_rejects_category_mismatch(tmp_path):
    path = tmp_path / "box.ply"
    trimesh.creation.box().export(path)
    with pytest.raises(ValueError, match="category"):
        load_canonical(_spec(path, "mug"), _cat("thing"), MeshConfig())


# ----------------------------------------------------------------------------- procedural path

def test_procedural_path_with_stub_generator(monkeypatch):
    """load_canonical's procedural branch against a stand-in for datagen.procedural."""
    import sys
    import types

    calls = []

    def procedural_mesh(category: str, seed: int) -> trimesh.Trimesh:
        calls.append((category, seed))
        if seed == 1:
            raise RuntimeError("boom")
        ext = np.array([0.3, 0.8, 0.3]) if seed == 0 else np.array([3.0, 1.0, 1.0])  # seed 2: too big
        return trimesh.creation.box(ext / np.linalg.norm(ext) * (1 if seed == 0 else 2))

    monkeypatch.setitem(sys.modules, "datagen.procedural", types.SimpleNamespace(procedural_mesh=procedural_mesh))
    cat = CategoryConfig(name="bottle", symmetry="y")
    spec = lambda s: ModelSpec(f"bottle-proc-{s:04d}", "bottle", "procedural", None, s, "train")  # noqa: E731
    mesh = load_canonical(spec(0), cat, MeshConfig(), cache_dir=None)
    _assert_canonical(mesh)
    assert calls == [("bottle", 0)]
    with pytest.raises(BadMeshError, match="procedural generation failed.*boom"):
        load_canonical(spec(1), cat, MeshConfig())
    with pytest.raises(BadMeshError, match=r"leaves \[-0.5, 0.5\]"):
        load_canonical(spec(2), cat, MeshConfig())


def test_procedural_models_load():
    cfg = DataConfig(seed=1, categories=[CategoryConfig(name="bottle", symmetry="y", models=2),
                                         CategoryConfig(name="mug", models=2)])
    cats = {c.name: c for c in cfg.categories}
    for m in list_models(cfg):
        mesh = load_canonical(m, cats[m.category], cfg.meshes, cache_dir=None)
        assert np.abs(mesh.vertices).max() <= 0.5 + 1e-6 and len(mesh.faces) > 0
        assert abs(np.linalg.norm(2 * np.abs(mesh.vertices).max(0)) - 1.0) < 1e-6  # unit NOCS size diagonal
        assert mesh.is_watertight
        again = load_canonical(m, cats[m.category], cfg.meshes, cache_dir=None)
        np.testing.assert_array_equal(mesh.vertices, again.vertices)


# ----------------------------------------------------------------------------- sampling / helpers


def _surface_distance(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    """Exact point-to-surface distance (n,), brute force over all faces.

    trimesh.proximity.closest_point would need the optional rtree package, which the
    project does not depend on; trimesh.triangles.closest_point is the same per-pair math.
    """
    tri = mesh.triangles  # (F,3,3)
    n, f = len(pts), len(tri)
    closest = trimesh.triangles.closest_point(np.tile(tri, (n, 1, 1)), np.repeat(pts.astype(np.float64), f, axis=0))
    d = np.linalg.norm(closest - np.repeat(pts.astype(np.float64), f, axis=0), axis=1)
    return d.reshape(n, f).min(axis=1)


def test_sample_surface_points_curved_surface():
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.4)  # 80 faces
    pts = sample_surface_points(mesh, 500, seed=np.random.default_rng(3))
    assert _surface_distance(mesh, pts).max() < 1e-6
    # Off-surface points are detected by the same measure (the check is not vacuous).
    assert _surface_distance(mesh, pts * 0.9).min() > 1e-3


def test_sample_surface_points_on_surface_and_deterministic():
    mesh = trimesh.creation.box((0.2, 0.5, 0.1))
    mesh.apply_translation([0.1, 0, 0])
    pts = sample_surface_points(mesh, 2000, seed=5)
    assert pts.shape == (2000, 3) and pts.dtype == np.float32
    assert _surface_distance(mesh, pts).max() < 1e-6
    np.testing.assert_array_equal(pts, sample_surface_points(mesh, 2000, seed=5))
    assert not np.array_equal(pts, sample_surface_points(mesh, 2000, seed=6))
    # Area-uniform: the two 0.2x0.5 faces hold 0.1/0.17 of the area (all six: 2*(0.1+0.02+0.05)).
    top_bottom = np.isclose(np.abs(pts[:, 2]), 0.05, atol=1e-6).mean()
    assert top_bottom == pytest.approx(0.1 / 0.17, abs=0.04)
    assert sample_surface_points(mesh, 0, seed=0).shape == (0, 3)
    with pytest.raises(ValueError):
        sample_surface_points(mesh, -1, seed=0)


def test_double_sided():
    v = np.zeros((3, 3))
    f = np.array([[0, 1, 2]])
    v2, f2 = double_sided(v, f)
    assert v2.shape == (3, 3)
    np.testing.assert_array_equal(f2, [[0, 1, 2], [2, 1, 0]])
    box = trimesh.creation.box()
    _, fb = double_sided(box.vertices, box.faces)
    assert fb.shape == (24, 3)
    with pytest.raises(ValueError):
        double_sided(v, np.array([0, 1, 2]))


def test_obj_with_missing_texture_still_loads(tmp_path):
    # ShapeNet OBJs reference ../images/*.jpg that are often absent; geometry must still load.
    (tmp_path / "m.mtl").write_text("newmtl m1\nmap_Kd ../images/missing.jpg\n")
    (tmp_path / "m.obj").write_text(
        "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nusemtl m1\n"
        "f 1/1 2/1 3/1\nf 1/1 2/1 4/1\nf 1/1 3/1 4/1\nf 2/1 3/1 4/1\n"
    )
    mesh = _load(tmp_path / "m.obj")
    _assert_canonical(mesh)
    assert len(mesh.faces) == 4
