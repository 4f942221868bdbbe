"""drpose.data.frame_cache.FrameCache and the datasets that read through it: the same arrays
and the same samples with and without it, within its budget, as independent copies."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose.data.crops import InstanceCropDataset  # noqa: E402
from drpose.data.frame_cache import FrameCache  # noqa: E402
from drpose.data.segmentation import SegmentationDataset  # noqa: E402
from drpose.data.shards import ShardFormatError  # noqa: E402

CATS = ["can", "camera", "mug"]  # the shard fixture's categories
H, W = 120, 160
FRAME_BYTES = H * W * 3  # a colour frame, uint8
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("fc") / "train"
    shardfixture.make_dataset(r, num_frames=4, frames_per_shard=2, width=W, height=H, seed=4)
    return r


def first_shard(root: Path) -> Path:
    return sorted(root.glob("*.h5"))[0]


def test_reads_equal_the_shard_whole_or_windowed_and_are_copies(root):
    path = first_shard(root)
    cache = FrameCache(mb=1.0)
    win = (slice(10, 50), slice(20, 90))
    with h5py.File(path, "r") as f:
        truth = {k: f[k][1] for k in ("color", "depth", "mask")}
        for key, want in truth.items():
            got = cache.read(f, path, key, 1)  # miss: decoded and kept
            assert got.dtype == want.dtype and np.array_equal(got, want)
            again = cache.read(f, path, key, 1, win)  # hit: a window of the kept frame
            assert np.array_equal(again, want[win])
        assert len(cache) == 3 and cache.misses == 3 and cache.hits == 3
        assert cache.bytes == sum(a.nbytes for a in truth.values())
        # what it hands out is the caller's to change
        a = cache.read(f, path, "color", 1)
        a[:] = 0
        assert a.flags.writeable and np.array_equal(cache.read(f, path, "color", 1), truth["color"])


def test_the_budget_bounds_what_is_kept_and_beyond_it_windows_are_read(root):
    path = first_shard(root)
    cache = FrameCache(mb=1.5 * FRAME_BYTES / 2**20)  # room for one colour frame, not two
    win = (slice(5, 7), slice(0, 3))
    with h5py.File(path, "r") as f:
        cache.read(f, path, "color", 0)
        assert len(cache) == 1 and cache.bytes == FRAME_BYTES
        got = cache.read(f, path, "color", 1, win)  # over the budget: the window alone, not kept
        assert np.array_equal(got, f["color"][1][win]) and len(cache) == 1
        none = FrameCache()
        assert np.array_equal(none.read(f, path, "depth", 0), f["depth"][0]) and len(none) == 0
        with pytest.raises(ShardFormatError, match="missing dataset 'nope'"):
            cache.read(f, path, "nope", 0)
    with pytest.raises(ValueError, match="frame cache size"):
        FrameCache(mb=-1)


def assert_same_samples(plain, cached, epochs=(0, 1)) -> None:
    """Every sample of both datasets, bit for bit, in each epoch (each epoch's augmentation)."""
    for epoch in epochs:
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        for i in range(len(plain)):
            a, b = plain[i], cached[i]
            assert all(torch.equal(a[k], b[k]) for k in a), (epoch, i)


def test_segmentation_samples_are_the_same_with_the_cache(root):
    kw = dict(categories=CATS, size=(48, 64), scale=0.5, augment=True, seed=2, noise_prob=0.5)
    plain = SegmentationDataset([root], **kw)
    cache = FrameCache(mb=64)
    cached = SegmentationDataset([root], frame_cache=cache, **kw)
    assert_same_samples(plain, cached)
    assert len(cache) == 3 * len(plain) and cache.hits == 3 * len(plain)  # colour, depth, mask; epoch 1 all hits


def test_crop_samples_are_the_same_with_a_shared_cache(root):
    kw = dict(crop_size=32, augment=True, seed=3, noise_prob=0.5, min_pixels=1, background=True,
              background_fraction=0.4, mask_targets=True)
    plain = InstanceCropDataset([root], CATS, **kw)
    cache = FrameCache(mb=64)
    # the segmentation dataset fills the cache first, as in the segment stage
    seg = SegmentationDataset([root], categories=CATS, size=(48, 64), frame_cache=cache)
    for i in range(len(seg)):
        seg[i]
    filled = len(cache)
    cached = InstanceCropDataset([root], CATS, frame_cache=cache, **kw)
    assert plain.num_background > 0
    assert_same_samples(plain, cached)
    assert len(cache) == filled and cache.hits > 0  # every frame the crops read was there already
