"""predictions.jsonl reading/writing/validation and the gated pickle reader."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from drpose.eval.predictions import (
    PredictionFormatError,
    PredictionSet,
    UntrustedPickleError,
    read_predictions,
    read_result_pickles,
    synthetic_predictions,
    write_predictions,
)


def good(frame=0):
    eye = np.eye(4).tolist()
    return {"frame": frame, "gt_class_ids": [1, 2], "gt_RTs": [eye, eye], "gt_scales": [[0.5, 0.5, 0.5]] * 2,
            "gt_handle_visibility": [1, 0], "pred_class_ids": [2], "pred_RTs": [eye], "pred_scales": [[0.4, 0.5, 0.5]],
            "pred_scores": [0.7]}


def write_lines(path, objs):
    path.write_text("".join((o if isinstance(o, str) else json.dumps(o)) + "\n" for o in objs))
    return path


def test_round_trip(tmp_path):
    recs = synthetic_predictions(12, seed=1, nan_prob=0.2)
    p = tmp_path / "pred.jsonl"
    assert write_predictions(p, recs) == 12
    ps = read_predictions(p, num_categories=6)
    ref = PredictionSet.from_records(recs)
    assert ps.frames == ref.frames
    for k in ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility", "pred_class_ids", "pred_RTs",
              "pred_scales", "pred_scores", "gt_frame", "pred_frame"):
        np.testing.assert_array_equal(getattr(ps, k), getattr(ref, k))
    assert np.isnan(ps.pred_RTs).any()  # failed fits survive as NaN
    back = list(ps.records())
    assert len(back) == 12 and np.array_equal(back[3].gt_RTs, recs[3].gt_RTs)


def test_empty_file_and_blank_lines(tmp_path):
    assert len(read_predictions(write_lines(tmp_path / "e.jsonl", []))) == 0
    ps = read_predictions(write_lines(tmp_path / "b.jsonl", [good(0), "", good(1)]))
    assert ps.frames == [0, 1] and len(ps.gt_class_ids) == 4


def test_null_and_nan_predictions_accepted(tmp_path):
    o = good()
    o["pred_RTs"] = [None]
    o2 = good(1)
    o2["pred_scales"] = [[None, 0.1, 0.1]]
    p = tmp_path / "n.jsonl"
    p.write_text(json.dumps(o) + "\n" + json.dumps(o2) + "\n")
    ps = read_predictions(p)
    assert np.isnan(ps.pred_RTs[0]).all() and np.isnan(ps.pred_scales[1, 0])
    # the NaN literal is read too
    q = tmp_path / "nan.jsonl"
    q.write_text(json.dumps(good()).replace('"pred_scales": [[0.4, 0.5, 0.5]]', '"pred_scales": [[NaN, 0.5, 0.5]]'))
    assert np.isnan(read_predictions(q).pred_scales[0, 0])


@pytest.mark.parametrize("mutate,field,pattern", [
    (lambda o: o.pop("gt_RTs"), "gt_RTs", "missing"),
    (lambda o: o.update(gt_RTs=[np.eye(3).tolist()] * 2), "gt_RTs", r"shape \(2, 4, 4\)"),
    (lambda o: o.update(gt_scales=[[0.5, 0.5, 0.5]]), "gt_scales", "shape"),
    (lambda o: o.update(gt_scales=[[0.5, 0.0, 0.5]] * 2), "gt_scales", "> 0"),
    (lambda o: o.update(gt_RTs=[np.full((4, 4), np.nan).tolist()] * 2), "gt_RTs", "NaN"),
    (lambda o: o.update(gt_handle_visibility=[1]), "gt_handle_visibility", "2 entries"),
    (lambda o: o.update(gt_handle_visibility=[1, 2]), "gt_handle_visibility", "0/1"),
    (lambda o: o.update(pred_class_ids=["x"]), "pred_class_ids", "integers"),
    (lambda o: o.update(pred_class_ids=[1.5]), "pred_class_ids", "non-integral"),
    (lambda o: o.update(pred_scores=[None]), "pred_scores", "finite"),
    (lambda o: o.update(pred_scores=[0.1, 0.2]), "pred_scores", "shape"),
    (lambda o: o.update(pred_scales=[[-0.1, 0.5, 0.5]]), "pred_scales", ">= 0"),
    (lambda o: o.update(pred_RTs=[[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]]), "pred_RTs", "bottom row"),
    (lambda o: o.update(pred_RTs=[[[1, 0], [0, 1, 0]]]), "pred_RTs", "ragged"),
    (lambda o: o.update(frame=[1]), "frame", "string or integer"),
    (lambda o: o.update(gt_class_ids=[1, 9]), "gt_class_ids", r"outside 1\.\.6"),
])
def test_validation_errors_name_file_line_field(tmp_path, mutate, field, pattern):
    bad = good(1)
    mutate(bad)
    p = write_lines(tmp_path / "bad.jsonl", [good(0), bad])
    with pytest.raises(PredictionFormatError) as ei:
        read_predictions(p, num_categories=6)
    msg = str(ei.value)
    assert f"{p}:2:" in msg and f"'{field}'" in msg, msg
    assert __import__("re").search(pattern, msg), msg


def test_bad_json_duplicate_frame_not_object_missing_file(tmp_path):
    p = write_lines(tmp_path / "j.jsonl", [good(0), '{"frame": 1, '])
    with pytest.raises(PredictionFormatError, match=r"j\.jsonl:2: invalid JSON"):
        read_predictions(p)
    p = write_lines(tmp_path / "d.jsonl", [good(5), good(5)])
    with pytest.raises(PredictionFormatError, match=r"d\.jsonl:2: field 'frame': duplicate frame 5 .*d\.jsonl:1"):
        read_predictions(p)
    p = write_lines(tmp_path / "l.jsonl", ["[1, 2]"])
    with pytest.raises(PredictionFormatError, match=r"l\.jsonl:1: expected a JSON object"):
        read_predictions(p)
    with pytest.raises(PredictionFormatError, match="cannot read"):
        read_predictions(tmp_path / "nope.jsonl")


def _spd_result(n=2):
    eye = np.eye(4)
    return {"gt_class_ids": np.array([1, 6])[:n], "gt_bboxes": np.zeros((n, 4)), "gt_RTs": np.stack([eye] * n),
            "gt_scales": np.full((n, 3), 0.5), "gt_handle_visibility": np.array([1, 0])[:n],
            "pred_class_ids": np.array([6]), "pred_bboxes": np.zeros((1, 4)),
            "pred_scores": np.array([0.8], np.float32),
            "pred_RTs": eye[None], "pred_scales": np.full((1, 3), 0.5), "image_path": f"data/real/test/scene_1/{n:04d}"}


def test_pickle_reader_refuses_without_trust(tmp_path):
    (tmp_path / "results_a.pkl").write_bytes(pickle.dumps(_spd_result()))
    with pytest.raises(UntrustedPickleError, match="trust"):
        read_result_pickles(tmp_path)


def test_pickle_reader_with_trust(tmp_path):
    (tmp_path / "results_b.pkl").write_bytes(pickle.dumps(_spd_result(2)))
    r = _spd_result(1)
    r.pop("gt_handle_visibility")  # optional, as in the published evaluate()
    (tmp_path / "results_a.pkl").write_bytes(pickle.dumps([r]))
    ps = read_result_pickles(tmp_path, trust_pickles=True, num_categories=6)
    assert ps.frames == ["data/real/test/scene_1/0001", "data/real/test/scene_1/0002"]  # sorted file order
    assert ps.gt_handle_visibility.tolist() == [True, True, False]
    assert ps.pred_scores.dtype == np.float64 and len(ps.pred_class_ids) == 2
    (tmp_path / "results_c.pkl").write_bytes(pickle.dumps({**_spd_result(), "gt_RTs": np.eye(4)[None]}))
    with pytest.raises(PredictionFormatError, match=r"results_c\.pkl: field 'gt_RTs'"):
        read_result_pickles(tmp_path, trust_pickles=True)


def test_bool_handle_visibility_and_records_are_validated(tmp_path):
    o = good()
    o["gt_handle_visibility"] = [True, False]
    ps = read_predictions(write_lines(tmp_path / "b.jsonl", [o]))
    assert ps.gt_handle_visibility.tolist() == [True, False]
    rec = synthetic_predictions(1, seed=0)[0]
    rec.gt_scales = rec.gt_scales[:, :2]  # a hand-built record with a wrong shape is caught too
    with pytest.raises(PredictionFormatError, match=r"record 0: field 'gt_scales'"):
        PredictionSet.from_records([rec])


def test_binary_file_is_not_a_text_file(tmp_path):
    p = tmp_path / "p.jsonl"
    p.write_bytes(json.dumps(good(0)).encode() + b"\n\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(PredictionFormatError, match=r"p\.jsonl: not a text file \(line 2, byte 0x89 is not UTF-8\)"):
        read_predictions(p)
    p.write_bytes(b"\x00\x00\x01\n")  # valid UTF-8, still binary
    with pytest.raises(PredictionFormatError, match=r"p\.jsonl: not a text file \(line 1 contains NUL bytes\)"):
        read_predictions(p)
    with pytest.raises(PredictionFormatError, match=r": cannot read predictions: is a directory"):
        read_predictions(tmp_path)


class RunsCode:
    """A pickle payload that would run a shell command when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_trusted_pickles_never_run_code(tmp_path):
    marker = tmp_path / "ran"
    (tmp_path / "results_a.pkl").write_bytes(pickle.dumps({**_spd_result(), "image_path": RunsCode(marker)}))
    with pytest.raises(PredictionFormatError, match=r"results_a\.pkl: refused: the pickle refers to \w+\.system"):
        read_result_pickles(tmp_path, trust_pickles=True)
    assert not marker.exists()


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_numpy_only_pickles_of_every_protocol_load(tmp_path, protocol):
    (tmp_path / "results_a.pkl").write_bytes(pickle.dumps(_spd_result(2), protocol=protocol))
    ps = read_result_pickles(tmp_path, trust_pickles=True, num_categories=6)
    assert ps.frames == ["data/real/test/scene_1/0002"] and ps.gt_RTs.shape == (2, 4, 4)
    (tmp_path / "results_a.pkl").write_bytes(pickle.dumps(_spd_result(2), protocol=protocol)[:40])  # truncated
    with pytest.raises(PredictionFormatError, match=r"results_a\.pkl: unusable pickle"):
        read_result_pickles(tmp_path, trust_pickles=True)
