"""pipelines.training: exact resume, NaN/inf guard, weights-only checkpoints, logs, DDP (gloo)."""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from pipelines.config import TrainConfig
from pipelines.runner import JsonlLogger
from pipelines.training import (
    NonFiniteLossError,
    ResumableSampler,
    load_training_checkpoint,
    load_weights,
    train_loop,
)


class NoisyDataset(torch.utils.data.Dataset):
    """x (4,), y (2,) with epoch-dependent noise from an explicit per-sample RNG."""

    def __init__(self, n: int = 10, seed: int = 0):
        g = np.random.default_rng(seed)
        self.x = g.normal(size=(n, 4)).astype(np.float32)
        self.y = g.normal(size=(n, 2)).astype(np.float32)
        self.epoch = 0
        self.epochs_seen: list[int] = []

    def set_epoch(self, e: int) -> None:
        self.epoch = e
        self.epochs_seen.append(e)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i):
        noise = np.random.default_rng([7, self.epoch, i]).normal(0, 0.1, size=4).astype(np.float32)
        return {"x": torch.from_numpy(self.x[i] + noise), "y": torch.from_numpy(self.y[i])}


def make_model(dropout: float = 0.2) -> nn.Module:
    torch.manual_seed(123)
    return nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Dropout(dropout), nn.Linear(16, 2))


def mse(model, batch):
    pred = model(batch["x"])
    loss = ((pred - batch["y"]) ** 2).mean()
    return loss, {"abs": (pred - batch["y"]).abs().mean()}


def cfg(**kw) -> TrainConfig:
    base = dict(steps=12, batch_size=4, lr=1e-2, optimizer="adam", checkpoint_every=5, log_every=3,
                num_workers=0, grad_clip=1.0,
                schedule={"kind": "step", "milestones": [0.0, 0.5], "factors": [1.0, 0.5]})
    base.update(kw)
    return TrainConfig.model_validate(base)


class Killed(Exception):
    pass


def killing(loss_fn, at_call: int):
    """A loss that 'kills' the run (raises) on its ``at_call``-th call (1-based)."""
    n = {"calls": 0}

    def fn(model, batch):
        n["calls"] += 1
        if n["calls"] == at_call:
            raise Killed
        return loss_fn(model, batch)

    return fn


def params(model) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


@pytest.mark.parametrize("kill_at", [6, 8, 11])  # right after a checkpoint, mid-epoch, near the end
def test_resume_gives_identical_parameters(tmp_path, kill_at):
    torch.manual_seed(0)
    straight = make_model()
    r1 = train_loop(straight, mse, NoisyDataset(), cfg(), tmp_path / "a", progress=False, seed=5)
    assert r1.step == 12 and r1.resumed_from is None

    torch.manual_seed(0)
    m = make_model()
    with pytest.raises(Killed):
        train_loop(m, killing(mse, kill_at), NoisyDataset(), cfg(), tmp_path / "b", progress=False, seed=5)
    ck = load_training_checkpoint(tmp_path / "b" / "last.pt")
    assert ck["state"]["step"] == 5 * ((kill_at - 1) // 5)
    torch.manual_seed(999)  # the global RNG state of the new process is irrelevant: it is restored
    m2 = make_model()
    ds = NoisyDataset()
    r2 = train_loop(m2, mse, ds, cfg(), tmp_path / "b", progress=False, seed=5)
    assert r2.resumed_from == ck["state"]["step"] and r2.step == 12
    assert ds.epochs_seen[0] == ck["state"]["epoch"]  # the dataset epoch was restored too
    for a, b in zip(params(straight), params(m2)):
        assert torch.equal(a, b)


def test_epoch_and_sampler_bookkeeping(tmp_path):
    ds = NoisyDataset(n=10)
    r = train_loop(make_model(), mse, ds, cfg(steps=7), tmp_path, progress=False)
    # 10 samples, batch 4, drop_last: 2 batches per epoch -> 7 steps end inside epoch 3
    assert r.epoch == 3 and ds.epochs_seen == [0, 1, 2, 3]
    s = ResumableSampler(ds, seed=1)
    s.set_epoch(2)
    full = list(s)
    s.set_start(4)
    assert list(s) == full[4:] and len(s) == 6
    assert sorted(full) == list(range(10))


def test_checkpoints_load_weights_only(tmp_path):
    history = []

    def val_fn(model):
        v = 1.0 / (1 + len(history)) if len(history) != 2 else 0.01  # best at the 3rd validation
        history.append(v)
        return {"loss": v, "other": 2.0}

    m = make_model()
    train_loop(m, mse, NoisyDataset(), cfg(val_every=4), tmp_path, val_fn=val_fn, progress=False)
    assert len(history) == 3  # steps 4, 8 and the end (12)
    for name in ("last.pt", "best.pt"):
        ck = torch.load(tmp_path / name, weights_only=True)  # no pickle of arbitrary objects
        assert ck["format"] == "drpose-train-state"
    last = torch.load(tmp_path / "last.pt", weights_only=True)
    assert last["state"]["step"] == 12 and set(last["rng"][0]) == {"torch", "numpy", "python", "cuda"}
    assert last["state"]["best_val"] == pytest.approx(0.01)
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["step"] == 12 and best["val"]["loss"] == pytest.approx(0.01)
    m2 = make_model(0.5)
    load_weights(m2, tmp_path / "best.pt")
    for a, b in zip(params(m), params(m2)):
        assert torch.equal(a, b)
    assert not list(tmp_path.glob(".tmp-*"))  # atomic writes leave no temporaries


def test_corrupt_checkpoint_error_names_file(tmp_path):
    (tmp_path / "last.pt").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="last.pt: not a readable training checkpoint") as e:
        train_loop(make_model(), mse, NoisyDataset(), cfg(), tmp_path, progress=False)
    assert "\n" not in str(e.value) and "weights_only" not in str(e.value)


class Foreign:
    """A class a weights-only load refuses to build."""


def test_foreign_checkpoint_is_refused_without_unsafe_advice(tmp_path):
    torch.save({"format": "drpose-train-state", "model": Foreign()}, tmp_path / "last.pt")
    with pytest.raises(ValueError, match="last.pt: not a readable training checkpoint") as e:
        load_training_checkpoint(tmp_path / "last.pt")
    msg = str(e.value)
    assert "\n" not in msg and "weights_only" not in msg and "Foreign" in msg, msg


def test_nan_guard_stops_with_clear_error(tmp_path):
    m = make_model()
    before = params(m)

    def nan_loss(model, batch):
        return model(batch["x"]).sum() * float("nan"), {}

    with pytest.raises(NonFiniteLossError, match=r"3 consecutive steps with a non-finite loss"):
        train_loop(m, nan_loss, NoisyDataset(), cfg(max_nonfinite=3), tmp_path, progress=False)
    for a, b in zip(before, params(m)):
        assert torch.equal(a, b)  # skipped steps never touched the weights


def test_nan_guard_skips_isolated_bad_steps(tmp_path):
    calls = {"n": 0}

    def flaky(model, batch):
        calls["n"] += 1
        loss, m = mse(model, batch)
        if calls["n"] % 3 == 0:
            return loss * float("inf"), m
        if calls["n"] % 3 == 1:  # finite loss, NaN gradient (d sqrt(x)/dx at 0 times 0)
            return loss + (torch.zeros(()) * model[0].weight.sum()).sqrt(), m
        return loss, m

    m = make_model()
    log = JsonlLogger(tmp_path / "log.jsonl", stage="t")
    r = train_loop(m, flaky, NoisyDataset(), cfg(max_nonfinite=3), tmp_path, log=log, progress=False)
    assert r.step == 12 and r.nonfinite_steps == 8  # 4 inf losses + 4 NaN gradients, never 3 in a row
    assert all(torch.isfinite(p).all() for p in m.parameters())
    recs = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert sum(r["event"] == "nonfinite" for r in recs) == 8
    train = [r for r in recs if r["event"] == "train"]
    assert [r["step"] for r in train] == [3, 6, 9, 12]
    assert all({"loss", "abs", "lr", "samples_per_s", "epoch"} <= set(r) for r in train)
    assert train[-1]["lr"] == pytest.approx(5e-3)  # step schedule: factor 0.5 in the second half


# ------------------------------------------------------------------------------ DDP
def _ddp_worker(rank: int, init_file: str, out_dir: str, result_file: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        m = make_model(0.0)
        log = JsonlLogger(Path(out_dir) / f"log-rank{rank}.jsonl", stage="t")
        train_loop(m, mse, NoisyDataset(n=16), cfg(steps=6, batch_size=4, checkpoint_every=3), out_dir,
                   log=log, progress=False, seed=3)
        torch.save({"params": params(m)}, f"{result_file}.{rank}")
        # both ranks done before either tears gloo down: a rank that destroys the group while the
        # other still has gloo work in flight can abort ("terminate called without an active exception")
        dist.barrier()
    finally:
        dist.destroy_process_group()


def test_ddp_two_cpu_processes_match_single_process(tmp_path):
    import torch.multiprocessing as mp

    init_file = tempfile.mktemp(prefix="ddp-init-", dir=tmp_path)
    out = tmp_path / "ddp"
    mp.spawn(_ddp_worker, args=(init_file, str(out), str(tmp_path / "res")), nprocs=2, join=True)
    p0 = torch.load(tmp_path / "res.0", weights_only=True)["params"]
    p1 = torch.load(tmp_path / "res.1", weights_only=True)["params"]
    for a, b in zip(p0, p1):
        assert torch.equal(a, b)  # gradients were synchronised
    # one process with the doubled batch sees the same samples per step (rank-strided permutation)
    single = make_model(0.0)
    train_loop(single, mse, NoisyDataset(n=16), cfg(steps=6, batch_size=8, checkpoint_every=3), tmp_path / "one",
               progress=False, seed=3)
    for a, b in zip(p0, params(single)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert (out / "last.pt").exists() and (out / "log-rank0.jsonl").exists()
    assert not (out / "log-rank1.jsonl").exists()  # only rank 0 logs
    ck = torch.load(out / "last.pt", weights_only=True)
    assert ck["world_size"] == 2 and len(ck["rng"]) == 2
