"""NOCS file encodings (datagen.nocs_format): each quirk of the layout has its own test.

OpenCV reads PNGs as BGR; PIL (what we use) reads RGB. The NOCS/SPD loaders' formulas are
restated here on a BGR view (``rgb[..., ::-1]``) so the tests pin the channel mapping.
"""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import trimesh

from datagen.meshes import normalize_vertices
from datagen.nocs_format import (
    CAMERA_INVALID_DEPTH,
    MetaLine,
    NocsFormatError,
    canonical_normalization,
    decode_color,
    decode_coord,
    decode_depth,
    decode_mask,
    decompose_srt,
    encode_coord,
    encode_depth_camera,
    encode_depth_real,
    encode_mask,
    format_meta,
    load_trusted_pickle,
    mask_bbox,
    mirror_z,
    nocs_ids_to_ours,
    ours_to_nocs_ids,
    parse_meta,
    read_meta,
    read_png,
    read_points_txt,
    relabel_pose,
    write_obj,
    write_png,
    write_points_txt,
)
from drpose.geometry import random_rotation


def bgr(rgb: np.ndarray) -> np.ndarray:
    """What cv2.imread returns for an RGB PNG."""
    return rgb[..., ::-1]


# ----------------------------------------------------------------------------- depth


def test_camera_depth_is_256_g_plus_r_bgr_channels_1_and_2(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 65536, (6, 7)).astype(np.uint16)
    depth[depth == CAMERA_INVALID_DEPTH] = 0
    rgb = encode_depth_camera(depth)
    assert rgb.dtype == np.uint8 and rgb.shape == (6, 7, 3)
    # SPD's loader: depth16 = bgr[:, :, 1] * 256 + bgr[:, :, 2]
    b = bgr(rgb).astype(np.int64)
    assert np.array_equal(b[..., 1] * 256 + b[..., 2], depth)
    write_png(tmp_path / "d.png", rgb)
    assert np.array_equal(decode_depth(read_png(tmp_path / "d.png")), depth)
    # The third (blue) channel is not part of the value.
    noisy = rgb.copy()
    noisy[..., 2] = rng.integers(0, 256, (6, 7))
    assert np.array_equal(decode_depth(noisy), depth)


def test_camera_depth_32001_means_invalid():
    rgb = np.zeros((1, 3, 3), np.uint8)
    for j, d in enumerate((32001, 32000, 32002)):
        rgb[0, j, 0], rgb[0, j, 1] = d % 256, d // 256
    assert decode_depth(rgb).tolist() == [[0, 32000, 32002]]
    with pytest.raises(ValueError, match="32001"):
        encode_depth_camera(np.full((2, 2), 32001, np.uint16))


def test_real_depth_is_single_channel_uint16(tmp_path):
    depth = np.array([[0, 1, 500], [32001, 65535, 1234]], np.uint16)
    write_png(tmp_path / "d.png", encode_depth_real(depth))
    arr = read_png(tmp_path / "d.png")
    assert arr.dtype == np.uint16 and arr.ndim == 2
    # REAL has no 'invalid' code: 32001 stays 32001 (SPD applies the rule to CAMERA only).
    assert np.array_equal(decode_depth(arr), depth)
    with pytest.raises(NocsFormatError, match="8-bit single-channel"):
        decode_depth(np.zeros((2, 2), np.uint8), "x_depth.png")


# ----------------------------------------------------------------------------- mask


def test_mask_ids_in_bgr_channel_2_and_255_background(tmp_path):
    ids = np.array([[255, 1, 2], [7, 255, 254]], np.uint8)
    rgb = encode_mask(ids)
    assert np.array_equal(bgr(rgb)[..., 2], ids)  # NOCS: cv2.imread(mask)[:, :, 2]
    write_png(tmp_path / "m.png", rgb)
    assert np.array_equal(decode_mask(read_png(tmp_path / "m.png")), ids)
    # Only channel R (= BGR 2) carries the id.
    other = rgb.copy()
    other[..., 1:] = 9
    assert np.array_equal(decode_mask(other), ids)
    ours = nocs_ids_to_ours(ids)
    assert ours.tolist() == [[0, 1, 2], [7, 0, 254]]
    assert np.array_equal(ours_to_nocs_ids(ours), ids)


def test_mask_id_conflicts_are_errors():
    with pytest.raises(NocsFormatError, match="instance id 0"):
        nocs_ids_to_ours(np.array([[0, 255]], np.uint8), "a_mask.png")
    with pytest.raises(ValueError, match="255"):
        ours_to_nocs_ids(np.array([[0, 255]], np.uint8))


# ----------------------------------------------------------------------------- coord


def test_coord_z_is_stored_flipped(tmp_path):
    nocs = np.array([[[0.1, -0.2, 0.3], [-0.5, 0.5, -0.5]]], np.float32)
    mask = np.ones((1, 2), np.uint8)
    rgb = encode_coord(nocs, mask)
    # Stored blue = 255 (0.5 - z): the flip is applied on write ...
    assert rgb[0, 0].tolist() == [round(0.6 * 255), round(0.3 * 255), round(0.2 * 255)]
    assert rgb[0, 1].tolist() == [0, 255, 255]
    write_png(tmp_path / "c.png", rgb)
    got = decode_coord(read_png(tmp_path / "c.png"))
    assert np.abs(got - nocs).max() <= 0.5 / 255 + 1e-6
    # ... and undone on read exactly as the NOCS loader does.
    c = bgr(rgb)[..., (2, 1, 0)].astype(np.float32) / 255
    c[..., 2] = 1 - c[..., 2]
    assert np.allclose(got, c - 0.5)
    # Without the flip z would come back with the wrong sign.
    assert abs(float(rgb[0, 0, 2]) / 255 - 0.5 - 0.3) > 0.5


def test_coord_roundtrip_error_is_half_a_step_and_background_is_zero():
    rng = np.random.default_rng(1)
    nocs = rng.uniform(-0.5, 0.5, (20, 30, 3))
    mask = (rng.random((20, 30)) > 0.3).astype(np.uint8)
    enc = encode_coord(nocs, mask)
    assert np.all(enc[mask == 0] == 0)
    err = np.abs(decode_coord(enc) - nocs)[mask > 0]
    assert err.max() <= 0.5 / 255 + 1e-6
    with pytest.raises(NocsFormatError, match="8-bit 3-channel"):
        decode_coord(np.zeros((2, 2), np.uint8), "x_coord.png")


# ----------------------------------------------------------------------------- colour, files


def test_color_png_is_rgb(tmp_path):
    rgb = np.random.default_rng(2).integers(0, 256, (5, 4, 3)).astype(np.uint8)
    write_png(tmp_path / "c.png", rgb)
    assert np.array_equal(decode_color(read_png(tmp_path / "c.png")), rgb)
    grey = rgb[..., 0]
    assert np.array_equal(decode_color(grey), np.repeat(grey[..., None], 3, 2))


def test_bad_png_files_name_the_file(tmp_path):
    good = tmp_path / "good.png"
    write_png(good, np.random.default_rng(3).integers(0, 256, (40, 50, 3)).astype(np.uint8))
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(good.read_bytes()[:200])
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"this is not a png at all")
    for p, msg in ((trunc, "corrupt"), (garbage, "not a readable image"), (tmp_path / "none.png", "not found")):
        with pytest.raises(NocsFormatError, match=msg) as e:
            read_png(p)
        assert str(p) in str(e.value)


# ----------------------------------------------------------------------------- meta


def test_meta_camera_and_real_lines(tmp_path):
    text = "1 3 02942699 abc123\n2 0 03211117 distr\n\n5 6 mug_brown_starbucks_norm\n"
    lines = parse_meta(text)
    assert lines == [MetaLine(1, 3, "02942699", "abc123"), MetaLine(2, 0, "03211117", "distr"),
                     MetaLine(5, 6, None, "mug_brown_starbucks_norm")]
    assert parse_meta(format_meta(lines)) == lines
    (tmp_path / "0000_meta.txt").write_text(text)
    assert read_meta(tmp_path / "0000_meta.txt") == lines


@pytest.mark.parametrize("text, msg", [
    ("1 2\n", "2 fields"), ("a 2 x y\n", "integers"), ("1 7 x y\n", "class id 7"),
    ("255 1 x y\n", "instance id 255"), ("1 1 x y\n1 2 z w\n", "appears twice"), ("1 1 ../.. m\n", "plain name"),
])
def test_meta_malformed_lines_are_errors(tmp_path, text, msg):
    with pytest.raises(NocsFormatError, match=msg):
        parse_meta(text, tmp_path / "0000_meta.txt")
    (tmp_path / "b_meta.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(NocsFormatError, match="UTF-8"):
        read_meta(tmp_path / "b_meta.txt")


# ----------------------------------------------------------------------------- geometry


def off_axis_mug(radius=0.3, height=0.6, handle=(0.3, 0.45)) -> trimesh.Trimesh:
    """Body cylinder on the y axis plus a box handle toward +x; origin at its bbox centre (off-axis)."""
    body = trimesh.creation.cylinder(radius=radius, height=height, sections=64)
    body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # axis z -> y
    h = trimesh.creation.box(extents=[handle[1] - handle[0] + 0.05, 0.3, 0.06])
    h.apply_translation([(handle[0] + handle[1]) / 2, 0, 0])
    mesh = trimesh.util.concatenate([body, h])
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    return mesh


def test_mug_recentring_puts_origin_on_body_axis():
    mesh = off_axis_mug()
    v = np.asarray(mesh.vertices)
    lo, hi = v.min(0), v.max(0)
    T0, s0 = canonical_normalization(v, mug=True)
    assert T0[0] == pytest.approx((lo[2] - hi[2]) / 2 - lo[0])  # SPD's x shift (bbox already centred)
    assert abs(T0[0]) > 0.05  # the input really was off-axis
    q = s0 * (v + T0)
    body = q[q[:, 0] < 0.2 * s0]  # body vertices (the handle lies at x > 0.3 before scaling)
    # The cap vertices (rims and the two cap centres, all at |y| = max): picked by value, not by
    # argsort, whose order among these ties depends on numpy's SIMD sort kernel.
    cap = body[np.isclose(np.abs(body[:, 1]), np.abs(body[:, 1]).max(), atol=1e-9)]
    r = np.hypot(cap[:, 0], cap[:, 2])
    on_axis = r < 1e-6
    assert on_axis.sum() == 2 and (~on_axis).sum() > 64  # both cap centres, most of both rims
    assert np.allclose(r[~on_axis], 0.3 * s0, atol=1e-6)  # rims centred on the y axis
    assert np.linalg.norm(2 * np.abs(q).max(0)) == pytest.approx(1.0)
    assert np.allclose(q, normalize_vertices(v, mug_body_axis=True))
    # Non-mugs: bbox centre and unit diagonal, same as the mesh normaliser.
    w = np.random.default_rng(4).normal(size=(50, 3)) * [0.2, 0.5, 0.1] + [0.3, -0.1, 0.05]
    T, s = canonical_normalization(w)
    assert np.allclose(s * (w + T), normalize_vertices(w))


def test_relabel_pose_keeps_camera_points():
    rng = np.random.default_rng(5)
    p = rng.uniform(-0.5, 0.5, (30, 3))
    R = random_rotation(1, generator=torch.Generator().manual_seed(0))[0].double().numpy()
    s, t = 0.2, np.array([0.05, -0.02, 0.7])
    T0, s0 = np.array([-0.07, 0.01, 0.0]), 1.12
    s2, t2 = relabel_pose(s, R, t, T0, s0)
    q = s0 * (p + T0)
    assert np.allclose(s * p @ R.T + t, s2 * q @ R.T + t2)
    assert s2 == pytest.approx(s / s0)


def test_mirror_z_keeps_faces_outward():
    box = trimesh.creation.box(extents=[1, 2, 3])
    box.apply_translation([0, 0, 0.4])
    v, f = mirror_z(box.vertices, box.faces)
    m = trimesh.Trimesh(v, f, process=False)
    assert m.volume == pytest.approx(6.0)  # positive: winding still outward
    assert np.allclose(m.bounds[:, 2], [-1.9, 1.1])


def test_mask_bbox_is_exclusive_on_the_max_side():
    sel = np.zeros((10, 12), bool)
    sel[2:5, 3:9] = True
    assert mask_bbox(sel) == (2, 3, 5, 9)


def test_model_files_roundtrip(tmp_path):
    pts = np.random.default_rng(6).uniform(-0.5, 0.5, (100, 3)).astype(np.float32)
    write_points_txt(tmp_path / "points.txt", pts)
    assert np.array_equal(read_points_txt(tmp_path / "points.txt").astype(np.float32), pts)
    box = trimesh.creation.box()
    write_obj(tmp_path / "model.obj", box.vertices, box.faces)
    back = trimesh.load(tmp_path / "model.obj", process=False)
    assert np.allclose(back.vertices, box.vertices) and np.array_equal(back.faces, box.faces)
    (tmp_path / "bad.txt").write_text("1 2\n3 4\n")
    with pytest.raises(NocsFormatError, match="P x 3"):
        read_points_txt(tmp_path / "bad.txt")


# ----------------------------------------------------------------------------- pickles, GT


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def test_pickles_need_the_trust_flag_and_hold_only_arrays(tmp_path):
    good = tmp_path / "gt.pkl"
    good.write_bytes(pickle.dumps({"gt_RTs": np.eye(4)[None], "gt_class_ids": np.array([1]), "name": "x"}))
    with pytest.raises(PermissionError, match="trust_pickles"):
        load_trusted_pickle(good, trust_pickles=False)
    d = load_trusted_pickle(good, trust_pickles=True)
    assert np.array_equal(d["gt_RTs"], np.eye(4)[None]) and d["name"] == "x"
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(NocsFormatError, match="not a numpy array type"):
        load_trusted_pickle(evil, trust_pickles=True)


def test_decompose_srt():
    R = random_rotation(1, generator=torch.Generator().manual_seed(3))[0].double().numpy()
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = 0.3 * R, [0.1, 0.2, 0.9]
    s, R2, t = decompose_srt(m.astype(np.float32))
    assert s == pytest.approx(0.3, rel=1e-6) and np.allclose(R2, R, atol=1e-6) and np.allclose(t, [0.1, 0.2, 0.9])
    m[:3, 2] *= -1
    with pytest.raises(ValueError, match="det"):
        decompose_srt(m)
