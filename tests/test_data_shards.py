"""drpose.data.shards: sample geometry, resampling, determinism, augmentation, lazy handles, errors.

Most tests use the exact ray-cast fixture (tests/shardfixture.py); one module-scoped dataset
is rendered by datagen itself to check the real writer's shards read the same way.
"""
from __future__ import annotations

import os
import pickle
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose.data import FrameDataset, InstanceDataset, ShardFormatError, collate_instances  # noqa: E402
from drpose.data.observed import resample_indices  # noqa: E402
from drpose.data.symmetry import canonical_yaw_map  # noqa: E402


@pytest.fixture(scope="module")
def fixture_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("fixture") / "train"
    info = shardfixture.make_dataset(root, num_frames=6, frames_per_shard=2, seed=4)
    return root, info


@pytest.fixture(scope="module")
def rendered_ds(tmp_path_factory):
    """Four frames rendered by datagen from folder meshes (one category 'spray')."""
    import trimesh

    from datagen.config import DataConfig
    from datagen.generate import render_split

    base = tmp_path_factory.mktemp("rendered")
    meshdir = base / "meshes"
    meshdir.mkdir()
    trimesh.creation.cylinder(radius=0.3, height=1.0, sections=24).export(meshdir / "a.obj")
    trimesh.creation.box(extents=(0.5, 0.4, 1.0)).export(meshdir / "b.obj")
    trimesh.creation.cylinder(radius=0.4, height=0.7, sections=24).export(meshdir / "c.obj")
    cfg = DataConfig.model_validate({
        "seed": 1, "frames": {"train": 4}, "frames_per_shard": 2,
        "camera": {"width": 160, "height": 120, "fx": 144.4, "fy": 144.4, "cx": 79.5, "cy": 59.5},
        "categories": [{"name": "spray", "source": "folder", "folder": str(meshdir), "up": "+z",
                        "scale": [0.15, 0.25]}],
        "meshes": {"val_fraction": 0.0},
    })
    render_split(cfg, base / "train", "train", progress=False, log=lambda *a: None)
    return base / "train"


def gt_points(sample: dict, which: str = "nocs") -> torch.Tensor:
    """s R x_nocs + t for the sample's NOCS (N,3)."""
    x = sample[which].double()
    return sample["s"].double() * x @ sample["R"].double().T + sample["t"].double()


def rows_are_members(P: torch.Tensor, F: torch.Tensor) -> bool:
    """Whether every row of P (N,3) equals some row of F (M,3) bit for bit.

    Membership is exact by construction (resampling picks rows), so it is tested with equality:
    a distance through cdist's matrix-multiply path rounds differently per BLAS kernel."""
    return bool((P[:, None, :] == F[None, :, :]).all(-1).any(1).all())


def check_sample_geometry(s: dict, tol: float = 2e-3) -> None:
    P = s["points"].double()
    assert P.shape == (1024, 3) and s["nocs"].shape == (1024, 3)
    assert (gt_points(s) - P).norm(dim=1).max() < tol  # back-projection lands on the posed NOCS
    F = s["full_points"].double()
    assert F.shape[0] <= 6000 and s["full_nocs"].shape == F.shape
    assert (gt_points(s, "full_nocs") - F).norm(dim=1).max() < tol
    assert rows_are_members(P, F)  # the resampled set is drawn from the full set
    assert s["model_points"].shape == (1024, 3) and s["model_points"].abs().max() <= 0.5 + 1e-6
    c, D = s["norm_center"].double(), s["norm_scale"].double()
    assert torch.allclose(c, P.mean(0), atol=1e-6)
    assert ((P - c) / D).norm(dim=1).max() == pytest.approx(0.5, abs=1e-5)
    # the complete shape in the sample's (canonical) object frame: the model points themselves,
    # or for a canonicalised symmetric instance the model turned about its y axis (the shape
    # target is never turned, the pose is)
    X = ((s["complete_points"].double() * D + c - s["t"].double()) / s["s"].double()) @ s["R"].double()
    model = s["model_points"].double()
    if bool(s["symmetric"]):
        assert torch.allclose(X[:, 1], model[:, 1], atol=1e-5)
        assert torch.allclose(X[:, [0, 2]].norm(dim=1), model[:, [0, 2]].norm(dim=1), atol=1e-5)
    else:
        assert torch.allclose(X, model, atol=1e-5)
    sRT = s["sRT"].double()
    assert torch.allclose(sRT[:3, :3], s["s"].double() * s["R"].double(), atol=1e-6)
    assert torch.allclose(sRT[:3, 3], s["t"].double()) and sRT[3].tolist() == [0, 0, 0, 1]


def test_samples_backproject_to_the_posed_nocs(fixture_ds):
    root, info = fixture_ds
    ds = InstanceDataset([root])
    assert ds.categories == ["can", "camera", "mug"]
    expect = [i for i in info.instances if i["category"] > 0 and i["visible_pixels"] >= 32]
    assert len(ds) == len(expect) > 5
    for i in range(len(ds)):
        s = ds[i]
        check_sample_geometry(s)
        desc = ds.describe(i)
        row = next(e for e in expect if e["shard"] == Path(desc["shard"]).name and e["index"] == desc["instance"]
                   and e["frame"] == ds.shards[int(s["shard"])].first_frame + int(s["frame"]))
        assert ds.categories[int(s["category"])] == shardfixture.CATEGORIES[row["category"] - 1]["name"]
        assert bool(s["handle_visible"]) == row["handle_visible"]
        assert s["full_points"].shape[0] == min(row["visible_pixels"], 6000)
        name = ds.categories[int(s["category"])]
        assert bool(s["symmetric"]) == (name == "can")  # mugs keep true NOCS, handle or not (SGPA)


def test_category_selection_and_min_points(fixture_ds):
    root, info = fixture_ds
    mugs = InstanceDataset([root], categories=["mug"])
    assert mugs.categories == ["mug"] and len(mugs) == sum(
        1 for i in info.instances if i["category"] == 3 and i["visible_pixels"] >= 32)
    assert all(int(mugs[i]["category"]) == 0 for i in range(len(mugs)))
    two = InstanceDataset([root, root], categories=["mug", "can"])  # roots concatenate
    assert len(two) == 2 * len(InstanceDataset([root], categories=["mug", "can"]))
    strict = InstanceDataset([root], min_points=10**6)
    assert len(strict) == 0
    with pytest.raises(ValueError, match=r"categories \['bottle'\] are in none of the datasets"):
        InstanceDataset([root], categories=["bottle", "mug"])


def test_resampling_wrap_padding_and_full_cap(fixture_ds):
    root, _ = fixture_ds
    small = min(range(len(InstanceDataset([root]))), key=lambda i: InstanceDataset([root])[i]["full_points"].shape[0])
    ds = InstanceDataset([root], n_points=8000)
    s = ds[small]
    L = s["full_points"].shape[0]
    assert L < 8000
    reps = s["points"].reshape(-1, 3)
    assert torch.equal(reps[:L], s["full_points"])  # all pixels in order, then cyclic repetition
    assert torch.equal(reps[L:2 * L], s["full_points"][: min(L, 8000 - L)])
    capped = InstanceDataset([root], max_source_points=50, n_points=20)
    c = capped[small]
    assert c["full_points"].shape == (50, 3) and c["points"].shape == (20, 3)
    assert rows_are_members(c["points"], c["full_points"])
    i = resample_indices(10, 4, np.random.default_rng(0))
    assert len(set(i.tolist())) == 4 and list(i) == sorted(i)
    assert resample_indices(3, 7, np.random.default_rng(0)).tolist() == [0, 1, 2, 0, 1, 2, 0]


def test_determinism_and_epochs(fixture_ds):
    root, _ = fixture_ds
    a, b = InstanceDataset([root], seed=3, n_points=256), InstanceDataset([root], seed=3, n_points=256)
    for i in (0, len(a) - 1):
        for k in ("points", "full_points", "model_points", "complete_points"):
            assert torch.equal(a[i][k], b[i][k])
    big = max(range(len(a)), key=lambda i: a[i]["full_points"].shape[0])
    assert a[big]["full_points"].shape[0] > 256  # so `points` is a random subset
    e0 = a[big]["points"]
    a.set_epoch(1)
    assert not torch.equal(a[big]["points"], e0)  # a new random subset each epoch
    assert not torch.equal(a[0]["model_points"], b[0]["model_points"])
    a.set_epoch(0)
    assert torch.equal(a[big]["points"], e0)
    assert not torch.equal(InstanceDataset([root], seed=4, n_points=256)[big]["points"], e0)


def test_augmentation(fixture_ds):
    root, _ = fixture_ds
    plain, aug = InstanceDataset([root]), InstanceDataset([root], augment=True)
    for i in range(len(plain)):
        p, q = plain[i], aug[i]
        shift = q["t"].double() - p["t"].double()
        assert shift.abs().max() <= 0.01 and shift.abs().min() > 0
        assert torch.equal(p["R"], q["R"]) and torch.equal(p["nocs"], q["nocs"])  # same pixels, same GT
        # observation = posed NOCS (with the shifted t) + jitter (<= 5 mm per axis) + depth rounding
        err = (gt_points(q) - q["points"].double()).abs().max()
        assert err < 0.005 + 2e-3
        jit = q["points"].double() - p["points"].double() - shift
        assert jit.abs().max() <= 0.005 + 1e-6 and jit.std() > 2e-4
        assert torch.allclose(q["sRT"][:3, 3], q["t"])


def test_collate_pads_full_points(fixture_ds):
    root, _ = fixture_ds
    ds = InstanceDataset([root])
    items = [ds[i] for i in range(4)]
    b = collate_instances(items)
    lens = [it["full_points"].shape[0] for it in items]
    assert b["points"].shape == (4, 1024, 3) and b["category"].shape == (4,)
    assert b["full_points"].shape == (4, max(lens), 3) and b["full_lengths"].tolist() == lens
    for j, L in enumerate(lens):
        assert torch.equal(b["full_points"][j, :L], items[j]["full_points"])
        assert b["full_mask"][j].sum() == L and b["full_points"][j, L:].abs().sum() == 0


def test_handles_are_lazy_per_process(fixture_ds, monkeypatch):
    root, _ = fixture_ds
    ds = InstanceDataset([root])
    assert ds._files.open_count == 0  # construction reads the tables and closes every file
    first = ds[0]
    assert ds._files.open_count == 1
    h = ds._files.get(int(first["shard"]))
    real_pid = os.getpid()
    monkeypatch.setattr(os, "getpid", lambda: real_pid + 1)  # as seen from a forked worker
    assert ds._files.open_count == 0
    assert torch.equal(ds[0]["points"], first["points"])
    assert ds._files.get(int(first["shard"])) is not h  # reopened, the parent's handle untouched
    monkeypatch.undo()
    assert h.id.valid  # the parent's handle was not closed by the "child"
    state = pickle.loads(pickle.dumps(ds))  # spawn workers receive paths only
    assert state._files.open_count == 0 and torch.equal(state[0]["points"], first["points"])


def test_dataloader_workers_match_single_process(fixture_ds):
    root, _ = fixture_ds
    ds = InstanceDataset([root], augment=True, seed=2)
    ds.set_epoch(3)
    ds[0]  # the parent holds an open handle when the workers fork
    kw = dict(batch_size=3, shuffle=False, collate_fn=collate_instances)
    one = list(torch.utils.data.DataLoader(ds, num_workers=0, **kw))
    two = list(torch.utils.data.DataLoader(ds, num_workers=2, **kw))
    assert len(one) == len(two)
    for x, y in zip(one, two):
        assert x.keys() == y.keys()
        for k in x:
            assert torch.equal(x[k], y[k]), k


def test_corrupt_and_incomplete_shards_are_named(fixture_ds, tmp_path):
    src, _ = fixture_ds

    def copy(name):
        dst = tmp_path / name
        shutil.copytree(src, dst)
        return dst

    empty = copy("empty")
    (empty / "shard-00001.h5").write_bytes(b"")
    with pytest.raises(ShardFormatError, match=r"empty/shard-00001.h5: not a valid shard: empty file"):
        InstanceDataset([empty])
    trunc = copy("trunc")
    data = (trunc / "shard-00000.h5").read_bytes()
    (trunc / "shard-00000.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardFormatError, match=r"trunc/shard-00000.h5: not a valid shard: cannot open as HDF5"):
        InstanceDataset([trunc])
    garbage = copy("garbage")
    (garbage / "shard-00002.h5").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ShardFormatError, match=r"garbage/shard-00002.h5: not a valid shard"):
        FrameDataset(garbage)
    nokey = copy("nokey")
    with shardfixture.edit_shard(nokey, "shard-00001.h5") as h:
        del h["instances/R"]
    with pytest.raises(ShardFormatError, match=r"shard-00001.h5: not a valid shard: missing dataset 'instances/R'"):
        InstanceDataset([nokey])
    nomodel = copy("nomodel")
    with shardfixture.edit_shard(nomodel, "shard-00000.h5") as h:
        key = h["instances/model"].asstr()[0]
        del h[f"models/{key}"]
    with pytest.raises(ShardFormatError, match=rf"shard-00000.h5: not a valid shard: instance model '{key}'"):
        InstanceDataset([nomodel])
    noattr = copy("noattr")
    with shardfixture.edit_shard(noattr, "shard-00000.h5") as h:
        del h.attrs["K"]
    with pytest.raises(ShardFormatError, match=r"shard-00000.h5: not a valid shard: missing attribute 'K'"):
        InstanceDataset([noattr])
    badcat = copy("badcat")
    with shardfixture.edit_shard(badcat, "shard-00001.h5") as h:
        h["instances/category"][0] = 9
    with pytest.raises(ShardFormatError, match=r"shard-00001.h5: not a valid shard: 'instances/category' has ids \[9\]"):
        InstanceDataset([badcat])
    gone = copy("gone")
    (gone / "shard-00002.h5").unlink()
    with pytest.raises(ShardFormatError, match=r"gone/shard-00002.h5: shard listed in dataset.json is missing"):
        InstanceDataset([gone])
    with pytest.raises(ShardFormatError, match=r"dataset.json: no dataset.json"):
        InstanceDataset([tmp_path / "nowhere"])


def test_frame_dataset(fixture_ds):
    root, info = fixture_ds
    fd = FrameDataset(root)
    assert len(fd) == info.num_frames
    n_inst = 0
    for i in range(len(fd)):
        fr = fd[i]
        assert fr["frame_index"] == i and fr["depth"].dtype == torch.float32
        with h5py.File(root / fr["shard"], "r") as h:
            raw = h["depth"][fr["shard_frame"]]
        assert torch.allclose(fr["depth"], torch.from_numpy(raw.astype(np.float32) / 1000))
        inst = fr["instances"]
        expect = [r for r in info.instances if r["frame"] == i and r["category"] > 0]
        assert inst["index"].tolist() == [r["index"] for r in expect]
        assert inst["model"] == [r["model"] for r in expect] and (inst["category"] > 0).all()
        assert inst["sRT"].shape == (len(expect), 4, 4)
        n_inst += len(expect)
    assert n_inst > 0
    all_rows = FrameDataset(root, include_distractors=True, load_color=True, load_nocs=True)
    assert sum(len(all_rows[i]["instances"]["index"]) for i in range(len(fd))) == sum(
        1 for r in info.instances if r["frame"] < info.num_frames)
    assert all_rows[0]["color"].shape == (info.height, info.width, 3)


def test_rendered_dataset_reads_the_same_way(rendered_ds):
    ds = InstanceDataset([rendered_ds])
    assert ds.categories == ["spray"] and len(ds) > 0
    for i in range(len(ds)):
        check_sample_geometry(ds[i])
    fd = FrameDataset(rendered_ds)
    assert len(fd) == 4
    fr = fd[1]
    k = int(fr["instances"]["index"][0])
    assert ((fr["mask"] == k) & (fr["depth"] > 0)).sum() == fr["instances"]["visible_pixels"][0]


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


@pytest.mark.parametrize("tilt,yaw", [(0.0, 0.0), (0.7, 2.5), (-1.2, -3.0), (0.3, np.pi)])
def test_canonical_yaw_map_removes_the_yaw(tilt, yaw):
    R = _rx(tilt) @ _ry(yaw)
    M = canonical_yaw_map(R)
    assert np.allclose(M @ M.T, np.eye(3)) and np.isclose(np.linalg.det(M), 1.0)
    assert np.allclose(M[1], [0, 1, 0]) and np.allclose(M[:, 1], [0, 1, 0])  # about y only
    assert np.allclose(R @ M, _rx(tilt), atol=1e-9)  # every yaw of the same view maps to one pose
    # the pose of a point is unchanged: s R x + t = s (R M) (x @ M) row-wise
    x = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(x @ R.T, (x @ M) @ (R @ M).T)


def test_canonical_yaw_map_rejects_bad_shapes_and_degenerate_input():
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        canonical_yaw_map(np.eye(2))
    side = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera x along the symmetry axis
    assert np.allclose(canonical_yaw_map(side), np.eye(3))


def _rotvec(v: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(v).as_matrix()


def _tabletop_pose(rng: np.random.Generator, tilt_deg: float = 8.0) -> np.ndarray:
    """(3,3) object -> camera rotation of an upright object seen from 15-75 deg elevation (camera
    y down, z forward), tilted by at most ``tilt_deg`` about a random horizontal axis, any yaw."""
    elev = rng.uniform(np.radians(15), np.radians(75))
    az, tilt = rng.uniform(0, 2 * np.pi), rng.uniform(0, np.radians(tilt_deg))
    lean = _rotvec(tilt * np.array([np.cos(az), 0.0, np.sin(az)]))
    return np.diag([1.0, -1.0, -1.0]) @ _rx(elev) @ lean @ _ry(rng.uniform(0, 2 * np.pi))


def test_canonical_yaw_is_well_conditioned_for_tilted_objects():
    """The canonical x axis stays near the camera's x axis and moves no more than the pose does.
    SGPA's rule (maximal R'00 + R'22) fails both on these poses: its yaw term weighs about
    1 - cos(elevation), so the canonical x axis strays by up to 60 deg and a 2 deg pose change
    moves the canonical pose by up to 25 deg (docs/status.md)."""
    rng = np.random.default_rng(0)
    worst_dev = worst_move = 0.0
    for _ in range(2000):
        R = _tabletop_pose(rng)
        Rc = R @ canonical_yaw_map(R)
        worst_dev = max(worst_dev, np.degrees(np.arccos(np.clip(Rc[0, 0], -1, 1))))
        axis = rng.normal(size=3)
        P = _rotvec(axis / np.linalg.norm(axis) * np.radians(2.0))
        Rp = P @ R
        D = (Rp @ canonical_yaw_map(Rp)).T @ (P @ Rc)  # canonical(P R) against P canonical(R)
        worst_move = max(worst_move, np.degrees(np.arccos(np.clip((np.trace(D) - 1) / 2, -1, 1))))
    assert worst_dev < 9.0  # the tilt (8 deg) plus the elevation's small share
    assert worst_move < 2.5  # a 2 deg change of the pose, not several times it


def test_symmetric_instances_are_canonicalised(fixture_ds):
    root, _ = fixture_ds
    on, off = InstanceDataset([root]), InstanceDataset([root], canonical_symmetry=False)
    seen = 0
    for i in range(len(on)):
        a, b = on[i], off[i]
        check_sample_geometry(a)  # still a valid pose of the same observation
        assert torch.equal(a["points"], b["points"])
        if bool(a["symmetric"]):
            seen += 1
            R = a["R"].double().numpy()
            assert np.allclose(canonical_yaw_map(R), np.eye(3), atol=1e-6)  # already yaw-free
            # the NOCS moved by a rotation about y: heights kept, radii kept
            assert torch.allclose(a["nocs"][:, 1], b["nocs"][:, 1], atol=1e-6)
            assert torch.allclose(a["nocs"][:, [0, 2]].norm(dim=1), b["nocs"][:, [0, 2]].norm(dim=1), atol=1e-5)
        else:
            assert torch.equal(a["nocs"], b["nocs"]) and torch.equal(a["R"], b["R"])
        # the shape targets never turn: they stay in the category prior's frame
        assert torch.equal(a["model_points"], b["model_points"])
        assert torch.equal(a["complete_points"], b["complete_points"])
    assert seen > 0


def test_mugs_with_a_hidden_handle_keep_their_true_nocs(fixture_ds):
    """SGPA canonicalises bottle, bowl and can only: a mug's NOCS target is its true NOCS
    whether its handle is visible or not (the evaluation still scores hidden-handle mugs as
    symmetric)."""
    root, _ = fixture_ds
    on, off = InstanceDataset([root], categories=["mug"]), InstanceDataset([root], categories=["mug"],
                                                                            canonical_symmetry=False)
    hidden = 0
    for i in range(len(on)):
        a, b = on[i], off[i]
        hidden += not bool(a["handle_visible"])
        assert not bool(a["symmetric"])
        assert torch.equal(a["nocs"], b["nocs"]) and torch.equal(a["R"], b["R"])
    assert hidden > 0, "the fixture needs a mug with a hidden handle"
