"""Procedural NOCS-category meshes (datagen.procedural): topology, canonical frame, realism."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from datagen.procedural import (
    NOCS_CATEGORIES,
    box_union,
    extrude_polygon,
    procedural_mesh,
    revolve_profile,
    sweep_tube,
    triangulate_polygon,
    zip_annulus,
)
from drpose.geometry import chamfer_distance

SPD_MEAN = Path(__file__).resolve().parents[2] / "shared/reference/spd_mean_shapes.npy"
SPD_ORDER = ("bottle", "bowl", "camera", "can", "laptop", "mug")
SEEDS = (0, 1, 2, 7, 123)
AXIAL = ("bottle", "bowl", "can")


@lru_cache(maxsize=None)
def _mesh(category: str, seed: int) -> trimesh.Trimesh:
    return procedural_mesh(category, seed)


def _extents(v: np.ndarray) -> np.ndarray:
    """NOCS size convention: 2 * max|p| per axis about the canonical origin."""
    return 2 * np.abs(v).max(axis=0)


# ----------------------------------------------------------------------------- per mesh


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("category", NOCS_CATEGORIES)
def test_closed_outward_unit_diagonal(category, seed):
    m = _mesh(category, seed)
    assert m.is_watertight, f"{category}/{seed}: open or non-manifold edges"
    assert m.is_winding_consistent
    assert m.volume > 0, "faces must wind outward (positive signed volume)"
    assert m.is_volume
    v = m.vertices
    assert np.abs(v).max() <= 0.5 + 1e-6
    # Unit diagonal of the origin-centred box (= the tight bbox except for mugs, see normalize_nocs).
    assert abs(np.linalg.norm(2 * np.abs(v).max(0)) - 1.0) < 1e-6
    if category != "mug":
        assert abs(np.linalg.norm(v.max(0) - v.min(0)) - 1.0) < 1e-6
    assert 500 <= len(m.faces) <= 6000, f"{len(m.faces)} faces"
    assert m.metadata["params"] and all(not isinstance(x, np.generic) for x in m.metadata["params"].values())


@pytest.mark.parametrize("category", NOCS_CATEGORIES)
def test_deterministic_and_seed_dependent(category):
    a, b = procedural_mesh(category, 5), procedural_mesh(category, 5)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert a.metadata["params"] == b.metadata["params"]
    c = procedural_mesh(category, 6)
    assert c.vertices.shape != a.vertices.shape or not np.allclose(c.vertices, a.vertices)
    assert c.metadata["params"] != a.metadata["params"]


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("category", AXIAL)
def test_axis_on_y_and_bbox_centred(category, seed):
    v = _mesh(category, seed).vertices
    lo, hi = v.min(0), v.max(0)
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-6)
    # round about y: the radius of the widest ring equals the x and z half extents
    assert abs(np.hypot(v[:, 0], v[:, 2]).max() - hi[0]) < 1e-6


@pytest.mark.parametrize("seed", SEEDS)
def test_mug_body_axis_and_handle(seed):
    v = _mesh("mug", seed).vertices
    assert abs(v[:, 1].min() + v[:, 1].max()) < 1e-6, "mug bbox is centred in y"
    band = v[np.abs(v[:, 1]) < 0.1]
    body = band[band[:, 0] < 0]
    # body axis at x = z = 0: the -x wall is as far out as the +-z walls
    assert abs(body[:, 0].min() + np.abs(band[:, 2]).max()) < 1e-6
    assert abs(v[:, 2].min() + v[:, 2].max()) < 1e-6
    # handle toward +x, well beyond the body radius (what datagen.nocs.handle_pixels relies on)
    assert v[:, 0].max() > np.abs(v[:, 2]).max() + 0.1
    assert -v[:, 0].min() < v[:, 0].max()


@pytest.mark.parametrize("seed", SEEDS)
def test_laptop_hinge_at_minus_x(seed):
    v = _mesh("laptop", seed).vertices
    np.testing.assert_allclose(v.min(0) + v.max(0), 0.0, atol=1e-6)
    top = v[v[:, 1] > v[:, 1].max() - 0.03]  # lid's far edge
    bottom = v[v[:, 1] < v[:, 1].min() + 0.02]  # base slab (its front edge is rounded)
    assert top[:, 0].mean() < 0, "lid must rise from the -x side"
    assert abs(bottom[:, 0].max() - v[:, 0].max()) < 1e-6, "keyboard base reaches the +x end"
    assert np.ptp(top[:, 2]) > 0.99 * np.ptp(v[:, 2]), "hinge/lid run along z"
    ext = np.ptp(v, axis=0)
    assert ext[2] > ext[1], "laptops are wider (z) than tall"


@pytest.mark.parametrize("seed", SEEDS)
def test_camera_lens_toward_plus_x(seed):
    v = _mesh("camera", seed).vertices
    np.testing.assert_allclose(v.min(0) + v.max(0), 0.0, atol=1e-6)
    front = v[v[:, 0] > v[:, 0].max() - 0.02]  # lens front ring
    back = v[v[:, 0] < v[:, 0].min() + 0.02]  # flat back of the body
    assert np.ptp(front[:, 2]) < 0.75 * np.ptp(back[:, 2])
    assert np.ptp(front[:, 1]) < 0.9 * np.ptp(back[:, 1])
    ext = np.ptp(v, axis=0)
    assert ext[2] == ext.max(), "camera body width runs along z"


CAMERA_TURN_SEEDS = range(96)
HALF_TURNS = {"lens axis (x)": np.diag([1.0, -1.0, -1.0]), "up axis (y)": np.diag([-1.0, 1.0, -1.0])}


def test_cameras_unlike_themselves_turned_half_round():
    """No camera fits itself turned 180 degrees about the lens axis (x) or the up axis (y).

    Distance: ``chamfer_distance(variant="l2")``, SPD's squared Chamfer distance: the mean squared
    nearest-neighbour distance from each set to the other, the two means SUMMED. Points: 2000
    surface samples (trimesh, seed 0) of the NOCS-frame mesh; the turned set is those samples
    rotated about the bbox centre (the origin). Scale: a symmetric shape reads ~6e-4 (sampling
    noise), the SPD prior's distance to camera instances is ~2.7e-3, laptops read >= 3.4e-2. The
    old box-with-lens cameras read 6e-4 to 1.1e-2 about x (most below 5e-3); these read >= 6e-3.
    """
    meshes = [_mesh("camera", s) for s in CAMERA_TURN_SEEDS]
    pts = np.stack([trimesh.sample.sample_surface(m, 2000, seed=0)[0] for m in meshes])  # (S,2000,3)
    for name, rot in HALF_TURNS.items():
        d = chamfer_distance(torch.from_numpy(pts), torch.from_numpy(pts @ rot.T), reduction="none").numpy()
        low = {s: f"{x:.2e}" for s, x in zip(CAMERA_TURN_SEEDS, d) if x < 5e-3}
        assert not low, f"cameras nearly symmetric about the {name}: {low}"
    # ... without giving up intra-class variation: proportions and parts still differ
    ext = np.array([np.ptp(m.vertices, axis=0) for m in meshes])  # (S,3), unit diagonal
    assert np.all(ext.std(axis=0) > 0.03) and np.all(np.ptp(ext, axis=0) > 0.12), ext.std(axis=0)
    params = [m.metadata["params"] for m in meshes]
    assert {(p["grip"], p["hump"]) for p in params} == {(g, h) for g in (True, False) for h in (True, False)}


def test_bad_input():
    with pytest.raises(ValueError, match="bottle, bowl, camera, can, laptop, mug"):
        procedural_mesh("teapot", 0)
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match="seed"):
            procedural_mesh("mug", seed)
    assert tuple(NOCS_CATEGORIES) == SPD_ORDER


# ----------------------------------------------------------------------------- realism


def test_mean_extents_match_spd_mean_shapes():
    if not SPD_MEAN.is_file():
        pytest.fail(f"reference file missing: {SPD_MEAN} (shared/reference/spd_mean_shapes.npy is required)")
    ref = np.load(SPD_MEAN).astype(np.float64)
    assert ref.shape == (6, 1024, 3)
    report = []
    for i, cat in enumerate(SPD_ORDER):
        # SPD's mean shapes are smoothed averages that shrink (their tight bbox diagonal is
        # 0.84-0.97, the thin mug handle loses most), so both sides are rescaled to a unit
        # diagonal of their 2 max|p| extents first: we compare proportions. Tolerance 0.06 per axis = ~0.015 from the 16-seed
        # sample (std of our extents <= 0.07, / sqrt(16)) x 3 plus ~0.015 for the mean shape's
        # own blur of rims, lips and handles.
        p = ref[i]
        target = _extents(p) / np.linalg.norm(_extents(p))
        ext = np.array([_extents(_mesh(cat, s).vertices) for s in range(16)])
        ext = ext / np.linalg.norm(ext, axis=1, keepdims=True)  # proportions, unit tight diagonal
        mean = ext.mean(axis=0)
        report.append(f"{cat}: mean {mean.round(3)} target {target.round(3)}")
        assert np.all(np.abs(mean - target) < 0.06), "\n".join(report)
        # real intra-class variation: extents spread across seeds
        assert ext.std(axis=0).max() > 0.02, f"{cat}: extents barely vary {ext.std(axis=0)}"
        assert len({tuple(e.round(4)) for e in ext}) == 16


def test_parameter_variation_covers_shape_features():
    def params(cat):
        return [procedural_mesh(cat, s).metadata["params"] for s in range(16)]

    mugs = params("mug")
    assert {p["handle"] for p in mugs} == {"round", "square"}
    laptops = [p["lid_angle_deg"] for p in params("laptop")]
    assert min(laptops) < 90 < max(laptops) and 70 <= min(laptops) and max(laptops) <= 130
    cams = params("camera")
    assert {p["grip"] for p in cams} == {True, False} and {p["hump"] for p in cams} == {True, False}
    assert {p["foot"] for p in params("bowl")} == {True, False}
    assert np.ptp([p["neck_length"] for p in params("bottle")]) > 0.05


# ----------------------------------------------------------------------------- helpers


def test_revolve_profile_cylinder():
    prof = np.array([[0, 0], [1, 0], [1, 2], [0, 2]], dtype=float)
    v, f = revolve_profile(prof, 64)
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.volume > 0
    # inscribed 64-gon prism: area 0.5 * n * sin(2 pi / n)
    # float64 volumes/areas summed over <= a few hundred unit-scale triangles: error ~1e-14
    assert abs(m.volume - 2 * 0.5 * 64 * np.sin(2 * np.pi / 64)) < 1e-9
    with pytest.raises(ValueError, match="axis"):
        revolve_profile(prof[:-1], 16)
    with pytest.raises(ValueError, match="profile"):
        revolve_profile(np.zeros((2, 2)), 16)


def test_triangulate_and_extrude_concave_polygon():
    poly = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]], dtype=float)  # L shape, area 5
    tri = triangulate_polygon(poly[::-1])
    a, b, c = poly[::-1][tri[:, 0]], poly[::-1][tri[:, 1]], poly[::-1][tri[:, 2]]
    areas = 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    assert np.all(areas > 0) and abs(areas.sum() - 5) < 1e-12
    v, f = extrude_polygon(poly, -1.0, 1.0, slices=3)
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and abs(m.volume - 10) < 1e-9
    with pytest.raises(ValueError, match="simple"):
        triangulate_polygon(np.array([[0, 0], [1, 1], [1, 0], [0, 1]], dtype=float))  # bow tie


def test_box_union_is_one_closed_solid():
    boxes = np.array([[[0, 0, 0], [2, 1, 1]], [[1.5, 0.2, 0.2], [2.5, 0.8, 0.6]], [[0.5, 1, 0.3], [1, 1.4, 0.7]]])
    v, q = box_union(boxes, (np.linspace(0, 2.5, 6), [], []))
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    m = trimesh.Trimesh(v, f, process=False)
    m.remove_unreferenced_vertices()
    vol = 2 * 1 * 1 + 0.5 * 0.6 * 0.4 + 0.5 * 0.4 * 0.4
    assert m.is_watertight and m.is_winding_consistent and abs(m.volume - vol) < 1e-9
    with pytest.raises(ValueError):
        box_union(np.array([[[0, 0, 0], [0, 1, 1]]]))


def test_zip_annulus_tiles_the_ring():
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    inner = 0.5 * np.stack([np.cos(t), np.sin(t)], 1)[::-1]  # clockwise on purpose
    outer = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
    tri = zip_annulus(outer, inner)
    pts = np.concatenate([outer, inner])
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    areas = 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    assert len(tri) == 44 and np.all(areas > 0)
    inner_area = 0.5 * 40 * 0.25 * np.sin(2 * np.pi / 40)
    assert abs(areas.sum() - (4 - inner_area)) < 1e-12


def test_sweep_tube_torus_section_winds_outward():
    s = np.linspace(0, np.pi, 30)
    pts = np.stack([np.cos(s), np.sin(s), 0 * s], 1)  # half circle, tangent (-sin, cos, 0)
    nrm = np.stack([-np.cos(s), -np.sin(s), 0 * s], 1)  # toward the centre: n x b = tangent
    bn = np.tile([0.0, 0.0, 1.0], (30, 1))
    v, f = sweep_tube(pts, nrm, bn, (0.2, 0.1), 16)
    assert v.shape == (30 * 16, 3) and f.shape == (2 * 29 * 16, 3)
    centre_of = np.repeat(pts, 16, axis=0)
    fc = v[f].mean(1)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, fc - centre_of[f[:, 0]]) > 0)
