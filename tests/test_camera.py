"""drpose/camera.py: camera files (drpose YAML, ROS camera_info, librealsense JSON), their errors,
and undistortion before back-projection (also through PoseEstimator)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from drpose.camera import Camera, CameraError, backproject_pixels, read_camera, undistort_pixels  # noqa: E402
from drpose.geometry import backproject  # noqa: E402

DIST5 = [-0.28, 0.09, 0.0012, -0.0008, -0.015]  # a webcam-like lens, OpenCV order k1 k2 p1 p2 k3

ROS_YAML = """image_width: 640
image_height: 480
camera_name: head_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [600.5, 0, 318.25, 0, 601.0, 242.5, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.09, 0.0012, -0.0008, -0.015]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [600.5, 0, 318.25, 0, 0, 601.0, 242.5, 0, 0, 0, 1, 0]
"""

ROS2_ECHO = """header:
  stamp:
    sec: 17
    nanosec: 5
  frame_id: camera_color_optical_frame
height: 720
width: 1280
distortion_model: plumb_bob
d:
- 0.0
- 0.0
- 0.0
- 0.0
- 0.0
k:
- 910.0
- 0.0
- 640.5
- 0.0
- 909.0
- 360.25
- 0.0
- 0.0
- 1.0
r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
p: [910.0, 0.0, 640.5, 0.0, 0.0, 909.0, 360.25, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
---
"""

RS_JSON = {"width": 1280, "height": 720, "ppx": 641.2, "ppy": 362.9, "fx": 912.4, "fy": 911.8,
           "model": "distortion.inverse_brown_conrady", "coeffs": [0.1, -0.2, 0.001, 0.002, 0.05],
           "depth_scale": 0.00025}


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_drpose_yaml(tmp_path):
    p = _write(tmp_path, "cam.yaml", "width: 640\nheight: 480\nfx: 600\nfy: 601\ncx: 319.5\ncy: 239.5\n"
                                     "depth_scale: 0.001\ndistortion:\n  model: opencv\n"
                                     f"  coefficients: {DIST5}\n")
    c = read_camera(p)
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.depth_scale) == (640, 480, 600, 601, 319.5, 239.5, 0.001)
    assert c.distortion.model == "opencv" and c.distortion.coefficients == tuple(DIST5) and c.source == str(p)
    np.testing.assert_array_equal(c.K, [[600, 0, 319.5], [0, 601, 239.5], [0, 0, 1]])
    # all-zero coefficients are no distortion, so the undistorted rule is the plain one exactly
    p0 = _write(tmp_path, "cam0.yaml", p.read_text().replace(str(DIST5), "[0, 0, 0, 0, 0]"))
    assert read_camera(p0).distortion is None


def _doc_yaml_blocks(doc: str) -> list[str]:
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / doc).read_text()
    return [b for lang, b in re.findall(r"```(\w*)\n(.*?)```", text, re.S) if lang == "yaml"]


def test_the_docs_camera_files_parse_as_shown(tmp_path):
    """docs/inference.md's drpose and ROS examples and docs/real-data.md's REAL275 camera, copied
    into files, read back with the numbers the docs print."""
    drpose, ros = _doc_yaml_blocks("inference.md")
    c = read_camera(_write(tmp_path, "doc.yaml", drpose))
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.depth_scale) == (640, 480, 591.0125, 590.16775, 322.525,
                                                                         244.11084, 0.001)
    assert c.distortion.model == "opencv" and c.distortion.coefficients == (0.05, -0.1, 0.0, 0.0, 0.02)
    r = read_camera(_write(tmp_path, "ros.yaml", ros))
    assert (r.width, r.height, r.fx, r.fy, r.cx, r.cy, r.depth_scale) == (640, 480, 600.5, 601.0, 318.25, 242.5, None)
    assert r.distortion.model == "opencv" and r.distortion.coefficients == tuple(DIST5)
    (real,) = _doc_yaml_blocks("real-data.md")
    n = read_camera(_write(tmp_path, "real275.yaml", real))
    assert (n.fx, n.cx, n.depth_scale, n.distortion) == (591.0125, 322.525, 0.001, None)


def test_ros_camera_info_yaml_and_message(tmp_path):
    c = read_camera(_write(tmp_path, "head_camera.yaml", ROS_YAML))
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (640, 480, 600.5, 601.0, 318.25, 242.5)
    assert c.depth_scale is None and c.distortion.model == "opencv" and c.distortion.coefficients == tuple(DIST5)
    fish = read_camera(_write(tmp_path, "fish.yaml", ROS_YAML.replace("plumb_bob", "equidistant").replace(
        "cols: 5\n  data: [-0.28, 0.09, 0.0012, -0.0008, -0.015]", "cols: 4\n  data: [0.1, 0.01, -0.002, 0.0003]")))
    assert fish.distortion.model == "fisheye" and len(fish.distortion.coefficients) == 4
    # `ros2 topic echo --once .../camera_info`: lower-case k/d and a trailing '---'
    m = read_camera(_write(tmp_path, "echo.yaml", ROS2_ECHO))
    assert (m.width, m.height, m.fx, m.fy, m.cx, m.cy) == (1280, 720, 910.0, 909.0, 640.5, 360.25)
    assert m.distortion is None  # zero D: nothing to undo


def test_librealsense_json(tmp_path):
    c = read_camera(_write(tmp_path, "color.json", json.dumps(RS_JSON)))
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.depth_scale) == (1280, 720, 912.4, 911.8, 641.2, 362.9,
                                                                         0.00025)
    # librealsense deprojects inverse and plain Brown-Conrady alike: OpenCV's pinhole model
    assert c.distortion.model == "opencv" and c.distortion.coefficients == tuple(RS_JSON["coeffs"])
    for model in (4, "Brown Conrady", "RS2_DISTORTION_BROWN_CONRADY"):  # enum value, rs2_distortion_to_string, C name
        assert read_camera(_write(tmp_path, "c.json", json.dumps({**RS_JSON, "model": model}))).distortion.model == \
            "opencv"
    kb = read_camera(_write(tmp_path, "t265.json", json.dumps({**RS_JSON, "model": "Kannala Brandt4"})))
    assert kb.distortion.model == "fisheye" and kb.distortion.coefficients == tuple(RS_JSON["coeffs"][:4])
    depth = read_camera(_write(tmp_path, "depth.json", json.dumps({**RS_JSON, "model": "distortion.brown_conrady",
                                                                    "coeffs": [0, 0, 0, 0, 0]})))
    assert depth.distortion is None
    # all-zero coefficients are no distortion even for a model librealsense cannot deproject
    zero = read_camera(_write(tmp_path, "z.json", json.dumps({**RS_JSON, "model": "distortion.modified_brown_conrady",
                                                                "coeffs": [0, 0, 0, 0, 0]})))
    assert zero.distortion is None


@pytest.mark.parametrize("name,text,expected", [
    ("m.yaml", "width: 640\nheight: 480\nfx: 600\nfy: 600\ncx: 320\ndepth_scale: 0.001\n",
     r"m\.yaml: cy: required key"),
    ("z.yaml", "width: 640\nheight: 480\nfx: 0\nfy: 600\ncx: 320\ncy: 240\ndepth_scale: 0.001\n",
     r"z\.yaml: fx: Input should be greater than 0"),
    ("s.yaml", "width: 640\nheight: 480\nfx: 600\nfy: 600\ncx: 320\ncy: 240\ndepth_scale: -1\n",
     r"s\.yaml: depth_scale: Input should be greater than 0"),
    ("k.yaml", "width: 640\nheight: 480\nfx: 600\nfy: 600\ncx: 320\ncy: 240\ndepth_scale: 0.001\nfocal: 3\n",
     r"k\.yaml: focal: unknown key"),
    ("o.yaml", "width: 640\nheight: 480\nfx: 600\nfy: 600\ncx: 700\ncy: 240\ndepth_scale: 0.001\n",
     r"o\.yaml: cx: principal point 700 lies outside the 640-pixel-wide image"),
    ("d.yaml", "width: 640\nheight: 480\nfx: 600\nfy: 600\ncx: 320\ncy: 240\ndepth_scale: 0.001\n"
               "distortion: {model: kannala, coefficients: [0.1, 0, 0, 0]}\n",
     r"d\.yaml: distortion: unknown distortion model 'kannala' \(known: opencv, fisheye\)"),
    ("n.yaml", "width: 640\nheight: 480\nfx: 600\nfy: 600\ncx: 320\ncy: 240\ndepth_scale: 0.001\n"
               "distortion: {model: opencv, coefficients: [0.1, 0.2, 0.3]}\n",
     r"n\.yaml: distortion: the opencv model takes 4 or 5 or 8 or 12 or 14 coefficients, got 3"),
    ("u.yaml", "resolution: [640, 480]\nfocal: 600\n", r"u\.yaml: unknown camera file layout \(keys: resolution, "
                                                       r"focal\); expected a drpose camera YAML"),
    ("l.yaml", "- 1\n- 2\n", r"l\.yaml: a camera file must hold a mapping, got list"),
    ("e.yaml", "# nothing yet\n", r"e\.yaml: the camera file is empty"),
    ("t.yaml", 'width: 640\nheight: 480\nfx: "600"\nfy: 600\ncx: 320\ncy: 240\ndepth_scale: 0.001\n',
     r"t\.yaml: fx: Input should be a valid number"),  # a quoted number is a typo, not a number
    ("b.yaml", "width: [640\n", r"b\.yaml: invalid YAML"),
    ("r.yaml", ROS_YAML.replace("plumb_bob", "fisheye_fov"),
     r"r\.yaml: distortion_model: unknown distortion model 'fisheye_fov' \(known: plumb_bob, rational_polynomial, "
     r"equidistant\)"),
    ("w.yaml", ROS_YAML.replace("image_width: 640", "image_width: 0"), r"w\.yaml: image_width: must be > 0, got 0"),
    ("q.yaml", ROS_YAML.replace("image_height: 480\n", ""), r"q\.yaml: missing 'image_height'"),
    ("p.yaml", ROS_YAML.replace("data: [600.5, 0, 318.25,", "data: [600.5, 2, 318.25,"),
     r"p\.yaml: camera_matrix: not a pinhole matrix"),
    ("f.json", json.dumps({**RS_JSON, "fx": -3}), r"f\.json: fx: must be > 0, got -3"),
    ("g.json", json.dumps({k: v for k, v in RS_JSON.items() if k != "ppy"}), r"g\.json: missing 'ppy'"),
    ("h.json", json.dumps({**RS_JSON, "model": "distortion.modified_brown_conrady"}),
     r"h\.json: model: modified_brown_conrady cannot be undistorted"),
    ("i.json", json.dumps({**RS_JSON, "model": "spline"}), r"i\.json: model: unknown distortion model 'spline'"),
    ("j.json", "{not json", r"j\.json: not valid JSON \(line 1"),
])
def test_bad_camera_files_name_the_file_and_field(tmp_path, name, text, expected):
    with pytest.raises(CameraError, match=expected):
        read_camera(_write(tmp_path, name, text))


def test_size_check_names_both_sizes():
    cam = Camera(640, 480, 600, 600, 319.5, 239.5, source="cam.yaml")
    cam.check_image((480, 640), "depth", "d.png")
    with pytest.raises(CameraError, match=r"^d\.png: depth is 1280x720 but the camera \(cam\.yaml\) is 640x480$"):
        cam.check_image((720, 1280), "depth", "d.png")


@pytest.mark.parametrize("model,coeffs", [("opencv", DIST5), ("opencv", DIST5[:4] + [0.01, 0.002, 0.0, 0.001]),
                                          ("fisheye", [0.08, -0.02, 0.004, -0.0005])])
def test_undistort_inverts_opencv_projection(model, coeffs):
    """Rays projected with OpenCV's distortion come back (to 1e-9) from their pixels."""
    from drpose.camera import Distortion

    cam = Camera(640, 480, 520.0, 521.0, 322.0, 238.5, distortion=Distortion(model, tuple(coeffs)))
    xy = np.random.default_rng(0).uniform(-0.55, 0.55, (500, 2))
    rays = np.concatenate([xy, np.ones((500, 1))], 1).reshape(-1, 1, 3)
    d = np.asarray(coeffs, np.float64)
    if model == "fisheye":
        uv = cv2.fisheye.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, d)[0]
    else:
        uv = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, d)[0]
    uv = uv.reshape(-1, 2)
    assert np.abs(uv - (xy * [cam.fx, cam.fy] + [cam.cx, cam.cy])).max() > 5  # the lens moves them by pixels
    np.testing.assert_allclose(undistort_pixels(uv, cam), xy, atol=1e-9)


def test_backproject_without_distortion_is_the_plain_rule():
    cam = Camera(8, 6, 5.0, 6.0, 3.5, 2.5)
    depth = torch.rand(6, 8, dtype=torch.float64) + 0.5
    pts, pix = backproject(depth, torch.from_numpy(cam.K))
    np.testing.assert_allclose(backproject_pixels(pix.numpy(), pts[:, 2].numpy(), cam), pts.numpy(), rtol=1e-12)


# ------------------------------------------------------------------------------- through the estimator
@pytest.fixture(scope="module")
def estimator(tmp_path_factory, one_thread):
    from test_estimator import make_run

    from drpose.estimator import PoseEstimator

    run = make_run(tmp_path_factory.mktemp("cam") / "run", ["can", "camera", "mug"], [])
    return PoseEstimator.from_run(run, device="cpu", max_source_points=1500)


def _distorted_sphere(cam: Camera, centre: np.ndarray, radius: float):
    """Depth (H, W), mask and NOCS map of a sphere seen through the lens: each pixel's true ray
    (OpenCV's undistortion, checked above against its projection) meets the sphere."""
    vv, uu = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    xy = undistort_pixels(np.stack([uu.ravel(), vv.ravel()], 1), cam)
    ray = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    b = ray @ centre
    a = (ray * ray).sum(1)
    disc = b * b - a * (centre @ centre - radius ** 2)
    hit = disc > 0
    s = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    pts = ray * s[:, None]
    depth = np.where(hit, pts[:, 2], 0.0).reshape(cam.height, cam.width)
    nocs = ((pts - centre) / (2 * radius) * hit[:, None]).reshape(cam.height, cam.width, 3)
    return depth, hit.reshape(cam.height, cam.width), nocs


def test_estimator_undoes_the_distortion(estimator):
    from drpose.camera import Distortion

    cam = Camera(160, 120, 130.0, 130.0, 79.5, 59.5, distortion=Distortion("opencv", (-0.35, 0.12, 0.0, 0.0, 0.0)),
                 source="lens.yaml")
    centre = np.array([0.15, -0.09, 0.6])  # off-centre, where the lens bends rays most
    depth, mask, nocs = _distorted_sphere(cam, centre, 0.07)
    assert mask.sum() > 500
    args = (depth, mask[None], nocs, [1], None)
    (r,) = estimator.estimate_from_nocs(*args, cam, sizes=[[1, 1, 1]], seed=0)
    assert r.ok and np.abs(r.t - centre).max() < 1e-6 and r.scale == pytest.approx(0.14, rel=1e-6)
    (plain,) = estimator.estimate_from_nocs(*args, cam.K, sizes=[[1, 1, 1]], seed=0)  # the lens ignored
    assert np.linalg.norm(plain.t - centre) > 0.003 and abs(plain.scale / 0.14 - 1) > 0.01
    # the networks' path takes the Camera too, and checks its size
    (e,) = estimator.estimate(depth, mask[None], [1], None, cam, seed=0)
    assert e.num_points == int(mask.sum())
    from drpose.estimator import EstimatorInputError

    with pytest.raises(EstimatorInputError, match=r"depth is 160x120 but the camera \(lens\.yaml\) is 320x240"):
        estimator.estimate(depth, mask[None], [1], None, Camera(320, 240, 130.0, 130.0, 159.5, 119.5,
                                                                 source="lens.yaml"))
    # estimate_rgbd checks the size before the segmenter runs (here there is none to run)
    with pytest.raises(EstimatorInputError, match=r"depth is 160x120 but the camera \(lens\.yaml\) is 320x240"):
        estimator.estimate_rgbd(None, depth, Camera(320, 240, 130.0, 130.0, 159.5, 119.5, source="lens.yaml"))
