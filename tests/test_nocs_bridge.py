"""NOCS import/export (datagen.nocs_import / datagen.nocs_export) on generated fixtures.

A small rendered dataset goes out in the CAMERA layout and comes back; synthetic REAL-layout
scenes (point-splatted from a mesh with a known pose) pin the mug re-centring, the GT pickle
path and the pickle refusals. No downloaded data.
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import trimesh
import yaml

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from datagen.config import DataConfig, load_data_config  # noqa: E402
from datagen.generate import render_split  # noqa: E402
from datagen.meshes import sample_surface_points  # noqa: E402
from datagen.nocs_export import export_nocs  # noqa: E402
from datagen.nocs_format import (  # noqa: E402
    canonical_normalization,
    decode_coord,
    decode_depth,
    decode_mask,
    encode_coord,
    encode_depth_real,
    encode_mask,
    mask_bbox,
    read_png,
    write_obj,
    write_png,
)
from datagen.nocs_import import import_nocs, parse_nocs_split  # noqa: E402
from datagen.validate import validate_dataset  # noqa: E402
from drpose.data.shards import InstanceDataset  # noqa: E402
from drpose.geometry import rotation_angle_deg  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SYMMETRIC = {1, 2, 4}  # bottle, bowl, can


def fixture_config() -> DataConfig:
    return DataConfig.model_validate({
        "seed": 1, "frames": {"train": 4}, "frames_per_shard": 2,
        "camera": {"width": 320, "height": 240, "fx": 288.75, "fy": 288.75, "cx": 159.5, "cy": 119.5},
        "meshes": {"val_fraction": 0.0},
        "categories": [{"name": n, "symmetry": "y" if n in ("bottle", "bowl", "can") else "none", "models": 2}
                       for n in ("bottle", "bowl", "camera", "can", "laptop", "mug")],
    })


def read_all(root: Path) -> dict:
    """Frames and instance rows of a dataset, concatenated over its shards."""
    out = {"mask": [], "depth": [], "color": [], "nocs": [], "rows": [], "points": {}}
    for p in sorted(root.glob("shard-*.h5")):
        with h5py.File(p, "r") as f:
            base = len(out["mask"])
            for k in ("mask", "depth", "color", "nocs"):
                out[k] += list(f[k][()])
            g = f["instances"]
            models = list(g["model"].asstr()[()])
            for j in range(len(models)):
                out["rows"].append({
                    "frame": base + int(g["frame"][j]), "index": int(g["index"][j]), "category": int(g["category"][j]),
                    "model": models[j], "R": g["R"][j], "t": g["t"][j], "s": float(g["s"][j]),
                    "size": g["size"][j], "handle": bool(g["handle_visible"][j]), "vis": int(g["visible_pixels"][j]),
                })
            for key in f["models"]:
                out["points"][key] = f["models"][key]["points"][()]
    return out


@pytest.fixture(scope="module")
def bridge(tmp_path_factory):
    base = tmp_path_factory.mktemp("bridge")
    render_split(fixture_config(), base / "rendered", "train", progress=False)
    exp = export_nocs(base / "rendered", base / "nocs")
    imp = import_nocs(base / "nocs", "camera_train", base / "imported", frames_per_shard=2)
    return {"base": base, "export": exp, "import": imp, "orig": read_all(base / "rendered"),
            "back": read_all(base / "imported")}


# ----------------------------------------------------------------------------- round trip


def test_roundtrip_reproduces_poses_masks_depth_categories(bridge):
    orig, back, imp = bridge["orig"], bridge["back"], bridge["import"]
    assert imp.frames_converted == imp.frames_found == 4 and not imp.frame_errors
    kept = {(r["frame"], r["index"]): r for r in back["rows"]}
    # Every original instance comes back unless SPD's 64-valid-pixel rule drops it.
    for r in orig["rows"]:
        if r["vis"] < 64:
            assert (r["frame"], r["index"]) not in kept
            continue
        b = kept[(r["frame"], r["index"])]
        assert b["category"] == r["category"] and b["model"] == r["model"] and b["vis"] == r["vis"]
        Ra, Rb = torch.from_numpy(r["R"]), torch.from_numpy(b["R"])
        if r["category"] in SYMMETRIC:
            rot = np.degrees(np.arccos(np.clip(r["R"][:, 1] @ b["R"][:, 1], -1, 1)))
        else:
            rot = float(rotation_angle_deg(Ra, Rb))
        assert rot < 1.0, (r["model"], rot)
        assert np.linalg.norm(r["t"] - b["t"]) < 0.002
        assert abs(b["s"] / r["s"] - 1) < 0.01
        assert np.allclose(b["size"], r["size"], atol=1e-4)
        assert b["handle"] == r["handle"]
        # The model comes back through model.obj (z mirrored twice) with the same points.
        assert np.allclose(back["points"][b["model"]], orig["points"][r["model"]], atol=1e-5)
    assert len(kept) == sum(r["vis"] >= 64 for r in orig["rows"])
    for i in range(4):
        assert np.array_equal(back["depth"][i], orig["depth"][i])
        assert np.array_equal(back["color"][i], orig["color"][i])
        want = orig["mask"][i].copy()
        for r in orig["rows"]:
            if r["frame"] == i and r["vis"] < 64:
                want[want == r["index"]] = 0
        assert np.array_equal(back["mask"][i], want)
        sel = want > 0
        err = np.abs(back["nocs"][i].astype(np.float64) - orig["nocs"][i].astype(np.float64))[sel]
        assert err.max() < 0.5 / 255 + 2e-3  # 8-bit step (+ float16 rounding of both)
        assert np.all(back["nocs"][i][~sel] == 0)


def test_imported_dataset_passes_validation(bridge):
    rep = validate_dataset(bridge["base"] / "imported", progress=False)
    assert rep.ok, rep.summary()
    meta = json.loads((bridge["base"] / "imported" / "dataset.json").read_text())
    assert meta["split"] == "train" and [c["name"] for c in meta["categories"]] == [
        "bottle", "bowl", "camera", "can", "laptop", "mug"]
    assert np.allclose(meta["intrinsics"], [[288.75, 0, 159.5], [0, 288.75, 119.5], [0, 0, 1]])
    prov = [json.loads(x) for x in (bridge["base"] / "imported" / "nocs_frames.jsonl").read_text().splitlines()]
    assert [p["image"] for p in prov] == [f"CAMERA/train/00000/{i:04d}" for i in range(4)]
    assert all(i["inst_id"] == i["index"] and i["pose"] == "ransac" for p in prov for i in p["instances"])
    # Downstream reads it unchanged.
    ds = InstanceDataset([bridge["base"] / "imported"])
    assert len(ds) == sum(r["category"] > 0 for r in bridge["back"]["rows"]) > 0
    sample = ds[0]
    assert torch.isfinite(sample["points"]).all() and torch.isfinite(sample["sRT"]).all()


def test_export_layout_and_encodings(bridge):
    nocs, orig = bridge["base"] / "nocs", bridge["orig"]
    assert bridge["export"].frames == 4 and bridge["export"].meshes == bridge["export"].models > 0
    lst = (nocs / "CAMERA" / "train_list.txt").read_text().split()
    assert lst == [f"train/00000/{i:04d}" for i in range(4)]
    assert not list(nocs.rglob("*.pkl"))  # no pickles are written
    for i in range(4):
        pre = nocs / "CAMERA" / "train" / "00000" / f"{i:04d}"
        d = read_png(f"{pre}_depth.png")
        assert d.shape == (240, 320, 3) and d.dtype == np.uint8  # CAMERA's 3-channel encoding
        assert np.array_equal(decode_depth(d), orig["depth"][i])
        raw = decode_mask(read_png(f"{pre}_mask.png"))
        assert np.array_equal(raw == 255, orig["mask"][i] == 0)
        assert np.array_equal(np.where(raw == 255, 0, raw), orig["mask"][i])
        coord = decode_coord(read_png(f"{pre}_coord.png"))
        sel = orig["mask"][i] > 0
        assert np.abs(coord - orig["nocs"][i].astype(np.float32))[sel].max() <= 0.5 / 255 + 1e-3
        lines = [ln.split() for ln in Path(f"{pre}_meta.txt").read_text().splitlines()]
        rows = [r for r in orig["rows"] if r["frame"] == i]
        assert [(int(a), int(b), m) for a, b, _, m in lines] == [(r["index"], r["category"], r["model"]) for r in rows]
        for (_, cls, synset, model) in lines:
            d = nocs / "obj_models" / "train" / synset / model
            assert (d / "points.txt").is_file() and (d / "model.obj").is_file()
            if cls == "6":
                assert synset == "03797390"
    man = json.loads((nocs / "drpose_export.json").read_text())
    assert man["splits"]["CAMERA/train"]["image_size"] == [320, 240]
    # Models are written in the NOCS CAMERA file frame: ours with z negated.
    r = orig["rows"][0]
    d = nocs / "obj_models" / "train"
    pts = np.loadtxt(next(d.glob(f"*/{r['model']}/points.txt")))
    assert np.allclose(pts * [1, 1, -1], orig["points"][r["model"]], atol=1e-6)
    with pytest.raises(FileExistsError):
        export_nocs(bridge["base"] / "rendered", nocs)
    with pytest.raises(FileExistsError):
        import_nocs(nocs, "camera_train", bridge["base"] / "imported")


# ----------------------------------------------------------------------------- bad input


def test_malformed_frames_are_reported_and_skipped(bridge, tmp_path):
    root = tmp_path / "nocs"
    shutil.copytree(bridge["base"] / "nocs", root)
    d = root / "CAMERA" / "train" / "00000"
    color0 = d / "0000_color.png"
    color0.write_bytes(color0.read_bytes()[:300])  # truncated png
    meta1 = d / "0001_meta.txt"
    lines = meta1.read_text().splitlines()
    meta1.write_text("\n".join(lines[1:]) + "\n")  # the first instance's line is gone
    (d / "0002_coord.png").write_bytes(os.urandom(2000))  # garbage
    imp = import_nocs(root, "camera_train", tmp_path / "out", frames_per_shard=2)
    assert imp.frames_found == 4 and imp.frames_converted == 1
    errs = {Path(e["path"]).name: e["reason"] for e in imp.frame_errors}
    assert set(errs) == {"0000_color.png", "0001_meta.txt", "0002_coord.png"}
    assert "corrupt" in errs["0000_color.png"]
    assert f"mask ids [{lines[0].split()[0]}] have no line" in errs["0001_meta.txt"]
    assert "not a readable image" in errs["0002_coord.png"]
    back = read_all(tmp_path / "out")
    assert np.array_equal(back["depth"][0], bridge["orig"]["depth"][3])
    assert validate_dataset(tmp_path / "out", progress=False).ok

    (d / "0003_depth.png").unlink()
    imp = import_nocs(root, "camera_train", tmp_path / "out", overwrite=True)
    assert imp.frames_converted == 0
    assert any(e["path"].endswith("0003_depth.png") and e["reason"] == "file missing" for e in imp.frame_errors)


def test_spd_filters_box_size_and_valid_pixels(bridge, tmp_path):
    orig = bridge["orig"]
    imp = import_nocs(bridge["base"] / "nocs", "camera_train", tmp_path / "a", max_box=(60, 60))
    big = set()
    for r in orig["rows"]:
        if r["category"] > 0:
            y1, x1, y2, x2 = mask_bbox(orig["mask"][r["frame"]] == r["index"])
            if x2 - x1 > 60 or y2 - y1 > 60:
                big.add(r["frame"])
    assert 0 < len(big) < 4
    assert {int(Path(f["path"]).name) for f in imp.frames_filtered} == big
    assert imp.frames_converted == 4 - len(big) and all("exceeds 60x60" in f["reason"] for f in imp.frames_filtered)

    imp = import_nocs(bridge["base"] / "nocs", "camera_train", tmp_path / "b", min_depth_pixels=1000)
    few = {(r["frame"], r["index"]) for r in orig["rows"] if r["category"] > 0 and r["vis"] < 1000}
    assert few
    assert {(int(Path(x["path"]).name[:4]), x["inst_id"]) for x in imp.instances_dropped} == few
    assert imp.distractors_dropped == sum(r["category"] == 0 and r["vis"] < 1000 for r in orig["rows"])
    back = read_all(tmp_path / "b")
    for f, k in few:  # pixels leave the mask, their depth stays
        sel = orig["mask"][f] == k
        assert np.all(back["mask"][f][sel] == 0) and np.array_equal(back["depth"][f], orig["depth"][f])


def test_distractors_without_models_leave_the_mask(bridge, tmp_path):
    root = tmp_path / "nocs"
    shutil.copytree(bridge["base"] / "nocs", root)
    shutil.rmtree(root / "obj_models" / "train" / "distractor")
    imp = import_nocs(root, "camera_train", tmp_path / "out")
    distr = [r for r in bridge["orig"]["rows"] if r["category"] == 0 and r["vis"] >= 64]
    assert distr and imp.distractors_dropped == len(distr) and not imp.instances_dropped
    back = read_all(tmp_path / "out")
    assert all(r["category"] > 0 for r in back["rows"])
    for r in distr:
        assert np.all(back["mask"][r["frame"]][bridge["orig"]["mask"][r["frame"]] == r["index"]] == 0)
    assert validate_dataset(tmp_path / "out", progress=False).ok


def test_bad_arguments():
    with pytest.raises(ValueError, match="camera_train"):
        parse_nocs_split("camera_training")
    assert parse_nocs_split("real_test") == ("real", "test", "test")
    with pytest.raises(FileNotFoundError, match="CAMERA/val"):
        import_nocs(ROOT / "does-not-exist", "camera_val", "/tmp/never-written")


# ----------------------------------------------------------------------------- synthetic REAL scenes

K_SYN = np.array([[400.0, 0, 99.5], [0, 400.0, 79.5], [0, 0, 1]])
W_SYN, H_SYN = 200, 160


def off_axis_mug_file(scale=0.15) -> trimesh.Trimesh:
    """A metric mug mesh (REAL file frame): y-axis body + handle toward +x, origin at the bbox centre."""
    body = trimesh.creation.cylinder(radius=0.3, height=0.6, sections=64)
    body.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle = trimesh.creation.box(extents=[0.2, 0.3, 0.06])
    handle.apply_translation([0.375, 0, 0])
    mesh = trimesh.util.concatenate([body, handle])
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(scale)
    return mesh


def splat(mesh_nocs: trimesh.Trimesh, s, R, t, inst_id=1):
    """Point-splat z-buffer render: (depth mm uint16, NOCS ids with 255 bg, coord (H,W,3) NOCS).

    Only surface samples projecting within 0.2 px of a pixel centre are splatted, so a pixel's
    depth and NOCS come from (nearly) the point its centre sees.
    """
    p = sample_surface_points(mesh_nocs, 1_500_000, 7).astype(np.float64)
    x = s * p @ R.T + t
    uf = K_SYN[0, 0] * x[:, 0] / x[:, 2] + K_SYN[0, 2]
    vf = K_SYN[1, 1] * x[:, 1] / x[:, 2] + K_SYN[1, 2]
    u, v = np.rint(uf).astype(np.int64), np.rint(vf).astype(np.int64)
    ok = (u >= 0) & (u < W_SYN) & (v >= 0) & (v < H_SYN) & (np.hypot(uf - u, vf - v) < 0.2)
    pid, z, p = v[ok] * W_SYN + u[ok], x[ok, 2], p[ok]
    order = np.lexsort((z, pid))
    _, first = np.unique(pid[order], return_index=True)
    pick = order[first]
    depth = np.zeros(H_SYN * W_SYN, np.uint16)
    ids = np.full(H_SYN * W_SYN, 255, np.uint8)
    coord = np.zeros((H_SYN * W_SYN, 3))
    depth[pid[pick]] = np.rint(z[pick] * 1000)
    ids[pid[pick]] = inst_id
    coord[pid[pick]] = p[pick]
    return depth.reshape(H_SYN, W_SYN), ids.reshape(H_SYN, W_SYN), coord.reshape(H_SYN, W_SYN, 3)


def write_real_scene(root: Path, sub: str, name="mug_synth_norm", model=True):
    """One REAL-layout image of an off-axis mug; returns the true (s, R, t) in the file's NOCS frame."""
    mesh = off_axis_mug_file()
    dims = mesh.extents
    nocs_mesh = trimesh.Trimesh(mesh.vertices / np.linalg.norm(dims), mesh.faces, process=False)
    ry = trimesh.transformations.rotation_matrix(np.radians(50), [0, 1, 0])[:3, :3]
    rx = trimesh.transformations.rotation_matrix(np.radians(-25), [1, 0, 0])[:3, :3]
    R, s, t = rx @ ry, float(np.linalg.norm(dims)), np.array([0.01, 0.005, 0.55])
    depth, ids, coord = splat(nocs_mesh, s, R, t)
    d = root / "Real" / sub / "scene_1"
    write_png(d / "0000_color.png", np.full((H_SYN, W_SYN, 3), 128, np.uint8))
    write_png(d / "0000_depth.png", encode_depth_real(depth))
    write_png(d / "0000_mask.png", encode_mask(ids))
    write_png(d / "0000_coord.png", encode_coord(coord, ids != 255))
    (d / "0000_meta.txt").write_text(f"1 6 {name}\n")
    m = root / "obj_models" / f"real_{sub}"
    m.mkdir(parents=True, exist_ok=True)
    if model:
        write_obj(m / f"{name}.obj", mesh.vertices, mesh.faces)
        np.savetxt(m / f"{name}.txt", dims)
    return s, R, t, nocs_mesh, ids


def test_mug_recentring_on_a_synthetic_real_scene(tmp_path):
    s, R, t, nocs_mesh, _ = write_real_scene(tmp_path / "nocs", "train")
    imp = import_nocs(tmp_path / "nocs", "real_train", tmp_path / "out", intrinsics=K_SYN)
    assert imp.frames_converted == 1 and imp.instances == 1, imp.summary()
    (b,) = read_all(tmp_path / "out")["rows"]
    T0, s0 = canonical_normalization(nocs_mesh.vertices, mug=True)
    s_want, t_want = s / s0, t - s * R @ T0  # SPD's relabel
    assert np.linalg.norm(t_want - t) > 0.005  # re-centring matters here
    assert float(rotation_angle_deg(torch.from_numpy(b["R"]), torch.from_numpy(R))) < 1.0
    assert np.linalg.norm(b["t"] - t_want) < 0.002
    assert abs(b["s"] / s_want - 1) < 0.01
    assert b["handle"] and b["category"] == 6
    pts = read_all(tmp_path / "out")["points"]["mug_synth_norm"]
    body_r = np.abs(pts[:, 2]).max()
    assert pts[:, 0].min() == pytest.approx(-body_r, abs=2e-3)  # origin on the body axis
    assert np.linalg.norm(b["size"]) == pytest.approx(1.0, abs=1e-6)
    assert validate_dataset(tmp_path / "out", progress=False).ok


def test_gt_pickles_need_trust_and_give_the_pose(tmp_path):
    s, R, t, nocs_mesh, ids = write_real_scene(tmp_path / "nocs", "test")
    srt = np.eye(4)
    srt[:3, :3], srt[:3, 3] = s * R, t
    gt = {"gt_class_ids": np.array([6]), "gt_bboxes": np.array([mask_bbox(ids == 1)]),
          "gt_RTs": srt[None], "gt_handle_visibility": np.array([0])}
    gdir = tmp_path / "nocs" / "gts" / "real_test"  # where the NOCS release keeps them
    gdir.mkdir(parents=True)
    (gdir / "results_real_test_scene_1_0000.pkl").write_bytes(pickle.dumps(gt))
    with pytest.raises(ValueError, match="trust_pickles"):
        import_nocs(tmp_path / "nocs", "real_test", tmp_path / "out", intrinsics=K_SYN, gt_dir=gdir)
    imp = import_nocs(tmp_path / "nocs", "real_test", tmp_path / "out", intrinsics=K_SYN)
    assert imp.pose_sources == {"ransac": 1}  # without the flag no pickle is opened
    imp = import_nocs(tmp_path / "nocs", "real_test", tmp_path / "out", intrinsics=K_SYN, trust_pickles=True,
                      overwrite=True)
    assert imp.pose_sources == {"gt_pickle": 1}
    (b,) = read_all(tmp_path / "out")["rows"]
    T0, s0 = canonical_normalization(nocs_mesh.vertices, mug=True)
    assert np.allclose(b["R"], R, atol=1e-9) and b["s"] == pytest.approx(s / s0, rel=1e-9)
    assert np.allclose(b["t"], t - s * R @ T0, atol=1e-9)
    assert b["handle"] is False  # copied from gt_handle_visibility
    meta = yaml.safe_load((tmp_path / "out" / "dataset.json").read_text())
    assert meta["split"] == "test" and meta["config"]["nocs"]["trust_pickles"] is True


def test_spd_point_pickles_are_refused_without_trust(tmp_path):
    *_, nocs_mesh, _ = write_real_scene(tmp_path / "nocs", "train", model=False)
    pkl = tmp_path / "nocs" / "obj_models" / "real_train.pkl"
    pkl.write_bytes(pickle.dumps({"mug_synth_norm": sample_surface_points(nocs_mesh, 4096, 1)}))
    imp = import_nocs(tmp_path / "nocs", "real_train", tmp_path / "a", intrinsics=K_SYN)
    assert imp.instances == 0 and len(imp.instances_dropped) == 1
    assert "trust_pickles" in imp.instances_dropped[0]["reason"]
    imp = import_nocs(tmp_path / "nocs", "real_train", tmp_path / "b", intrinsics=K_SYN, trust_pickles=True)
    assert imp.instances == 1 and not imp.instances_dropped
    pkl.write_bytes(pickle.dumps({"mug_synth_norm": sample_surface_points(nocs_mesh, 1024, 1)}))  # SPD's count
    imp = import_nocs(tmp_path / "nocs", "real_train", tmp_path / "c", intrinsics=K_SYN, trust_pickles=True)
    assert imp.instances == 0 and "1024 points" in imp.instances_dropped[0]["reason"]


def test_default_intrinsics_must_fit_the_image_size(tmp_path):
    write_real_scene(tmp_path / "nocs", "train")
    with pytest.raises(ValueError, match="intrinsics"):
        import_nocs(tmp_path / "nocs", "real_train", tmp_path / "out")  # 200x160 images, REAL275's K


# ----------------------------------------------------------------------------- docs config


def test_custom_example_config_is_a_data_section():
    path = ROOT / "configs" / "custom-example.yaml"
    raw = yaml.safe_load(path.read_text())
    assert list(raw) == ["data"]
    cfg = load_data_config(path)
    cats = {c.name: c for c in cfg.categories}
    assert all(c.source == "folder" and c.folder is not None and c.scale is not None for c in cats.values())
    assert {c.symmetry for c in cats.values()} == {"none", "y"}


def test_imported_dataset_exports_with_points_only_and_comes_back(bridge, tmp_path):
    exp = export_nocs(bridge["base"] / "imported", tmp_path / "nocs")
    assert exp.frames == 4 and exp.meshes == 0 and exp.models > 0
    assert any("not a drpose data config" in n for n in exp.mesh_notes)
    assert not list((tmp_path / "nocs").rglob("model.obj"))
    imp = import_nocs(tmp_path / "nocs", "camera_train", tmp_path / "again")
    assert imp.frames_converted == 4 and not imp.instances_dropped and not imp.skipped_models
    first, again = bridge["back"], read_all(tmp_path / "again")
    assert len(again["rows"]) == len(first["rows"])
    for a, b in zip(first["rows"], again["rows"]):
        assert (a["frame"], a["index"], a["model"]) == (b["frame"], b["index"], b["model"])
        assert float(rotation_angle_deg(torch.from_numpy(a["R"]), torch.from_numpy(b["R"]))) < 1.0
        assert np.linalg.norm(a["t"] - b["t"]) < 0.002 and abs(b["s"] / a["s"] - 1) < 0.01
    assert validate_dataset(tmp_path / "again", progress=False).ok
