"""End-to-end rendering: ground truth exactness, determinism, partitioning, resume, bad meshes."""
from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import trimesh

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))  # shardfixture, also when imported from a subprocess

from datagen.config import DataConfig, load_data_config  # noqa: E402
from datagen.generate import render_split  # noqa: E402
from datagen.meshes import BadMeshError  # noqa: E402
from datagen.shards import read_dataset_index  # noqa: E402
from datagen.validate import validate_dataset  # noqa: E402
import shardfixture as sf  # noqa: E402
from drpose.geometry import backproject, umeyama  # noqa: E402

SMALL_CAMERA = {"width": 320, "height": 240, "fx": 288.75, "fy": 288.75, "cx": 159.5, "cy": 119.5}


def small_config(**over) -> DataConfig:
    base = {
        "seed": 3,
        "frames": {"train": 6, "val": 2},
        "frames_per_shard": 3,
        "categories": [
            {"name": c, "symmetry": "y" if c in ("bottle", "bowl", "can") else "none", "models": 3}
            for c in ("bottle", "bowl", "camera", "can", "laptop", "mug")
        ],
        "camera": SMALL_CAMERA,
        "scene": {"objects": [3, 5], "distractors": [0, 1]},
    }
    base.update(over)
    return DataConfig.model_validate(base)


def shard_arrays(root: Path) -> dict[str, np.ndarray]:
    out = {}
    for p in sorted(root.glob("shard-*.h5")):
        with h5py.File(p, "r") as f:
            def visit(name, obj):
                if isinstance(obj, h5py.Dataset):
                    out[f"{p.name}/{name}"] = obj.asstr()[...] if obj.dtype.kind == "O" else obj[...]
            f.visititems(visit)
    return out


def iter_instances(root: Path):
    """Yield (K, depth_m, mask, nocs, row dict, model points) for every stored instance."""
    for p in sorted(root.glob("shard-*.h5")):
        with h5py.File(p, "r") as f:
            K = f.attrs["K"]
            g = f["instances"]
            for i in range(len(g["frame"])):
                fr = int(g["frame"][i])
                key = g["model"].asstr()[i]
                yield (K, f["depth"][fr].astype(np.float64) / 1000.0, f["mask"][fr], f["nocs"][fr].astype(np.float64),
                       {k: g[k][i] for k in ("index", "category", "R", "t", "s", "size", "handle_visible",
                                               "visible_pixels")},
                       f[f"models/{key}/points"][...])


def rot_err_deg(R1, R2):
    c = (np.trace(R1 @ R2.T) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def check_pose_recovery(root: Path, min_pixels: int = 100) -> int:
    """Umeyama NOCS -> back-projected depth recovers the stored pose; returns instances checked."""
    checked = 0
    for K, depth, mask, nocs, row, _ in iter_instances(root):
        sel = (mask == row["index"]) & (depth > 0)
        assert int(sel.sum()) == row["visible_pixels"]
        if row["visible_pixels"] < min_pixels:
            continue
        pts, pix = backproject(torch.from_numpy(depth), torch.from_numpy(K), torch.from_numpy(sel))
        src = torch.from_numpy(nocs[pix[:, 0].numpy(), pix[:, 1].numpy()])
        s, R, t = umeyama(src, pts)
        assert abs(float(s) / row["s"] - 1) < 0.005, (float(s), row["s"])
        assert rot_err_deg(R.numpy(), row["R"]) < 0.5
        assert np.linalg.norm(t.numpy() - row["t"]) < 0.001
        checked += 1
    return checked


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "train"
    summary = render_split(small_config(), out, "train", progress=False)
    assert summary.complete and summary.shards_written == 2
    return out


def test_pose_recovery_all_categories(rendered):
    index = read_dataset_index(rendered)
    cats = set()
    for *_, row, _ in iter_instances(rendered):
        cats.add(int(row["category"]))
    assert cats >= {1, 2, 3, 4, 5, 6} or len(cats) >= 4, cats
    assert check_pose_recovery(rendered) >= 10
    assert index["complete"] and index["num_frames"] == 6


def test_masks_depth_nocs_consistent(rendered):
    for p in sorted(rendered.glob("shard-*.h5")):
        with h5py.File(p, "r") as f:
            depth, mask, nocs = f["depth"][...], f["mask"][...], f["nocs"][...].astype(np.float32)
            assert ((mask > 0) <= (depth > 0)).all(), "mask pixel without depth"
            assert (nocs[mask == 0] == 0).all()
            assert np.abs(nocs).max() <= 0.5 + 1e-3
            assert (depth[mask == 0] > 0).any(), "table depth expected"
            idx = f["instances/index"][...]
            frames = f["instances/frame"][...]
            for fr in range(len(depth)):
                present = set(np.unique(mask[fr])) - {0}
                assert present == set(idx[frames == fr].tolist())


def test_nocs_on_model_surface_and_projection(rendered):
    """Non-circular checks: NOCS pixels lie on the model; projected model points land on the mask."""
    for K, depth, mask, nocs, row, points in iter_instances(rendered):
        if row["visible_pixels"] < 100:
            continue
        sel = (mask == row["index"]) & (depth > 0)
        p = nocs[sel]
        tree_d = np.min(np.linalg.norm(p[:500, None, :] - points[None, :, :], axis=-1), axis=1)
        assert np.median(tree_d) < 0.02
        x = row["s"] * points @ row["R"].T + row["t"]
        uv = x[:, :2] / x[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        H, W = mask.shape
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, z = u[inside], v[inside], x[inside, 2]
        visible = (depth[v, u] > 0) & (z <= depth[v, u] + 0.003)
        if visible.sum() < 20:
            continue
        # Silhouette points round onto neighbouring pixels: accept a hit within one pixel.
        own = np.pad(mask == row["index"], 1)
        near = np.zeros_like(own)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                near |= np.roll(np.roll(own, dv, 0), du, 1)
        hit = near[v[visible] + 1, u[visible] + 1]
        assert hit.mean() > 0.97, hit.mean()


def test_completion_points_and_sizes(rendered):
    with h5py.File(sorted(rendered.glob("shard-*.h5"))[0], "r") as f:
        for key in f["models"]:
            pts = f[f"models/{key}/points"][...]
            assert pts.shape[0] >= 2048 and pts.dtype == np.float32
            assert np.abs(pts).max() <= 0.5 + 1e-5
            ext = 2 * np.abs(pts).max(0)  # the origin-centred box (mugs: origin on the body axis)
            assert abs(np.linalg.norm(ext) - 1.0) < 0.05


def test_same_seed_same_arrays_and_partitions(tmp_path, rendered):
    a = tmp_path / "a"
    render_split(small_config(), a, "train", shard_index=0, num_shards=2, progress=False)
    s1 = render_split(small_config(), a, "train", shard_index=1, num_shards=2, progress=False)
    assert s1.complete
    ref, got = shard_arrays(rendered), shard_arrays(a)
    assert ref.keys() == got.keys()
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k], err_msg=k)
    ia, ib = read_dataset_index(rendered), read_dataset_index(a)
    assert [s["sha256"] for s in ia["shards"]] == [s["sha256"] for s in ib["shards"]]


def test_workers_equal_single_process(tmp_path, rendered):
    out = tmp_path / "w"
    render_split(small_config(), out, "train", workers=2, progress=False)
    ref, got = shard_arrays(rendered), shard_arrays(out)
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k], err_msg=k)


def test_resume_after_interruption(tmp_path, rendered):
    out = tmp_path / "r"
    render_split(small_config(), out, "train", progress=False)
    # Simulate a kill mid-shard: the second shard never got renamed, a temp file is left over.
    (out / "shard-00001.h5").rename(out / ".tmp-shard-00001.h5.abc.h5")
    (out / "shard-00001.h5.sha256").unlink()
    first_mtime = (out / "shard-00000.h5").stat().st_mtime_ns
    s = render_split(small_config(), out, "train", progress=False)
    assert s.shards_written == 1 and s.shards_skipped == 1 and s.complete
    assert not list(out.glob(".tmp-*")) and not list(out.glob("*.bad-*"))
    assert (out / "shard-00000.h5").stat().st_mtime_ns == first_mtime  # not redone
    ref, got = shard_arrays(rendered), shard_arrays(out)
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k], err_msg=k)


def _copy_rendered(rendered: Path, dst: Path) -> Path:
    """A copy of the uninterrupted render (and its mesh cache, so resuming skips rebuilding meshes)."""
    shutil.copytree(rendered, dst / "train")
    if (rendered.parent / ".mesh-cache").is_dir():
        shutil.copytree(rendered.parent / ".mesh-cache", dst / ".mesh-cache")
    return dst / "train"


def _damage(p: Path, how: str) -> str:
    """Damage shard ``p``; returns a word the resume log line must contain."""
    if how in ("truncate", "truncate_no_sidecar"):
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])
        if how == "truncate_no_sidecar":
            Path(str(p) + ".sha256").unlink()
            return "cannot be read as HDF5"
        return "sha256 differs"
    if how == "flip":  # 48 bytes inside a depth chunk's data, as in the issue
        sf.flip_chunk(p, "depth", 1)
        return "sha256 differs"
    if how == "old_version":  # a whole shard of another format version, sidecar up to date
        with h5py.File(p, "r+") as h:
            h.attrs["format_version"] = 1
        Path(str(p) + ".sha256").write_text(sf.sha256_file(p) + "\n")
        return "format_version 1"
    raise ValueError(how)


@pytest.mark.parametrize("how", ["truncate", "flip", "old_version", "truncate_no_sidecar"])
def test_resume_sets_a_damaged_shard_aside_and_renders_it_again(tmp_path, rendered, how):
    out = _copy_rendered(rendered, tmp_path)
    why = _damage(out / "shard-00001.h5", how)
    kept = (out / "shard-00000.h5").stat().st_mtime_ns
    lines = []
    s = render_split(small_config(), out, "train", progress=False, log=lines.append)
    assert s.complete and (s.shards_written, s.shards_skipped) == (1, 1)
    named = [ln for ln in lines if "shard-00001.h5" in ln]
    assert len(named) == 1 and named[0].startswith("shard-00001.h5: ") and why in named[0], lines
    assert "moved to shard-00001.h5.bad-1, rendering it again" in named[0]
    assert (out / "shard-00001.h5.bad-1").is_file() and not (out / "shard-00001.h5.bad-1.sha256").exists()
    assert sorted(p.name for p in out.glob("shard-*.h5")) == ["shard-00000.h5", "shard-00001.h5"]
    assert (out / "shard-00000.h5").stat().st_mtime_ns == kept  # the good shard is not redone
    for name in ("shard-00000.h5", "shard-00001.h5"):  # byte-identical to the uninterrupted render
        assert (out / name).read_bytes() == (rendered / name).read_bytes(), name
        assert Path(str(out / name) + ".sha256").read_text() == Path(str(rendered / name) + ".sha256").read_text()
    assert read_dataset_index(out)["shards"] == read_dataset_index(rendered)["shards"]
    rep = validate_dataset(out, progress=False)
    assert rep.ok, rep.summary()


def test_resume_keeps_a_whole_shard_whose_sidecar_is_missing(tmp_path, rendered):
    out = _copy_rendered(rendered, tmp_path)
    (out / "shard-00000.h5.sha256").write_text("not a digest\n")
    (out / "shard-00001.h5.sha256").unlink()
    lines = []
    s = render_split(small_config(), out, "train", progress=False, log=lines.append)
    assert (s.shards_written, s.shards_skipped) == (0, 2) and s.complete and lines == []
    for name in ("shard-00000.h5", "shard-00001.h5"):  # every chunk passed its checksum: digest rewritten
        assert Path(str(out / name) + ".sha256").read_text() == Path(str(rendered / name) + ".sha256").read_text()
    assert read_dataset_index(out)["shards"] == read_dataset_index(rendered)["shards"]


def test_index_leaves_out_a_damaged_shard_of_another_partition(tmp_path, rendered):
    out = _copy_rendered(rendered, tmp_path)
    _damage(out / "shard-00001.h5", "flip")  # partition 1's shard
    lines = []
    s = render_split(small_config(), out, "train", shard_index=0, num_shards=2, progress=False, log=lines.append)
    assert not s.complete and s.shards_written == 0
    assert [e["file"] for e in read_dataset_index(out)["shards"]] == ["shard-00000.h5"]
    assert any(ln.startswith("shard-00001.h5: sha256 differs") and "not listed in dataset.json" in ln
               for ln in lines), lines
    assert (out / "shard-00001.h5").exists()  # not this partition's to move
    s = render_split(small_config(), out, "train", shard_index=1, num_shards=2, progress=False, log=lambda m: None)
    assert s.complete and s.shards_written == 1
    assert read_dataset_index(out)["shards"] == read_dataset_index(rendered)["shards"]


def test_different_seed_differs(tmp_path, rendered):
    out = tmp_path / "d"
    render_split(small_config(seed=4), out, "train", progress=False)
    a, b = shard_arrays(rendered), shard_arrays(out)
    k = "shard-00000.h5/depth"
    assert not np.array_equal(a[k], b[k])


def write_custom_meshes(folder: Path, bad: bool = False) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    # A z-up "spray bottle": cylinder body + offset nozzle box, exported in several formats.
    for i, fmt in enumerate(("obj", "ply", "stl")):
        body = trimesh.creation.cylinder(radius=0.03 + 0.005 * i, height=0.18, sections=24)
        nozzle = trimesh.creation.box((0.05, 0.02, 0.02))
        nozzle.apply_translation([0.03, 0, 0.1])
        trimesh.util.concatenate([body, nozzle]).export(folder / f"spray{i}.{fmt}")
    if bad:
        (folder / "broken.obj").write_text("this is not a mesh\nv 1 2\nf 1 2 3\n")
        (folder / "empty.obj").write_text("# nothing\n")


def custom_config(folder: Path, **over) -> DataConfig:
    over.setdefault("frames", {"train": 3})
    return small_config(
        categories=[{"name": "spray", "symmetry": "none", "source": "folder", "folder": str(folder),
                     "up": "+z", "front": "+x", "scale": [0.15, 0.25], "models": 10}],
        meshes={"val_fraction": 0.0},
        **over,
    )


def test_custom_category_folder(tmp_path):
    folder = tmp_path / "meshes"
    write_custom_meshes(folder)
    out = tmp_path / "custom"
    s = render_split(custom_config(folder), out, "train", progress=False)
    assert s.complete and not s.skipped_meshes
    assert check_pose_recovery(out, min_pixels=100) >= 2


def test_bad_meshes_skipped_and_counted(tmp_path):
    folder = tmp_path / "meshes"
    write_custom_meshes(folder, bad=True)
    out = tmp_path / "bad"
    lines = []
    s = render_split(custom_config(folder), out, "train", progress=False, log=lines.append)
    assert len(s.skipped_meshes) == 2
    assert {Path(m["path"]).name for m in s.skipped_meshes} == {"broken.obj", "empty.obj"}
    assert all("broken.obj" in ln or "empty.obj" in ln for ln in lines if ln.startswith("skipping"))
    assert len(read_dataset_index(out)["skipped_meshes"]) == 2
    with pytest.raises(BadMeshError, match="broken.obj|empty.obj"):
        render_split(custom_config(folder), tmp_path / "strict", "train", progress=False, strict=True)


def test_config_errors_name_the_key(tmp_path):
    from drpose.utils.config import ConfigError

    p = tmp_path / "c.yaml"
    p.write_text("data:\n  seed: 1\n  scene:\n    objets: [1, 2]\n")
    with pytest.raises(ConfigError, match=r"c.yaml: data.scene.objets: unknown key"):
        load_data_config(p)


def test_ci_config_loads():
    cfg = load_data_config(Path(__file__).resolve().parents[1] / "configs" / "ci.yaml")
    assert cfg.frames["train"] > 0 and len(cfg.categories) == 6
    json.dumps(cfg.model_dump(mode="json"))


def test_osmesa_matches_egl(tmp_path):
    """The OSMesa fallback (Debian libosmesa6) renders the same mask and depth as EGL."""
    import subprocess
    import sys

    folder = tmp_path / "meshes"
    write_custom_meshes(folder)
    outs = {}
    for plat in ("egl", "osmesa"):
        out = tmp_path / plat
        code = (
            "import sys; sys.path.insert(0, %r)\n"
            "from pathlib import Path\n"
            "from tests.test_datagen_render import custom_config\n"
            "from datagen.generate import render_split\n"
            "cfg = custom_config(Path(%r), frames={'train': 1}); cfg.render.platform = %r\n"
            "render_split(cfg, Path(%r), 'train', progress=False)\n"
        ) % (str(Path(__file__).resolve().parents[1]), str(folder), plat, str(out))
        env = {**os.environ, "PYOPENGL_PLATFORM": plat}
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        outs[plat] = shard_arrays(out)
    a, b = outs["egl"], outs["osmesa"]
    np.testing.assert_array_equal(a["shard-00000.h5/mask"], b["shard-00000.h5/mask"])
    assert np.abs(a["shard-00000.h5/depth"].astype(int) - b["shard-00000.h5/depth"]).max() <= 1
    assert np.abs(a["shard-00000.h5/color"].astype(int) - b["shard-00000.h5/color"]).mean() < 3.0
