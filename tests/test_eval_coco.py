"""COCO mask I/O and mask AP (pycocotools) against hand-derived numbers."""
from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from drpose.eval.coco import (
    CocoFormatError,
    DetFrame,
    GtFrame,
    coco_categories,
    coco_ground_truth,
    coco_results,
    decode_mask,
    encode_mask,
    encode_masks,
    mask_ap,
    write_coco,
)

# pycocotools' own decode warns under numpy 2 (its __array__ lacks a copy keyword); only these tests call it
pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")

NAMES = ["bottle", "bowl", "mug"]
H, W = 24, 30


def box_mask(y0, x0, y1, x1, h=H, w=W):
    """(h, w) bool, True on rows y0:y1, columns x0:x1."""
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def gt_frame(image_id, masks, cats):
    return GtFrame(image_id, H, W, f"{image_id}.png", np.stack(masks) if masks else np.zeros((0, H, W), bool),
                   np.asarray(cats, np.int64))


def det_frame(image_id, masks, cats, scores):
    return DetFrame(image_id, np.stack(masks) if masks else np.zeros((0, H, W), bool),
                    np.asarray(cats, np.int64), np.asarray(scores, float))


A, B, C = box_mask(0, 0, 10, 10), box_mask(12, 12, 22, 22), box_mask(0, 15, 8, 29)  # disjoint


def score(gt_frames, det_frames, names=NAMES):
    return mask_ap(coco_ground_truth(gt_frames, names), coco_results(det_frames))


# ----------------------------------------------------------------------------------------------
# RLE

@pytest.mark.parametrize("shape", [(1, 1), (7, 5), (13, 1), (1, 17), (31, 29), (64, 48), (480, 640)])
def test_rle_round_trip(shape):
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    h, w = shape
    blocks = box_mask(h // 4, w // 3, h - 1, w - 2, h, w) ^ box_mask(0, 0, h // 2, w // 2, h, w)  # long runs
    for mask in (rng.random(shape) < 0.4, np.zeros(shape, bool), np.ones(shape, bool), blocks):
        rle = encode_mask(mask)
        assert rle["size"] == list(shape) and isinstance(rle["counts"], str)
        json.dumps(rle)  # JSON-safe
        back = decode_mask(rle)
        assert back.dtype == bool and back.shape == shape
        np.testing.assert_array_equal(back, mask)
        # pycocotools reads it as the same mask and pixel count
        np.testing.assert_array_equal(mask_utils.decode({**rle, "counts": rle["counts"].encode()}), mask)
        assert int(mask_utils.area(rle)) == mask.sum()


def test_rle_batch_matches_single_and_accepts_01():
    rng = np.random.default_rng(0)
    masks = rng.random((4, 9, 11)) < 0.5
    assert encode_masks(masks) == [encode_mask(m) for m in masks]
    assert encode_mask(masks[0].astype(np.uint8)) == encode_mask(masks[0])
    assert encode_masks(np.zeros((0, 9, 11), bool)) == []


def test_rle_decode_uncompressed_and_bad_input():
    # uncompressed (column-major runs, starting with zeros): 2 zeros then 13 ones on 3 x 5
    m = decode_mask({"size": [3, 5], "counts": [2, 13]})
    assert m.sum() == 13 and not m[0, 0] and not m[1, 0] and m[2, 0]
    with pytest.raises(ValueError, match="add up to 10 pixels.*15"):
        decode_mask({"size": [3, 5], "counts": [2, 8]})
    with pytest.raises(ValueError, match="add up to"):
        decode_mask({"size": [3, 5], "counts": "3"})  # pycocotools itself would decode garbage
    with pytest.raises(ValueError, match="invalid character"):
        decode_mask({"size": [3, 5], "counts": "0 ?"})
    with pytest.raises(ValueError, match="size"):
        decode_mask({"size": [3], "counts": "0?"})
    with pytest.raises(ValueError, match="threshold probabilities"):
        encode_mask(np.full((3, 3), 0.7))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        encode_mask(np.zeros((2, 3, 3), bool))


# ----------------------------------------------------------------------------------------------
# GT / results objects

def test_ground_truth_object_and_empty_masks_dropped():
    empty = np.zeros((H, W), bool)
    gt = coco_ground_truth([gt_frame(7, [A, empty, B], [1, 2, 3]), gt_frame(9, [], [])], NAMES)
    assert gt["categories"] == coco_categories(NAMES)
    assert [c["id"] for c in gt["categories"]] == [1, 2, 3]
    assert gt["info"]["empty_masks_dropped"] == 1
    assert [im["id"] for im in gt["images"]] == [7, 9] and gt["images"][0]["height"] == H
    anns = gt["annotations"]
    assert [a["id"] for a in anns] == [1, 2] and [a["category_id"] for a in anns] == [1, 3]
    assert anns[0]["area"] == 100 and anns[0]["bbox"] == [0.0, 0.0, 10.0, 10.0]
    assert anns[1]["bbox"] == [12.0, 12.0, 10.0, 10.0] and anns[1]["iscrowd"] == 0
    np.testing.assert_array_equal(decode_mask(anns[1]["segmentation"]), B)


def test_ground_truth_bad_input():
    with pytest.raises(ValueError, match="category id 4 outside 1..3"):
        coco_ground_truth([gt_frame(1, [A], [4])], NAMES)
    with pytest.raises(ValueError, match="duplicate image_id 1"):
        coco_ground_truth([gt_frame(1, [A], [1]), gt_frame(1, [B], [1])], NAMES)
    with pytest.raises(ValueError, match="masks are"):
        coco_ground_truth([GtFrame(1, H + 1, W, "", A[None], np.array([1]))], NAMES)
    with pytest.raises(ValueError, match="duplicate category names"):
        coco_categories(["mug", "mug"])


def test_results_object():
    res = coco_results([det_frame(3, [A, B], [2, 1], [0.9, 0.25])])
    assert [r["category_id"] for r in res] == [2, 1] and [r["score"] for r in res] == [0.9, 0.25]
    assert res[1]["bbox"] == [12.0, 12.0, 10.0, 10.0] and res[0]["image_id"] == 3
    with pytest.raises(ValueError, match="scores"):
        coco_results([det_frame(3, [A], [1], [float("nan")])])


# ----------------------------------------------------------------------------------------------
# Mask AP

def test_perfect_detections():
    gts = [gt_frame(1, [A, B], [1, 2]), gt_frame(2, [C, A], [3, 3])]
    dets = [det_frame(1, [B, A], [2, 1], [0.8, 0.9]), det_frame(2, [A, C], [3, 3], [0.7, 0.6])]
    m = score(gts, dets)
    assert m["AP"] == pytest.approx(100) and m["AP50"] == pytest.approx(100) and m["AP75"] == pytest.approx(100)
    for name in NAMES:
        assert m["per_category"][name]["AP"] == pytest.approx(100)
    assert m["per_category"]["mug"]["gt"] == 2 and m["per_category"]["mug"]["detections"] == 2
    assert (m["images"], m["gt_instances"], m["detections"]) == (2, 4, 4)


def test_wrong_class_and_category_without_gt():
    # the bowl (B) is detected but labelled bottle, below the true bottle detection: bottle keeps
    # full recall before its false positive (AP 100), bowl finds nothing (AP 0); no mug GT -> None
    gts = [gt_frame(1, [A, B], [1, 2])]
    dets = [det_frame(1, [A, B], [1, 1], [0.9, 0.8])]
    m = score(gts, dets)
    pc = m["per_category"]
    assert pc["bottle"]["AP"] == pytest.approx(100) and pc["bottle"]["detections"] == 2
    assert pc["bowl"]["AP"] == 0 and pc["bowl"]["AP50"] == 0 and pc["bowl"]["detections"] == 0
    assert pc["mug"] == {"AP": None, "AP50": None, "AP75": None, "gt": 0, "detections": 0}
    assert m["AP"] == pytest.approx(50)  # mean over the categories with GT only


def test_missed_instance():
    # 2 GT, one found: precision 1 up to recall 1/2, nothing beyond. COCO samples the envelope at
    # the 101 recall points 0, 0.01, ..., 1: the 51 points 0..0.50 get 1, the 50 above get 0
    # -> AP = 51 / 101 (VOC all-points would say 0.5)
    m = score([gt_frame(1, [A, B], [2, 2])], [det_frame(1, [A], [2], [0.9])])
    expect = 100 * 51 / 101
    for k in ("AP", "AP50", "AP75"):
        assert m[k] == pytest.approx(expect) and m["per_category"]["bowl"][k] == pytest.approx(expect)


def test_false_positive_above_true_positive():
    # 1 GT, ranked FP, TP: precision 0, 1/2 at recall 0, 1. The envelope (max precision at any
    # recall >= r) is 1/2 at every r, so all 101 points are 1/2 -> AP50 = 50.
    m = score([gt_frame(1, [A], [1])], [det_frame(1, [C, A], [1, 1], [0.9, 0.5])])
    assert m["AP50"] == pytest.approx(50) and m["AP"] == pytest.approx(50)

    # 3 GT (A, B, C), ranked TP(A) 0.9, FP 0.8, TP(B) 0.7, TP(C) 0.6:
    #   precision 1, 1/2, 2/3, 3/4 at recall 1/3, 1/3, 2/3, 1
    #   envelope: 1 for r <= 1/3, 3/4 for 1/3 < r <= 1
    #   recall points 0.00..0.33 (34 of them) -> 1, points 0.34..1.00 (67) -> 3/4
    #   AP50 = (34 * 1 + 67 * 0.75) / 101 = 84.25 / 101 = 83.42 % (VOC all-points: 83.33 %)
    fp = box_mask(20, 0, 24, 8)  # disjoint from A, B, C
    gts = [gt_frame(1, [A, B, C], [3, 3, 3])]
    dets = [det_frame(1, [A, fp, B, C], [3, 3, 3, 3], [0.9, 0.8, 0.7, 0.6])]
    m = score(gts, dets)
    expect = 100 * (34 + 67 * 0.75) / 101
    assert m["AP50"] == pytest.approx(expect) and m["AP50"] < 100
    assert m["AP"] == pytest.approx(expect)  # exact masks: every IoU threshold alike
    # the same FP ranked last changes nothing
    dets = [det_frame(1, [A, fp, B, C], [3, 3, 3, 3], [0.9, 0.1, 0.7, 0.6])]
    assert score(gts, dets)["AP50"] == pytest.approx(100)


def test_iou_between_50_and_75():
    # detection = 8 x 8 inside the 10 x 10 GT: IoU 64/100 = 0.64, a match at IoU thresholds
    # 0.50, 0.55, 0.60 and not at 0.65..0.95 -> AP50 100, AP75 0, AP = 3/10 * 100
    inner = box_mask(1, 1, 9, 9)
    iou = mask_utils.iou([encode_mask(inner)], [encode_mask(A)], [0])
    assert iou[0, 0] == pytest.approx(0.64)
    m = score([gt_frame(1, [A], [2])], [det_frame(1, [inner], [2], [0.9])])
    assert m["AP50"] == pytest.approx(100) and m["AP75"] == 0 and m["AP"] == pytest.approx(30)


def test_empty_results(tmp_path):
    gt = coco_ground_truth([gt_frame(1, [A, B], [1, 2])], NAMES)
    for results in ([], coco_results([det_frame(1, [], [], [])])):
        m = mask_ap(gt, results)
        assert m["AP"] == 0 and m["AP50"] == 0 and m["AP75"] == 0 and m["detections"] == 0
        assert m["per_category"]["bottle"]["AP"] == 0 and m["per_category"]["bowl"]["AP75"] == 0
        assert m["per_category"]["mug"]["AP"] is None
    write_coco(tmp_path / "dets.json", [])
    assert mask_ap(gt, tmp_path / "dets.json")["AP"] == 0


def test_no_ground_truth_at_all():
    gt = coco_ground_truth([gt_frame(1, [], [])], NAMES)
    m = mask_ap(gt, coco_results([det_frame(1, [A], [1], [0.9])]))
    assert m["AP"] is None and all(v["AP"] is None for v in m["per_category"].values())
    assert m["per_category"]["bottle"]["detections"] == 1


def test_overall_matches_cocoeval_stats_and_is_silent(capsys):
    # a mixed case, scored by hand-driven COCOeval (summarize) and by mask_ap
    gts = [gt_frame(1, [A, B], [1, 2]), gt_frame(2, [C, B], [1, 3])]
    dets = [det_frame(1, [box_mask(1, 1, 9, 9), B, C], [1, 2, 2], [0.9, 0.4, 0.8]),
            det_frame(2, [box_mask(0, 15, 6, 29), A], [1, 1], [0.3, 0.95])]
    gt, res = coco_ground_truth(gts, NAMES), coco_results(dets)
    m = mask_ap(gt, res)
    assert capsys.readouterr().out == ""
    with contextlib.redirect_stdout(io.StringIO()):
        cg = COCO()
        cg.dataset = json.loads(json.dumps(gt))
        cg.createIndex()
        ev = COCOeval(cg, cg.loadRes(json.loads(json.dumps(res))), iouType="segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    assert [m["AP"], m["AP50"], m["AP75"]] == pytest.approx([100 * s for s in ev.stats[:3]])
    assert 0 < m["AP"] < 100
    # the caller's objects are not modified by the evaluation
    assert gt == coco_ground_truth(gts, NAMES) and res == coco_results(dets)


def test_files_round_trip_and_valid_coco(tmp_path):
    gts = [gt_frame(1, [A, B], [1, 2]), gt_frame(2, [C], [3])]
    dets = [det_frame(1, [box_mask(1, 1, 9, 9), C], [1, 2], [0.9, 0.8]),
            det_frame(2, [C, B], [3, 3], [0.2, 0.7])]
    gt, res = coco_ground_truth(gts, NAMES), coco_results(dets)
    write_coco(tmp_path / "gt.json", gt)
    write_coco(tmp_path / "dets.json", res)
    text = (tmp_path / "gt.json").read_text()
    assert "\n" not in text.strip() and "NaN" not in text  # compact
    from_files = mask_ap(tmp_path / "gt.json", str(tmp_path / "dets.json"), names=NAMES)
    assert from_files == mask_ap(gt, res)
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO(str(tmp_path / "gt.json"))  # pycocotools loads the file written here
        loaded = coco.loadRes(str(tmp_path / "dets.json"))
    assert sorted(coco.getImgIds()) == [1, 2] and sorted(coco.getCatIds()) == [1, 2, 3]
    assert len(coco.getAnnIds()) == 3 and len(loaded.getAnnIds()) == 4
    np.testing.assert_array_equal(coco.annToMask(coco.loadAnns(2)[0]), B)
    with pytest.raises(ValueError, match="NaN|Out of range"):
        write_coco(tmp_path / "bad.json", {"x": float("nan")})


def test_mask_ap_errors(tmp_path):
    gt = coco_ground_truth([gt_frame(1, [A], [1])], NAMES)
    with pytest.raises(ValueError, match="image_id 99"):
        mask_ap(gt, coco_results([det_frame(99, [A], [1], [0.9])]))
    with pytest.raises(ValueError, match="category_id 4"):
        mask_ap(gt, coco_results([det_frame(1, [A], [4], [0.9])]))
    small = coco_results([DetFrame(1, np.zeros((1, 5, 5), bool), np.array([1]), np.array([0.5]))])
    with pytest.raises(ValueError, match=r"mask size \[5, 5\]"):
        mask_ap(gt, small)
    with pytest.raises(ValueError, match="differ from names"):
        mask_ap(gt, [], names=["mug", "bowl", "bottle"])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CocoFormatError, match=r"bad\.json: not valid JSON"):
        mask_ap(bad, [])
    write_coco(tmp_path / "nocats.json", {"images": [], "annotations": []})
    with pytest.raises(CocoFormatError, match=r"nocats\.json: not COCO ground truth: missing 'categories'"):
        mask_ap(tmp_path / "nocats.json", [])
    write_coco(tmp_path / "gt.json", gt)
    write_coco(tmp_path / "dict.json", {"annotations": []})
    with pytest.raises(CocoFormatError, match=r"dict\.json: expected a list"):
        mask_ap(tmp_path / "gt.json", tmp_path / "dict.json")
    (tmp_path / "bin.json").write_bytes(b"\x89PNG")
    with pytest.raises(CocoFormatError, match="bin.json: not a text file"):
        mask_ap(tmp_path / "gt.json", tmp_path / "bin.json")
    with pytest.raises(CocoFormatError, match=r"results\[0\]: not a COCO mask detection: missing 'score'"):
        mask_ap(gt, [{"image_id": 1, "category_id": 1, "segmentation": encode_mask(A)}])


def test_max_dets_per_image_and_category():
    # 1 GT; its true detection is ranked 3rd: with max_dets=2 it is never counted
    gts = [gt_frame(1, [A], [1])]
    dets = [det_frame(1, [B, C, A], [1, 1, 1], [0.9, 0.8, 0.7])]
    assert score(gts, dets)["AP50"] == pytest.approx(100 / 3)  # envelope 1/3 everywhere
    gt, res = coco_ground_truth(gts, NAMES), coco_results(dets)
    assert mask_ap(gt, res, max_dets=2)["AP50"] == 0
