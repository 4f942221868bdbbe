"""Shard integrity (docs/shard-format.md, format version 2): fletcher32 chunk checksums on every
dataset, damaged chunks named by the reader, the digest check on first open (memoised), version-1
shards still readable with one warning, and a full disk that ends in a plain OSError."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import shardfixture as sf  # noqa: E402  (tests/ is on sys.path)
from datagen.config import DataConfig  # noqa: E402
from datagen.generate import render_split  # noqa: E402
from datagen.shards import FrameRecord, build_shard_image, fill_shard, write_shard  # noqa: E402
from datagen.validate import validate_dataset  # noqa: E402
from drpose.data import FrameDataset, InstanceDataset, ShardFormatError, read_dataset, verify_shards  # noqa: E402
from drpose.data import shards as shards_mod  # noqa: E402
from drpose.data.format import (  # noqa: E402
    FORMAT_VERSION, MODEL_POINTS, SHARD_ATTRS, SHARD_SCHEMA, UTF8_FIXED, UTF8_VLEN, dataset_problems, read_sidecar,
    sha256_file,
)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> sf.FixtureInfo:
    return sf.make_dataset(tmp_path_factory.mktemp("integrity") / "ds", num_frames=4, frames_per_shard=2, seed=3)


@pytest.fixture
def ds(base, tmp_path) -> Path:
    """A fresh copy of the fixture dataset to damage."""
    return sf.copy_dataset(base, tmp_path / "ds")


def tiny_config(**over) -> DataConfig:
    base = {
        "seed": 5, "frames": {"train": 4}, "frames_per_shard": 2,
        "categories": [{"name": "can", "symmetry": "y", "models": 2}, {"name": "camera", "models": 2}],
        "camera": {"width": 160, "height": 120, "fx": 144.4, "fy": 144.4, "cx": 79.5, "cy": 59.5},
        "scene": {"objects": [2, 3], "distractors": [0, 1]},
        "meshes": {"val_fraction": 0.0},
    }  # fmt: skip
    base.update(over)
    return DataConfig.model_validate(base)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("render") / "train"
    assert render_split(tiny_config(), out, "train", progress=False, log=lambda m: None).complete
    return out


def datasets_of(path: Path) -> dict[str, tuple[bool, tuple | None]]:
    """Every dataset of a shard -> (fletcher32, chunks)."""
    found = {}

    def visit(key, obj) -> None:  # visititems stops at the first non-None return
        if isinstance(obj, h5py.Dataset):
            found[key] = (obj.fletcher32, obj.chunks)

    with h5py.File(path, "r") as h:
        h.visititems(visit)
    return found


# ------------------------------------------------------------------------- writer
def test_rendered_shard_checksums_every_dataset(rendered):
    meta = json.loads((rendered / "dataset.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION == 2
    for entry in meta["shards"]:
        path = rendered / entry["file"]
        found = datasets_of(path)
        # the small tables and model points too, not only the images
        assert {"color", "nocs", "frame_index", "camera_pose", "instances/model", "instances/R"} <= set(found)
        assert any(k.startswith("models/") and k.endswith("/points") for k in found)
        assert [k for k, (ck, _) in found.items() if not ck] == []
        with h5py.File(path, "r") as h:
            assert h.attrs["format_version"] == 2
            assert h["instances/model"].dtype.kind == "S"  # fixed length: checksummed in its chunks
            assert all(isinstance(m, str) for m in h["instances/model"].asstr()[()])
        # the digest recorded is the digest of the bytes on disk
        assert read_sidecar(path) == entry["sha256"] == sha256_file(path)
    assert validate_dataset(rendered, progress=False).ok


def test_written_shards_follow_the_schema(rendered, tmp_path):
    """The generator writes each schema dataset with the current version's dtype and layout, and
    the schema tells version 1's variable-length model strings from version 2's fixed-length ones."""
    with h5py.File(rendered / "shard-00000.h5", "r") as h:
        sizes: dict[str, int] = {}
        assert list(dataset_problems(h, sizes)) == []
        assert sizes == {"N": 2, "H": 120, "W": 160, "M": h["instances/frame"].shape[0]}
        assert list(SHARD_ATTRS) == [k for k in SHARD_ATTRS if k in h.attrs]
        for spec in SHARD_SCHEMA:
            ds = h[spec.key]
            if spec.dtype == UTF8_FIXED:
                assert h5py.check_string_dtype(ds.dtype).length is not None
            else:
                assert ds.dtype == np.dtype(spec.dtype), spec.key
            assert (ds.compression == "lzf") == spec.per_frame, spec.key
        for key in h["models"]:
            assert h[MODEL_POINTS.key.format(key=key)].dtype == np.dtype(MODEL_POINTS.dtype)
    v1 = sf.make_dataset(tmp_path / "v1", num_frames=1, frames_per_shard=1, seed=1, format_version=1)
    spec = next(s for s in SHARD_SCHEMA if s.key == "instances/model")
    assert (spec.dtype_in(1), spec.dtype_in(2)) == (UTF8_VLEN, UTF8_FIXED)
    with h5py.File(v1.root / "shard-00000.h5", "r") as h:
        assert h5py.check_string_dtype(h["instances/model"].dtype).length is None  # variable length
        assert list(dataset_problems(h, {})) == []


def _records(n: int = 3, seed: int = 0) -> tuple[list[FrameRecord], dict, dict]:
    rng = np.random.default_rng(seed)
    H, W = 24, 32
    frames = []
    for i in range(n):
        rows = [{"index": k, "category": k, "model": f"m{k}", "R": np.eye(3), "t": np.array([0, 0, 0.5 + k]),
                 "s": 0.2, "size": np.full(3, 3 ** -0.5), "handle_visible": True, "visible_pixels": 10 * k}
                for k in range(1, 1 + i)]  # frame 0 has no instances
        frames.append(FrameRecord(i, rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                                  rng.integers(0, 4000, (H, W), dtype=np.uint16),
                                  rng.integers(0, 3, (H, W), dtype=np.uint8),
                                  rng.uniform(-0.5, 0.5, (H, W, 3)).astype(np.float32), np.eye(4), rows))
    models = {f"m{k}": {"points": rng.uniform(-0.5, 0.5, (2048, 3)).astype(np.float32), "category": "can",
                        "source": "test"} for k in (1, 2)}
    attrs = {"K": np.eye(3), "width": W, "height": H, "split": "train", "first_frame": 0}
    return frames, models, attrs


def test_in_memory_build_equals_a_file_written_by_hdf5(tmp_path):
    frames, models, attrs = _records()
    image = build_shard_image(frames, models, attrs)
    with h5py.File(tmp_path / "disk.h5", "w", track_order=True) as f:
        fill_shard(f, frames, models, attrs)
    assert (tmp_path / "disk.h5").read_bytes() == image  # byte for byte
    assert build_shard_image(frames, models, attrs) == image  # deterministic
    digest = write_shard(tmp_path / "shard-00000.h5", frames, models, attrs)
    assert digest == hashlib.sha256(image).hexdigest() == sha256_file(tmp_path / "shard-00000.h5")
    with h5py.File(tmp_path / "shard-00000.h5", "r") as h:  # and the content is what was given
        np.testing.assert_array_equal(h["depth"][()], np.stack([f.depth_mm for f in frames]))
        np.testing.assert_array_equal(h["nocs"][()], np.stack([f.nocs for f in frames]).astype(np.float16))
        assert h["instances/model"].asstr()[()].tolist() == ["m1", "m1", "m2"]
        assert h["instances/frame"][()].tolist() == [1, 2, 2]
        np.testing.assert_array_equal(h["models/m2/points"][()], models["m2"]["points"])


def test_shard_without_instances(tmp_path):
    frames, _, attrs = _records(n=1)  # one frame, no instance rows, no models
    write_shard(tmp_path / "shard-00000.h5", frames, {}, attrs)
    found = datasets_of(tmp_path / "shard-00000.h5")
    assert all(ck for ck, _ in found.values()) and "instances/model" in found
    with h5py.File(tmp_path / "shard-00000.h5", "r") as h:
        assert h["instances/model"].shape == (0,) and h["instances/R"].shape == (0, 3, 3)
        assert h["instances/model"].asstr()[()].tolist() == []


# ------------------------------------------------------------------------- reader
def test_damaged_depth_chunk_names_shard_key_and_frame(ds):
    dset = InstanceDataset([ds])
    i = next(j for j in range(len(dset)) if dset.describe(j)["shard"].endswith("shard-00001.h5"))
    fr = dset.describe(i)["frame"]
    before = dset[i]
    sf.flip_chunk(ds / "shard-00001.h5", "depth", fr)
    dset = InstanceDataset([ds])  # the tables are intact: construction still works
    with pytest.raises(ShardFormatError) as e:
        dset[i]
    msg = str(e.value)
    assert f"{ds / 'shard-00001.h5'}: not a valid shard: cannot read 'depth' of frame {fr}" in msg
    assert "validate" in msg and "re-render" in msg and "\n" not in msg
    other = next(j for j in range(len(dset)) if dset.describe(j)["shard"].endswith("shard-00000.h5"))
    assert dset[other]["points"].shape == before["points"].shape  # other shards still read


def test_damaged_nocs_chunk_fails_frame_reads_of_that_frame_only(ds):
    sf.flip_chunk(ds / "shard-00000.h5", "nocs", 1)
    with pytest.raises(ShardFormatError, match=r"shard-00000.h5: not a valid shard: cannot read 'nocs' of frame 1"):
        FrameDataset(ds, load_nocs=True)[1]
    assert FrameDataset(ds, load_nocs=True)[0]["nocs"].shape[-1] == 3  # frame 0's chunk is intact
    assert FrameDataset(ds)[1]["depth"].ndim == 2  # without NOCS frame 1 reads
    rep = validate_dataset(ds, progress=False)  # and validate names it too (the sha256 layer)
    assert any("shard-00000.h5" in f and "sha256" in f for f in rep.failures)


def test_damaged_instance_table_is_named(ds):
    sf.flip_chunk(ds / "shard-00001.h5", "instances/category", 0, nbytes=4)
    with pytest.raises(ShardFormatError, match=r"shard-00001.h5: not a valid shard: cannot read 'instances/category'"):
        InstanceDataset([ds])


def test_unknown_format_version_is_refused(ds):
    meta = json.loads((ds / "dataset.json").read_text())
    meta["format_version"] = 3
    (ds / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(ShardFormatError, match=r"dataset.json: format_version 3 is not supported"):
        read_dataset(ds)
    with pytest.raises(ShardFormatError, match=r"dataset.json: format_version 3 is not supported"):
        verify_shards(ds, progress=False)


def test_version_1_shards_read_with_one_warning_per_directory(tmp_path):
    info = sf.make_dataset(tmp_path / "v1", num_frames=4, frames_per_shard=2, seed=3, format_version=1)
    assert not any(ck for ck, _ in datasets_of(info.root / "shard-00000.h5").values())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        inst = InstanceDataset([info.root])
        frames = FrameDataset(info.root)
        read_dataset(info.root)
    lines = [str(w.message) for w in caught]
    assert lines == [f"{info.root}: format_version 1 shards carry no per-chunk checksums; re-render to get them"]
    assert len(inst) > 0 and len(frames) == 4 and inst[0]["points"].shape == (1024, 3)
    assert validate_dataset(info.root, progress=False).ok
    shutil.copytree(info.root, tmp_path / "v1b")  # another directory: its own warning
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        InstanceDataset([tmp_path / "v1b"])
    assert len(caught) == 1 and "v1b" in str(caught[0].message)


def test_current_version_reads_without_warning(ds):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(InstanceDataset([ds])) > 0


# ------------------------------------------------------------------------- verify_shards
def test_verify_shards_hashes_once_and_catches_a_changed_shard(ds, monkeypatch):
    calls = []
    real = shards_mod.sha256_file
    monkeypatch.setattr(shards_mod, "sha256_file", lambda p, **kw: calls.append(Path(p).name) or real(p, **kw))
    res = verify_shards(ds, progress=False)
    assert (res["shards"], res["hashed"]) == (2, 2) and res["bytes"] > 0
    again = verify_shards(ds, progress=False)  # a later stage of the same process
    assert (again["hashed"], again["bytes"]) == (0, 0)
    assert calls == ["shard-00000.h5", "shard-00001.h5"]
    sf.flip_byte(ds / "shard-00001.h5")  # same size, new mtime: hashed again, and caught
    with pytest.raises(ShardFormatError) as e:
        verify_shards(ds, progress=False)
    assert str(e.value).startswith(f"{ds / 'shard-00001.h5'}: not a valid shard: sha256 does not match dataset.json")
    assert "validate" in str(e.value) and calls[-1] == "shard-00001.h5" and len(calls) == 3


def test_verify_shards_missing_shard_and_bad_index(ds):
    (ds / "shard-00000.h5").unlink()
    with pytest.raises(ShardFormatError, match=r"shard-00000.h5: shard listed in dataset.json is missing"):
        verify_shards(ds, progress=False)
    meta = json.loads((ds / "dataset.json").read_text())
    meta["shards"] = [{"file": "shard-00001.h5"}]
    (ds / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(ShardFormatError, match=r"dataset.json: 'shards' must list file and sha256"):
        verify_shards(ds, progress=False)


def test_stage_data_dir_verifies_unless_opted_out(ds, tmp_path):
    from pipelines.stages import data_dir

    run = tmp_path / "run"
    (run / "data").mkdir(parents=True)
    shutil.move(str(ds), run / "data" / "train")
    logged = []
    ctx = SimpleNamespace(run_dir=run, cfg=SimpleNamespace(verify_shards=True), is_main=True,
                          log=lambda event, **kw: logged.append((event, kw)))
    assert data_dir(ctx, "train") == run / "data" / "train"
    assert logged and logged[0][0] == "verify_shards" and logged[0][1]["shards"] == 2
    sf.flip_chunk(run / "data" / "train" / "shard-00000.h5", "depth", 0)
    with pytest.raises(ShardFormatError, match=r"train/shard-00000.h5: not a valid shard: sha256 does not match"):
        data_dir(ctx, "train")
    ctx.cfg.verify_shards = False  # the opt-out for datasets too large to hash
    assert data_dir(ctx, "train") == run / "data" / "train"


# ------------------------------------------------------------------------- full disk
def _fail_writes_under(monkeypatch, folder: Path, name_part: str = "") -> list[int]:
    """Make os.write on files in ``folder`` (names containing ``name_part``) write a little,
    then fail with ENOSPC, as a filling disk does. Returns the byte counts written."""
    real = os.write
    written: list[int] = []

    def write(fd, data):
        target = os.readlink(f"/proc/self/fd/{fd}")
        if target.startswith(str(folder)) and name_part in Path(target).name:
            if not written:
                written.append(real(fd, bytes(memoryview(data)[:1000])))
                return written[-1]
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd, data)

    monkeypatch.setattr(os, "write", write)
    return written


def _assert_clean_enospc(err: OSError, shard: Path) -> None:
    assert type(err) is OSError and err.errno == errno.ENOSPC and err.filename == str(shard)
    assert str(err) == f"[Errno {errno.ENOSPC}] No space left on device: '{shard}'"
    assert not list(shard.parent.glob(".tmp-*"))  # no partial file left
    assert not shard.exists() and read_sidecar(shard) is None


def test_full_disk_on_write_is_a_plain_oserror(tmp_path, monkeypatch, capfd):
    frames, models, attrs = _records()
    first = tmp_path / "shard-00000.h5"
    digest = write_shard(first, frames, models, attrs)
    written = _fail_writes_under(monkeypatch, tmp_path, "shard-00001")
    shard = tmp_path / "shard-00001.h5"
    with pytest.raises(OSError) as e:
        write_shard(shard, frames, models, attrs)
    assert written == [1000]  # it failed part-way, not before writing
    _assert_clean_enospc(e.value, shard)
    assert sha256_file(first) == digest == read_sidecar(first)  # the finished shard is intact
    assert "HDF5" not in capfd.readouterr().err


def test_full_disk_while_rendering_then_resume_equals_uninterrupted(tmp_path, monkeypatch, rendered, capfd):
    out = tmp_path / "train"
    _fail_writes_under(monkeypatch, tmp_path, "shard-00001")
    with pytest.raises(OSError) as e:
        render_split(tiny_config(), out, "train", progress=False, log=lambda m: None)
    _assert_clean_enospc(e.value, out / "shard-00001.h5")
    assert "HDF5" not in capfd.readouterr().err
    assert read_sidecar(out / "shard-00000.h5") == sha256_file(out / "shard-00000.h5")
    monkeypatch.undo()  # space freed: resume
    s = render_split(tiny_config(), out, "train", progress=False, log=lambda m: None)
    assert s.complete and (s.shards_written, s.shards_skipped) == (1, 1)
    for name in ("shard-00000.h5", "shard-00001.h5"):
        assert (out / name).read_bytes() == (rendered / name).read_bytes()
    ref, got = (json.loads((d / "dataset.json").read_text())["shards"] for d in (rendered, out))
    assert got == ref


def test_full_disk_on_a_real_small_tmpfs(small_disk):
    """A 2 MiB tmpfs: the first shard fits, the second (incompressible pixels) does not."""
    mnt = small_disk(2 << 20)
    small, models, attrs = _records(n=2)
    first = mnt / "shard-00000.h5"
    digest = write_shard(first, small, models, attrs)
    big, _, _ = _records(n=2)
    rng = np.random.default_rng(1)
    for f in big:  # 640x480 noise: ~0.9 MiB a frame even after LZF
        f.color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        f.depth_mm = rng.integers(0, 65535, (480, 640), dtype=np.uint16)
        f.mask = np.zeros((480, 640), np.uint8)
        f.nocs = np.zeros((480, 640, 3), np.float32)
    shard = mnt / "shard-00001.h5"
    with pytest.raises(OSError) as e:
        write_shard(shard, big, models, {**attrs, "width": 640, "height": 480})
    assert type(e.value) is OSError and e.value.errno == errno.ENOSPC and e.value.filename == str(shard)
    assert not list(mnt.glob(".tmp-*")) and not shard.exists()
    assert sha256_file(first) == digest  # intact
    assert shutil.disk_usage(mnt).used < 1 << 20  # the partial temp file's space is free again
