"""datagen.validate on exact ray-cast fixture datasets and deliberate corruptions."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from datagen.validate import Tolerances, check_manifest, parse_frames, surface_threshold, validate_dataset
import shardfixture as sf  # tests/ is on sys.path (rootdir-relative import, no __init__.py)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> sf.FixtureInfo:
    return sf.make_dataset(tmp_path_factory.mktemp("base") / "ds", num_frames=4, frames_per_shard=2, seed=0)


@pytest.fixture
def ds(base, tmp_path) -> Path:
    """A fresh copy of the fixture dataset to corrupt."""
    return sf.copy_dataset(base, tmp_path / "ds")


def _validate(root: Path, **kw):
    rep = validate_dataset(root, progress=False, **kw)
    assert isinstance(rep.summary(), str)
    return rep


def _lines(rep, *words) -> list[str]:
    return [f for f in rep.failures if all(w in f for w in words)]


def _rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def test_fixture_validates_ok(base):
    rep = _validate(base.root)
    assert rep.ok, rep.summary()
    assert rep.failures == []
    c = rep.checked
    assert c["shards"] == 2 and c["frames"] == 4
    assert c["instances"] == len(base.instances) >= 8
    # every fixture instance is big enough for all three geometric checks
    assert c["pose_checks"] == c["surface_checks"] == c["projection_checks"] == len(base.instances)
    assert "OK" in rep.summary()


def test_float32_nocs_validates_ok(tmp_path):
    info = sf.make_dataset(tmp_path / "ds", num_frames=1, frames_per_shard=1, seed=5, nocs_dtype=np.float32)
    rep = _validate(info.root)
    assert rep.ok, rep.summary()


def test_tolerances_have_margin_on_exact_data(base):
    """Depth rounding to mm is the only error source: fits land far inside the tolerances."""
    tight = Tolerances(rotation_deg=0.25, translation_m=0.0003, scale_rel=0.0015)
    assert _validate(base.root, tolerances=tight).ok


def test_flipped_byte_fails_checksum(ds):
    sf.flip_byte(ds / "shard-00001.h5")
    rep = _validate(ds)  # must not raise, whatever the byte hit
    assert not rep.ok
    assert _lines(rep, "shard-00001.h5", "sha256", "not opened")
    assert not _lines(rep, "shard-00000.h5")


@pytest.mark.parametrize(
    "kind, word",
    [("rotation", "rotation differs"), ("translation", "translation differs"), ("scale", "scale differs")],
)
def test_perturbed_pose_is_named(ds, kind, word):
    row = 1  # shard-00000.h5, frame 0, instance 2
    with sf.edit_shard(ds) as h:
        g = h["instances"]
        frame, k = int(g["frame"][row]), int(g["index"][row])
        assert g["visible_pixels"][row] >= 50
        if kind == "rotation":
            g["R"][row] = g["R"][row] @ _rot([1, 2, 3], 1.0)
        elif kind == "translation":
            g["t"][row] = g["t"][row] + 0.002 * np.array([0.6, 0.0, 0.8])
        else:
            g["s"][row] = g["s"][row] * 1.01
    rep = _validate(ds)
    assert not rep.ok
    hits = _lines(rep, "shard-00000.h5", f"frame {frame} ", f"instance {k} ", word)
    assert len(hits) == 1, rep.summary()
    # the perturbation is the only problem found
    assert rep.failures == hits, rep.summary()


def test_nocs_outside_mask(ds):
    with sf.edit_shard(ds, "shard-00001.h5") as h:
        mask = h["mask"][1]
        v, u = np.argwhere(mask == 0)[0]
        nocs = h["nocs"][1]
        nocs[v, u] = (0.1, -0.2, 0.3)
        h["nocs"][1] = nocs
    rep = _validate(ds)
    hits = _lines(rep, "shard-00001.h5 frame 1 (global 3)", "non-zero outside the mask", f"u={u}, v={v}")
    assert hits and rep.failures == hits, rep.summary()


def test_nocs_out_of_range(ds):
    with sf.edit_shard(ds) as h:
        nocs = h["nocs"][0]
        v, u = np.argwhere(h["mask"][0] == 1)[0]
        nocs[v, u, 0] = 0.7
        h["nocs"][0] = nocs
    rep = _validate(ds)
    assert _lines(rep, "shard-00000.h5 frame 0", "outside [-0.5, 0.5]"), rep.summary()


@pytest.mark.parametrize("key", ["nocs", "instances/R", "frame_index"])
def test_missing_key(ds, key):
    with sf.edit_shard(ds) as h:
        del h[key]
    rep = _validate(ds)
    assert _lines(rep, "shard-00000.h5", f"missing dataset '{key}'"), rep.summary()
    # the other shard is still fully checked and fine
    assert not _lines(rep, "shard-00001.h5")


def test_wrong_dtype_and_shape(ds):
    with sf.edit_shard(ds) as h:
        d = h["depth"][()]
        del h["depth"]
        h.create_dataset("depth", data=d.astype(np.float32))
        m = h["mask"][()]
        del h["mask"]
        h.create_dataset("mask", data=m[:, :-1])
    rep = _validate(ds)
    assert _lines(rep, "shard-00000.h5", "'depth' has dtype float32", "uint16"), rep.summary()
    assert _lines(rep, "shard-00000.h5", "'mask' has shape"), rep.summary()


def test_mask_pixel_without_depth(ds):
    with sf.edit_shard(ds) as h:
        depth = h["depth"][1]
        v, u = np.argwhere(h["mask"][1] == 2)[0]
        depth[v, u] = 0
        h["depth"][1] = depth
    rep = _validate(ds)
    assert _lines(rep, "shard-00000.h5 frame 1 (global 1)", "have no depth", f"u={u}, v={v}"), rep.summary()
    # and the instance's pixel count no longer matches the table
    assert _lines(rep, "frame 1 (global 1)", "instance 2 ", "visible_pixels"), rep.summary()


def test_unlisted_shard(ds):
    shutil.copy(ds / "shard-00000.h5", ds / "shard-00002.h5")
    rep = _validate(ds)
    assert rep.failures == ["shard-00002.h5: shard file not listed in dataset.json"]


def test_listed_shard_missing(ds):
    (ds / "shard-00001.h5").unlink()
    rep = _validate(ds)
    assert _lines(rep, "shard-00001.h5", "missing"), rep.summary()


def test_unreadable_h5_is_one_line(ds):
    (ds / "shard-00001.h5").write_bytes(b"not an hdf5 file" * 100)
    sf.refresh_checksums(ds)
    rep = _validate(ds)
    assert len(rep.failures) == 1 and "shard-00001.h5: cannot be opened as HDF5" in rep.failures[0]


def test_truncated_h5(ds):
    p = ds / "shard-00000.h5"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    sf.refresh_checksums(ds)
    rep = _validate(ds)
    assert not rep.ok and _lines(rep, "shard-00000.h5"), rep.summary()


def test_render_pose_mismatch_caught_by_non_circular_checks(ds):
    """Stored pose differs from the one rendered, NOCS derived from depth with the stored
    pose: depth, NOCS and pose agree (the Umeyama check passes) but the stored pose and
    model points no longer explain the rendered mask."""
    row = 0
    with sf.edit_shard(ds) as h:
        g = h["instances"]
        i, k = int(g["frame"][row]), int(g["index"][row])
        K = h.attrs["K"]
        s, R, t = g["s"][row], g["R"][row] @ _rot([0, 0, 1], 20.0), g["t"][row] + np.array([0.01, 0.0, 0.0])
        g["R"][row], g["t"][row] = R, t
        depth, mask, nocs = h["depth"][i] * 1e-3, h["mask"][i], h["nocs"][i]
        v, u = np.nonzero(mask == k)
        z = depth[v, u]
        P = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
        new = (P - t) @ R / s  # inverse of x = s R n + t
        assert np.abs(new).max() <= 0.5  # still a plausible NOCS map
        nocs[v, u] = new
        h["nocs"][i] = nocs
    rep = _validate(ds)
    assert not _lines(rep, "differs from depth+NOCS"), rep.summary()
    hits = _lines(rep, f"frame {i} ", f"instance {k} ", "land on its mask")
    assert hits and rep.failures == hits, rep.summary()


def test_wrong_model_points(ds):
    with sf.edit_shard(ds) as h:
        key = h["instances/model"].asstr()[0]
        pts = h[f"models/{key}/points"][()]
        h[f"models/{key}/points"][...] = pts * np.array([0.5, 1.0, 1.0], np.float32)  # squashed model
    rep = _validate(ds)
    assert _lines(rep, "shard-00000.h5", f"model {key}", "off the model's surface"), rep.summary()


def test_table_errors(ds):
    with sf.edit_shard(ds) as h:
        g = h["instances"]
        g["category"][0] = 9
        g["visible_pixels"][1] = g["visible_pixels"][1] + 3
        g["s"][2] = -1.0
        del h["models"][h["instances/model"].asstr()[3]]
    rep = _validate(ds)
    assert _lines(rep, "row 0", "category 9 outside 0..3"), rep.summary()
    assert _lines(rep, "row 1", "visible_pixels is"), rep.summary()
    assert _lines(rep, "row 2", "is not positive"), rep.summary()
    assert _lines(rep, "models/", "missing (referenced by instances)"), rep.summary()


def test_mask_value_without_instance_row(ds):
    with sf.edit_shard(ds) as h:
        mask = h["mask"][0]
        v, u = np.argwhere(mask == 1)[0]
        mask[v, u] = 9
        h["mask"][0] = mask
    rep = _validate(ds)
    assert _lines(rep, "frame 0 (global 0)", "mask values [9] have no row"), rep.summary()


def test_manifest_problems(ds):
    meta = json.loads((ds / "dataset.json").read_text())
    meta["shards"][1]["first_frame"] = 3
    (ds / "dataset.json").write_text(json.dumps(meta))
    rep = _validate(ds)
    assert _lines(rep, "dataset.json", "shard-00001.h5", "first_frame 3, expected 2"), rep.summary()
    # the shard's own attribute disagrees with the index too
    assert _lines(rep, "shard-00001.h5: attribute first_frame = 2, expected 3"), rep.summary()


def test_incomplete_dataset(ds):
    """A partition of a job array: only some shards listed, complete false."""
    meta = json.loads((ds / "dataset.json").read_text())
    meta["complete"] = False
    del meta["shards"][0]
    (ds / "dataset.json").write_text(json.dumps(meta))
    (ds / "shard-00000.h5").unlink()
    rep = _validate(ds)
    assert rep.failures == [_lines(rep, "dataset.json", "complete is false")[0]], rep.summary()
    assert rep.checked["frames"] == 2  # the shard present is still checked


def test_sidecar_checksum_disagreement(ds):
    (ds / "shard-00000.h5.sha256").write_text("0" * 64 + "\n")
    rep = _validate(ds)
    assert rep.failures == ["shard-00000.h5: sidecar shard-00000.h5.sha256 disagrees with dataset.json's sha256"]


def test_noisy_depth_dataset(tmp_path):
    """With config noise.enabled, dropped depth under the mask is legal and noisy fits pass."""
    info = sf.make_dataset(tmp_path / "ds", num_frames=2, frames_per_shard=2, seed=3, depth_noise=0.001, dropout=0.05)
    rep = _validate(info.root)
    assert rep.ok, rep.summary()
    assert rep.checked["pose_checks"] == len(info.instances)
    assert any("depth noise is enabled" in w for w in rep.warnings)
    # the same arrays claimed noise-free: mask pixels without depth are now errors
    meta = json.loads((info.root / "dataset.json").read_text())
    meta["config"]["noise"]["enabled"] = False
    (info.root / "dataset.json").write_text(json.dumps(meta))
    rep = _validate(info.root)
    assert _lines(rep, "have no depth") and _lines(rep, "not related by one similarity"), rep.summary()


def test_unsupported_version_and_missing_manifest(ds, tmp_path):
    meta = json.loads((ds / "dataset.json").read_text())
    meta["format_version"] = 99
    (ds / "dataset.json").write_text(json.dumps(meta))
    rep = _validate(ds)
    assert len(rep.failures) == 1 and "format_version 99 is not supported" in rep.failures[0]
    (ds / "dataset.json").write_text("{not json")
    assert "invalid JSON" in _validate(ds).failures[0]
    assert "dataset.json: no dataset.json" in _validate(tmp_path).failures[0]
    assert check_manifest({"format": "x", "format_version": 1})[0].startswith("dataset.json:")


def test_version_1_dataset_validates(tmp_path):
    info = sf.make_dataset(tmp_path / "v1", num_frames=2, frames_per_shard=1, seed=1, format_version=1)
    rep = _validate(info.root)
    assert rep.ok, rep.summary()
    assert rep.checked["frames"] == 2


def test_version_2_needs_checksums_on_every_dataset(ds):
    with sf.edit_shard(ds, "shard-00001.h5") as h:
        pose = h["camera_pose"][()]
        del h["camera_pose"]
        h.create_dataset("camera_pose", data=pose)  # same values, no fletcher32
    rep = _validate(ds)
    assert rep.failures == ["shard-00001.h5: format_version 2 needs fletcher32 chunk checksums on every dataset; "
                            "1 have none, e.g. 'camera_pose'"], rep.summary()


def test_checksum_failure_in_a_chunk_is_one_line(ds):
    sf.flip_chunk(ds / "shard-00000.h5", "mask", 1)
    sf.refresh_checksums(ds)  # dataset.json agrees with the damaged file: only the chunk checksum can tell
    (ds / "shard-00000.h5.sha256").unlink(missing_ok=True)
    rep = _validate(ds)
    assert _lines(rep, "shard-00000.h5 frame 1 (global 1): cannot read frame data"), rep.summary()
    assert len(rep.failures) == 1


def test_frames_selection(base):
    rep = _validate(base.root, frames="1:3")
    assert rep.ok and rep.checked["frames"] == 2 and rep.checked["shards"] == 2
    with pytest.raises(ValueError, match="frames"):
        validate_dataset(base.root, frames="7", progress=False)


def test_parse_frames():
    assert parse_frames(None, 4).tolist() == [0, 1, 2, 3]
    assert parse_frames("0:10:3", 10).tolist() == [0, 3, 6, 9]
    assert parse_frames("::5, 7, -1", 10).tolist() == [0, 5, 7, 9]
    for bad in ("a", "1:2:3:4", "::0", "10", "", "1,,2"):
        with pytest.raises(ValueError):
            parse_frames(bad, 10)


def test_surface_threshold_scales_with_spacing():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(8192, 3))
    sphere = v / np.linalg.norm(v, axis=1, keepdims=True) * 0.3
    t_sparse, t_dense = surface_threshold(sphere[:2048]), surface_threshold(sphere)
    # 4x the points halves the spacing (2D surface)
    assert 0.4 < t_dense / t_sparse < 0.6
    # true surface points sit well inside the threshold
    from scipy.spatial import cKDTree

    q = rng.normal(size=(2000, 3))
    q = q / np.linalg.norm(q, axis=1, keepdims=True) * 0.3
    assert cKDTree(sphere[:2048]).query(q)[0].mean() < t_sparse / 2.5
