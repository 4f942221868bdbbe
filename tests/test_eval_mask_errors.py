"""drpose.eval.mask_errors: each GT outcome and detection kind on hand-made masks."""
from __future__ import annotations

import json

import numpy as np
import pytest

from drpose.eval.coco import CocoFormatError, encode_mask
from drpose.eval.mask_errors import (GT_OUTCOMES, detection_kinds, format_mask_errors, gt_outcomes, mask_errors,
                                     overlaps)

H, W = 40, 60


def box(y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def gt_obj(frames: list[list[tuple[np.ndarray, int]]]) -> dict:
    anns, n = [], 0
    for i, frame in enumerate(frames):
        for m, c in frame:
            n += 1
            anns.append({"id": n, "image_id": i, "category_id": c, "segmentation": encode_mask(m),
                         "area": float(m.sum()), "iscrowd": 0, "bbox": [0, 0, 1, 1]})
    return {"images": [{"id": i, "height": H, "width": W} for i in range(len(frames))],
            "categories": [{"id": 1, "name": "mug"}, {"id": 2, "name": "can"}], "annotations": anns}


def dets(items: list[tuple[int, np.ndarray, int, float]]) -> list[dict]:
    return [{"image_id": i, "category_id": c, "score": s, "segmentation": encode_mask(m)} for i, m, c, s in items]


def test_overlaps_from_iou_and_areas():
    d, g = box(0, 10, 0, 10), box(0, 10, 5, 15)  # 100 px each, 50 shared: IoU 1/3
    of_gt, of_det = overlaps(np.array([[1 / 3]]), np.array([100.0]), np.array([100.0]))
    assert of_gt[0, 0] == pytest.approx(0.5) and of_det[0, 0] == pytest.approx(0.5)
    of_gt, of_det = overlaps(np.zeros((1, 1)), np.array([0.0]), np.array([0.0]))  # empty masks: no NaN
    assert of_gt[0, 0] == 0 and of_det[0, 0] == 0
    assert (d & g).sum() == 50


def test_every_outcome_and_kind():
    a, b = box(0, 10, 0, 10), box(0, 10, 12, 22)   # frame 0: two GT side by side
    c = box(20, 30, 0, 10)                           # frame 0: a third GT
    e = box(20, 30, 30, 40)                          # frame 0: a GT nobody finds
    f = box(0, 20, 40, 60)                           # frame 1: GT found with the wrong name
    gt = gt_obj([[(a, 1), (b, 2), (c, 1), (e, 2)], [(f, 1)], []])
    res = dets([
        (0, a | b | box(0, 10, 10, 12), 1, 0.9),     # spans a and b: each half of it -> merged (IoU < 0.5)
        (0, box(20, 30, 0, 3), 1, 0.7),              # 30 of c's 100 px: located, poor mask
        (1, f, 2, 0.8),                              # right mask, wrong category
        (1, box(0, 5, 40, 45), 1, 0.6),              # inside f: a fragment
        (2, box(0, 10, 0, 10), 2, 0.3),              # a frame with no GT: background
    ])
    r = mask_errors(gt, res)
    got = {k: r["gt"][k]["n"] for k in GT_OUTCOMES}
    assert got == {"found": 0, "wrong_class": 1, "merged": 2, "poor_mask": 1, "missed": 1}
    assert r["gt_instances"] == 5 and r["detections"] == 5
    assert r["confusions"] == {"mug->can": 1}
    assert r["per_category"]["mug"] == {"found": 0, "wrong_class": 1, "merged": 1, "poor_mask": 1, "missed": 0}
    assert r["per_category"]["can"]["missed"] == 1
    un = r["unmatched"]  # all but the wrong-name one (IoU 1 with f) overlap no GT at IoU >= 0.5
    assert un["spanning"] == {"n": 1, "high_score": 1, "median_score": 0.9}  # the merging one
    assert un["inside_gt"]["n"] == 2 and un["inside_gt"]["high_score"] == 2  # the poor one, the fragment
    assert un["background"]["n"] == 1 and un["background"]["high_score"] == 0
    text = format_mask_errors(r)
    assert "merged 40.0 %" in text and "mug as can 1" in text and "4 of 5" in text


def test_found_beats_wrong_class_and_threshold():
    a = box(0, 10, 0, 10)
    gt = gt_obj([[(a, 1)]])
    r = mask_errors(gt, dets([(0, a, 2, 0.9), (0, box(0, 10, 0, 6), 1, 0.5)]))  # own name at IoU 0.6
    assert r["gt"]["found"]["n"] == 1 and r["confusions"] == {}
    r = mask_errors(gt, dets([(0, box(0, 10, 0, 6), 1, 0.5)]), t=0.75)
    assert r["gt"]["poor_mask"]["n"] == 1 and r["iou"] == 0.75


def test_pure_functions_agree_with_the_definitions():
    iou = np.array([[0.6, 0.0], [0.0, 0.2]])
    of_gt = np.array([[0.7, 0.0], [0.0, 0.3]])
    outs, given = gt_outcomes(iou, of_gt, np.array([2, 1]), np.array([1, 1]))
    assert outs == ["wrong_class", "poor_mask"] and given == [2, -1]
    assert gt_outcomes(np.zeros((0, 1)), np.zeros((0, 1)), np.zeros(0, int), np.array([1]))[0] == ["missed"]
    kinds = detection_kinds(np.array([[0.6, 0.0], [0.1, 0.1], [0.0, 0.0]]),
                            np.array([[0.9, 0.0], [0.3, 0.3], [0.0, 0.1]]))
    assert kinds == [None, "spanning", "background"]


def test_no_gt_and_bad_input(tmp_path):
    r = mask_errors(gt_obj([[]]), [])
    assert r["gt_instances"] == 0 and "no GT instances" in format_mask_errors(r)
    with pytest.raises(ValueError, match="IoU threshold"):
        mask_errors(gt_obj([[]]), [], t=0)
    bad = tmp_path / "dets.json"
    bad.write_text(json.dumps([{"image_id": 7, "category_id": 1, "score": 0.5,
                                "segmentation": encode_mask(box(0, 1, 0, 1))}]))
    with pytest.raises(CocoFormatError, match=r"dets.json\[0\]: image_id 7"):
        mask_errors(gt_obj([[]]), bad)
