"""The observed-point rule (drpose/data/observed.py), and that training and inference share it.

InstanceDataset (training) and PoseEstimator (inference) both call ``observed_points``; the
end-to-end test feeds one fixture frame through both and compares the points bit for bit.
"""
from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))

import shardfixture  # noqa: E402
from drpose import estimator as estimator_mod  # noqa: E402
from drpose.data import InstanceDataset  # noqa: E402
from drpose.data import shards as shards_mod  # noqa: E402
from drpose.data.observed import observed_points, resample_indices  # noqa: E402
from drpose.geometry import backproject  # noqa: E402
from drpose.models import DeformationConfig, DeformationNet, RegistrationConfig, RegistrationNet  # noqa: E402

K = torch.tensor([[100.0, 0.0, 15.5], [0.0, 100.0, 11.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def frame(h: int = 24, w: int = 32, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (H,W) float64 metres with holes, and a bool mask."""
    g = torch.Generator().manual_seed(seed)
    depth = (0.5 + torch.rand(h, w, generator=g, dtype=torch.float64)) * (torch.rand(h, w, generator=g) > 0.2)
    mask = torch.rand(h, w, generator=g) > 0.3
    return depth, mask


def state(rng: np.random.Generator) -> dict:
    return rng.bit_generator.state


# ----------------------------------------------------------------------------- the rule
def test_cap_subset_and_resampling():
    depth, mask = frame()
    all_pts, all_pix = backproject(depth, K, mask)
    n = all_pts.shape[0]
    obs = observed_points(depth, mask, K, np.random.default_rng(1), cap=100, n_points=40)
    assert obs.num_valid == n > 100 and obs.full.shape == (100, 3) and obs.pixels.shape == (100, 2)
    assert obs.full.dtype == torch.float64 and obs.pixels.dtype == obs.pick.dtype == torch.long
    # the kept pixels: distinct valid ones in random (not row-major) order, with their points
    flat = obs.pixels[:, 0] * depth.shape[1] + obs.pixels[:, 1]
    assert len(set(flat.tolist())) == 100 and not bool((flat[1:] > flat[:-1]).all())
    rows = torch.tensor([int(torch.nonzero((all_pix == p).all(1))) for p in obs.pixels])
    assert torch.equal(obs.full, all_pts[rows])
    # draws: the permutation, then the resampling, from the caller's generator in that order
    rng = np.random.default_rng(1)
    keep = rng.permutation(n)[:100]
    assert torch.equal(obs.pixels, all_pix[keep])
    assert torch.equal(obs.pick, torch.from_numpy(resample_indices(100, 40, rng)))
    pick = obs.pick.tolist()
    assert len(pick) == len(set(pick)) == 40 and pick == sorted(pick)


def test_wrap_padding_no_cap_and_one_draw():
    depth, mask = frame()
    all_pts, _ = backproject(depth, K, mask)
    rng = np.random.default_rng(2)
    obs = observed_points(depth, mask, K, rng, cap=10_000, n_points=2000)
    n = obs.num_valid
    # every pixel kept, permuted; the wrap padding is fixed, so the permutation is the only draw
    perm = np.random.default_rng(2).permutation(n)
    assert torch.equal(obs.full, all_pts[perm])
    assert obs.pick.tolist() == [j % n for j in range(2000)]
    after = state(rng)
    skip = observed_points(depth, mask, K, np.random.default_rng(2), cap=n, n_points=None)
    assert skip.pick.numel() == 0 and torch.equal(skip.full, obs.full)
    again = np.random.default_rng(2)
    again.permutation(n)
    assert state(again) == after


def test_truncated_balls_are_not_one_sided():
    """A ball query keeps the first ``nsample`` hits in index order (docs/networks.md). On a
    dense planar patch in row-major order those are the ball's top rows (mean offset about
    half the radius, upwards in the image); in the rule's random order they are spread
    around the centre."""
    from drpose.geometry import ball_query

    h = w = 64
    depth = torch.full((h, w), 0.5, dtype=torch.float64)
    mask = torch.ones(h, w, dtype=torch.bool)
    k = torch.tensor([[200.0, 0.0, 31.5], [0.0, 200.0, 31.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    obs = observed_points(depth, mask, k, np.random.default_rng(0), cap=10_000, n_points=None)
    pts = obs.full.float()
    radius, nsample = 0.02, 16  # about 8 pixels: ~200 points per ball, so every ball truncates
    centres = pts[(obs.pixels[:, 0] - 32).abs().add((obs.pixels[:, 1] - 32).abs()) < 12][:50]
    for order, worst in (("random", 0.25), ("row-major", None)):
        p = pts if order == "random" else backproject(depth, k, mask)[0].float()
        idx = ball_query(centres[None], p[None], radius, nsample)[0]
        offset = (p[idx] - centres[:, None]).mean(1)  # (50, 3) mean kept point - centre
        shift = float(offset[:, 1].abs().mean()) / radius
        if worst is not None:
            assert shift < worst, f"kept points sit {shift:.2f} radii off the centre"
        else:
            assert shift > 0.4  # the old order: a one-sided strip (the check has teeth)


def test_empty_instance_and_bad_depth():
    depth, mask = frame()
    rng = np.random.default_rng(3)
    before = state(rng)
    obs = observed_points(depth, torch.zeros_like(mask), K, rng, cap=10, n_points=8)
    assert obs.num_valid == 0 and obs.full.shape == (0, 3) and obs.pick.numel() == 0 and state(rng) == before
    with pytest.raises(ValueError, match="float64"):
        observed_points(depth.float(), mask, K, rng, cap=10, n_points=8)
    with pytest.raises(ValueError, match="float64"):
        observed_points(depth.numpy(), mask, K, rng, cap=10, n_points=8)


def test_resample_indices_rule():
    i = resample_indices(10, 4, np.random.default_rng(0))
    assert len(set(i.tolist())) == 4 and list(i) == sorted(i) and i.dtype == np.int64
    assert resample_indices(3, 7, np.random.default_rng(0)).tolist() == [0, 1, 2, 0, 1, 2, 0]
    rng = np.random.default_rng(0)
    before = state(rng)
    assert resample_indices(5, 5, rng).tolist() == [0, 1, 2, 3, 4] and state(rng) == before
    with pytest.raises(ValueError, match="empty"):
        resample_indices(0, 4, rng)


# ----------------------------------------------------------------------------- training == inference
@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("observed") / "train"
    shardfixture.make_dataset(root, num_frames=2, frames_per_shard=2, seed=4)
    return root


def spy(calls: list):
    """``observed_points`` that records (rng state before, result) of every call."""
    def wrapped(depth, mask, K, rng, **kw):
        before = state(rng)
        out = observed_points(depth, mask, K, rng, **kw)
        calls.append((before, out))
        return out

    return wrapped


class _Stop(Exception):
    pass


@pytest.mark.parametrize("cap_fraction, n_points", [(0.5, 64), (2.0, 5000)])  # cap + subset; no cap + wrap
def test_dataset_and_estimator_extract_the_same_points(fixture_root, monkeypatch, cap_fraction, n_points):
    seed = 7
    probe = InstanceDataset([fixture_root])
    desc = probe.describe(0)
    num_valid = probe[0]["full_points"].shape[0]  # < 6000 pixels at 160x120
    probe.close()
    cap = int(cap_fraction * num_valid)

    ds_calls, est_calls = [], []
    monkeypatch.setattr(shards_mod, "observed_points", spy(ds_calls))
    monkeypatch.setattr(estimator_mod, "observed_points", spy(est_calls))
    ds = InstanceDataset([fixture_root], n_points=n_points, max_source_points=cap, seed=seed)
    sample = ds[0]  # epoch 0, sample 0: default_rng([seed, 0, 0])
    ds.close()

    # The same frame as the estimator gets it: depth in metres (float64), the instance's mask, K.
    with h5py.File(desc["shard"], "r") as f:
        fr = desc["frame"]
        depth = f["depth"][fr].astype(np.float64) * float(f.attrs["depth_unit"])
        mask = f["mask"][fr] == desc["instance"]
        Kf = np.asarray(f.attrs["K"], np.float64)
    cats = ds.categories
    est = estimator_mod.PoseEstimator(
        torch.rand(len(cats), 64, 3) - 0.5, cats, None,
        DeformationNet(DeformationConfig.preset("small", num_categories=len(cats))),
        RegistrationNet(RegistrationConfig.preset("small")), device="cpu",
        n_points=n_points, max_source_points=cap, seed=seed)
    fed = {}

    def run_networks(points, full, ids, timings):
        fed.update(points=points, full=full)
        raise _Stop

    est._run_networks = run_networks
    with pytest.raises(_Stop):
        est.estimate(depth, mask[None], [cats.index(desc["category"]) + 1], None, Kf, seed=0)

    (ds_state, ds_obs), (est_state, est_obs) = ds_calls[-1], est_calls[-1]
    # SeedSequence pads its entropy with zeros to 4 words: [seed, 0, 0] and [seed, 0] are one stream
    assert ds_state == est_state
    assert (cap < num_valid) == (cap_fraction < 1) and ds_obs.num_valid == est_obs.num_valid == num_valid
    for name in ("full", "pixels", "pick"):
        a, b = getattr(ds_obs, name), getattr(est_obs, name)
        assert a.dtype == b.dtype and torch.equal(a, b), name
    # what the networks get is what training samples hold
    assert torch.equal(fed["full"][0], est_obs.full) and torch.equal(fed["points"][0], est_obs.full[est_obs.pick])
    assert torch.equal(sample["full_points"], est_obs.full.float())
    assert torch.equal(sample["points"], est_obs.full[est_obs.pick].float())
