"""Detected masks lose their table pixels (``evaluate.detected_mask_min_height``) and
``evaluate.detected_mask_erosion`` pixels of edge before the pose networks (docs/status.md,
"Detected masks and pose"): the filters, the estimator's use of them on the segmenter's masks
only, the inference spec and the config keys."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from drpose.estimator import EstimatorInputError, PoseEstimator
from drpose.inference import InferenceSpec
from drpose.models.segmentation import Detections
from drpose.segmenter import drop_table_pixels, erode_masks
from drpose.utils.config import ConfigError
from pipelines.config import PipelineConfig, load_pipeline_config
from pipelines.spec import inference_spec


def square(h=30, w=40, top=5, left=8, n=10) -> np.ndarray:
    m = np.zeros((1, h, w), bool)
    m[0, top:top + n, left:left + n] = True
    return m


def test_erosion_takes_the_edge_off_and_keeps_small_masks_whole():
    m = square()
    assert erode_masks(m, 0) is m or np.array_equal(erode_masks(m, 0), m)
    one, two = erode_masks(m, 1)[0], erode_masks(m, 2)[0]
    assert one.sum() == 64 and one[6:14, 9:17].all()  # 10x10 -> 8x8
    assert two.sum() == 36 and two[7:13, 10:16].all()  # -> 6x6
    tiny = square(n=4)  # 16 pixels, eroded by 2 nothing would be left: kept as it is
    assert np.array_equal(erode_masks(tiny, 2), tiny)
    # a mask cut by the frame's edge keeps the edge pixels (outside counts as inside)
    edge = square(top=0, left=0)
    assert erode_masks(edge, 1)[0][0, :9].all() and not erode_masks(edge, 1)[0][9].any()
    assert erode_masks(np.zeros((0, 4, 5), bool), 2).shape == (0, 4, 5)
    with pytest.raises(ValueError, match=r"masks must have shape \(N, H, W\)"):
        erode_masks(m[0], 1)


def test_estimate_rgbd_fits_on_eroded_masks_and_returns_the_segmenters():
    masks = np.concatenate([square(), square(top=15, left=25)])
    dets = Detections(masks, np.array([1, 2]), np.array([0.9, 0.8]))
    seen = {}

    def estimate(depth, m, ids, scores, K, seed=None):
        seen["masks"] = m
        return ["pose"] * len(ids)

    fake = SimpleNamespace(detected_mask_erosion=1, detected_mask_min_height=0.0, detect=lambda color, depth: dets,
                           estimate=estimate)
    fake.pose_masks = lambda m, d=None: PoseEstimator.pose_masks(fake, m, d)
    out, results = PoseEstimator.estimate_rgbd(fake, None, np.ones((30, 40)), np.eye(3))
    assert out is dets and np.array_equal(out.masks, masks) and results == ["pose", "pose"]
    assert np.array_equal(seen["masks"], erode_masks(masks, 1)) and seen["masks"].sum() == 128


def table_frame(h=60, w=80) -> np.ndarray:
    """Depth of a table plane seen at a slant (rows farther up are farther away), metres, with a
    10 x 10 pixel box standing 3 cm above it at rows 20-29, columns 30-39."""
    rows = np.arange(h, dtype=np.float64)[:, None]
    inv = 1.0 / 0.6 + 0.004 * (rows - h / 2)  # the plane's inverse depth is affine in the pixel
    depth = np.repeat(1.0 / inv, w, axis=1)
    depth[20:30, 30:40] -= 0.03
    return depth.astype(np.float32)


def test_table_pixels_leave_a_detected_mask():
    depth = table_frame()
    m = square(h=60, w=80, top=17, left=27, n=16)  # the box and a 3-pixel ring of table around it
    out = drop_table_pixels(m, depth, 0.004)
    assert out.sum() == 100 and out[0, 20:30, 30:40].all()
    assert np.array_equal(drop_table_pixels(m, depth, 0.0), m)  # 0: only holes would go
    holed = depth.copy()
    holed[20, 30] = 0.0
    assert drop_table_pixels(m, holed, 0.004).sum() == 99
    ring = square(h=60, w=80, top=40, left=5, n=5)  # all table: kept whole (under 16 pixels would remain)
    assert np.array_equal(drop_table_pixels(ring, depth, 0.004), ring)
    assert drop_table_pixels(np.zeros((0, 60, 80), bool), depth, 0.004).shape == (0, 60, 80)
    with pytest.raises(ValueError, match="differ in size"):
        drop_table_pixels(m, depth[:, :10], 0.004)


def test_pose_masks_drop_table_pixels_then_erode():
    depth = table_frame()
    m = square(h=60, w=80, top=17, left=27, n=16)
    fake = SimpleNamespace(detected_mask_erosion=1, detected_mask_min_height=0.004)
    out = PoseEstimator.pose_masks(fake, m, depth)
    assert out.sum() == 64 and out[0, 21:29, 31:39].all()  # the 10x10 box, eroded by one pixel
    with pytest.raises(EstimatorInputError, match="needs the frame's depth"):
        PoseEstimator.pose_masks(fake, m)


def test_spec_and_config_carry_the_erosion():
    cfg = PipelineConfig.model_validate({"name": "x", "evaluate": {"detected_mask_erosion": 3,
                                                                   "detected_mask_min_height": 0.004}})
    spec = inference_spec(cfg)
    assert spec.detected_mask_erosion == 3 and spec.detected_mask_min_height == 0.004
    # inference.json files written before the keys read as no erosion and no table filter
    old = spec.model_dump(mode="json")
    del old["detected_mask_erosion"], old["detected_mask_min_height"]
    assert InferenceSpec.model_validate(old).detected_mask_erosion == 0
    assert InferenceSpec.model_validate(old).detected_mask_min_height == 0.0
    with pytest.raises(EstimatorInputError, match="detected_mask_min_height must be in"):
        PoseEstimator(np.zeros((1, 8, 3), np.float32) + np.eye(8, 3, dtype=np.float32), ["a"], None, None, None,
                      detected_mask_min_height=0.2)
    with pytest.raises(EstimatorInputError, match="detected_mask_erosion must be an integer in"):
        PoseEstimator(np.zeros((1, 8, 3), np.float32) + np.eye(8, 3, dtype=np.float32), ["a"], None, None, None,
                      detected_mask_erosion=-1)


def test_config_rejects_a_bad_erosion(tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text("evaluate: {detected_mask_erosion: 17}\n")
    with pytest.raises(ConfigError, match=r"e\.yaml: evaluate\.detected_mask_erosion"):
        load_pipeline_config(p)
    p.write_text("evaluate: {detected_mask_min_height: -0.01}\n")
    with pytest.raises(ConfigError, match=r"e\.yaml: evaluate\.detected_mask_min_height"):
        load_pipeline_config(p)
