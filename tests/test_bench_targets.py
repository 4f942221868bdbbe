"""The pure parts of benchmarks/bench_targets.py (issue 20's measurements of a trained run)."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import torch

from benchmarks.bench_targets import flip_table, lens_facing, per_sample_nocs_error, relative_rotation


def _sRT(R: np.ndarray, t, s: float = 0.2) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = s * R, t
    return m


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def test_lens_facing_follows_the_lens_axis_and_the_viewing_ray():
    t = [0.0, 0.0, 1.0]  # 1 m in front of the camera, which looks along +z
    # NOCS +x (the lens) turned to -z points at the camera; to +z away from it; sideways at 80° still faces
    poses = np.stack([_sRT(_rot_y(90), t), _sRT(_rot_y(-90), t), _sRT(_rot_y(80), t), _sRT(_rot_y(-80), t)])
    assert lens_facing(poses).tolist() == [True, False, True, False]
    # the scale of the sRT does not matter, the ray does: off to the side the lens pointing -x faces the camera
    side = _sRT(_rot_y(180), [1.0, 0.0, 0.1], s=3.0)
    assert lens_facing(side[None]).tolist() == [True]


def test_per_sample_nocs_error_ignores_padding():
    nocs = torch.zeros(2, 3, 3)
    gt = torch.zeros(2, 3, 3)
    gt[0, :, 0] = torch.tensor([0.1, 0.3, 5.0])  # row 2 of cloud 0 is padding
    gt[1, :, 1] = 0.2
    out = SimpleNamespace(nocs=nocs, source_mask=torch.tensor([[True, True, False], [True, True, True]]))
    assert torch.allclose(per_sample_nocs_error(out, gt), torch.tensor([0.2, 0.2]))


def _rot(axis, deg: float) -> np.ndarray:
    """Rodrigues: rotation of ``deg`` degrees about the unit vector ``axis``."""
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(deg)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def test_relative_rotation_recovers_angle_and_object_axis_also_at_180_degrees():
    gt_R = _rot([0.3, -1.0, 0.5], 70)  # any GT pose: the axis is reported in the object's own axes
    cases = [([1, 0, 0], 180.0), ([0, 1, 0], 90.0), ([0, 0, 1], 20.0), ([1, 1, 0], 179.5), ([0, 1, 1], 5.0)]
    pred = np.stack([_sRT(gt_R @ _rot(ax, d), [0, 0, 1], s=0.3) for ax, d in cases])
    gt = np.stack([_sRT(gt_R, [0, 0, 1], s=0.2)] * len(cases))
    deg, axis = relative_rotation(pred, gt)
    assert np.allclose(deg, [d for _, d in cases], atol=1e-6)
    for (ax, _), got in zip(cases, axis):
        want = np.asarray(ax, np.float64) / np.linalg.norm(ax)
        assert abs(abs(got @ want) - 1) < 1e-6  # the sign of a 180° axis is arbitrary


def test_flip_table_bins_errors_by_band_and_axis():
    deg = np.array([5.0, 20.0, 90.0, 178.0, 170.0, 60.0])
    axis = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0.7, 0.7, 0], [0, 1, 0]], np.float64)
    t = flip_table(deg, axis)
    assert (t["n"], t["over"]) == (6, 5)
    assert t["bands"]["10-45"] == {"x": 0, "y": 1, "z": 0, "oblique": 0}
    assert t["bands"]["45-135"] == {"x": 0, "y": 1, "z": 1, "oblique": 0}
    assert t["bands"]["135-180"] == {"x": 1, "y": 0, "z": 0, "oblique": 1}
    assert flip_table(np.zeros(0), np.zeros((0, 3)))["over"] == 0


def test_camera_errors_and_flips_read_the_gt_mask_predictions(tmp_path):
    import json

    from benchmarks.bench_targets import asymmetric_flips, camera_errors
    from drpose.eval.predictions import write_predictions

    ev = tmp_path / "evaluate"
    (ev / "gt_masks").mkdir(parents=True)
    (ev / "metrics.json").write_text(json.dumps({"categories": ["bottle", "camera", "laptop"]}))
    (ev / "gt_masks" / "metrics.json").write_text(json.dumps({"categories": ["bottle", "camera", "laptop"]}))
    t = [0.0, 0.0, 1.0]
    facing, away = _sRT(_rot_y(90), t), _sRT(_rot_y(-90), t)
    recs = [  # frame 0: a facing camera off by 180° about its lens axis and a laptop off by 3°;
        # frame 1: a camera seen from the back, off by 20° about its up axis
        {"frame": 0, "gt_class_ids": [2, 3], "gt_RTs": [facing, facing], "gt_scales": [[1, 1, 1]] * 2,
         "gt_handle_visibility": [1, 1], "pred_class_ids": [2, 3],
         "pred_RTs": [_sRT(_rot_y(90) @ _rot([1, 0, 0], 180), t), _sRT(_rot_y(93), t)],
         "pred_scales": [[1, 1, 1]] * 2, "pred_scores": [1, 1]},
        {"frame": 1, "gt_class_ids": [2], "gt_RTs": [away], "gt_scales": [[1, 1, 1]], "gt_handle_visibility": [1],
         "pred_class_ids": [2], "pred_RTs": [_sRT(_rot_y(-70), t)], "pred_scales": [[1, 1, 1]],
         "pred_scores": [1]},
    ]
    write_predictions(ev / "gt_masks" / "predictions.jsonl", recs)
    cam = camera_errors(ev)
    assert cam["lens_facing"]["n"] == 1 and cam["lens_away"]["n"] == 1
    assert abs(cam["lens_away"]["median_deg"] - 20) < 1e-6 and cam["lens_away"]["within_10deg"] == 0
    flips = asymmetric_flips(ev, ["camera", "laptop", "mug"])
    assert flips["camera"]["bands"]["135-180"]["x"] == 1 and flips["camera"]["bands"]["10-45"]["y"] == 1
    assert flips["laptop"] == {"n": 1, "over": 0, "bands": flips["laptop"]["bands"]} and "mug" not in flips
