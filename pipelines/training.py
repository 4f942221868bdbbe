"""Generic resumable training loop (single process, or DDP under torchrun).

:func:`train_loop` owns the optimiser, schedule, sampler and checkpoints, so that a run killed
at any point and restarted continues exactly where its last checkpoint left it: on CPU with
``num_workers=0`` the final parameters equal those of an uninterrupted run. Its parts, one
section each below: the training state (``last.pt`` / ``best.pt`` save and restore), the
optimiser step (AMP, clipping, the non-finite guard), the metric window (the ``train`` log
records) and the loop that drives them.

Checkpoints (``<stage_dir>/last.pt`` every ``checkpoint_every`` steps and at the end,
``best.pt`` at the best validation loss) hold only tensors and plain Python values, so
``torch.load(path, weights_only=True)`` reads them. Under torch.distributed only rank 0
writes files and logs.
"""
from __future__ import annotations

import math
import os
import random
import time
import warnings
from dataclasses import asdict, dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from drpose.models.checkpoint import unwrap_model
from drpose.utils.errors import torch_load_reason
from drpose.utils.io import torch_save_atomic
from pipelines.config import TrainConfig, lr_factor

__all__ = [
    "TRAIN_STATE_FORMAT",
    "NonFiniteLossError",
    "DistInfo",
    "setup_distributed",
    "cleanup_distributed",
    "dist_info",
    "is_main_process",
    "barrier",
    "ResumableSampler",
    "build_optimizer",
    "build_scheduler",
    "get_rng_state",
    "set_rng_state",
    "load_training_checkpoint",
    "load_weights",
    "to_device",
    "TrainResult",
    "train_loop",
]

TRAIN_STATE_FORMAT = "drpose-train-state"
TRAIN_STATE_VERSION = 1

LossFn = Callable[[nn.Module, Any], tuple[Tensor, Mapping[str, float]]]
ValFn = Callable[[nn.Module], Mapping[str, float]]
LogFn = Callable[..., None]


class NonFiniteLossError(RuntimeError):
    """Too many consecutive steps with a NaN/inf loss or gradient."""


# ----------------------------------------------------------------------- distributed
@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: Optional[str] = None

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def dist_info() -> DistInfo:
    """The current process group (rank 0 of 1 when torch.distributed is not initialised)."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)),
                        dist.get_backend())
    return DistInfo()


def setup_distributed(device: str | torch.device | None = None, timeout_s: float = 1800.0) -> DistInfo:
    """Initialise torch.distributed from torchrun's environment when ``WORLD_SIZE`` > 1.

    Backend: nccl when the device is CUDA (and a GPU exists), gloo otherwise. Idempotent; a
    single-process launch returns rank 0 of 1 without creating a group.
    """
    if dist.is_available() and dist.is_initialized():
        return dist_info()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    want_cuda = device is None or torch.device(device).type == "cuda"
    use_cuda = want_cuda and torch.cuda.is_available()
    if use_cuda:
        torch.cuda.set_device(local)
    dist.init_process_group("nccl" if use_cuda else "gloo", init_method="env://",
                            timeout=timedelta(seconds=timeout_s))
    return dist_info()


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def is_main_process() -> bool:
    return dist_info().is_main


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


class ResumableSampler(DistributedSampler):
    """DistributedSampler (permutation from ``seed + epoch``, rank-strided) that can start
    ``start`` samples into its epoch, so a resumed run skips consumed samples without loading them.
    With one replica it is a seeded random permutation."""

    def __init__(self, dataset: Dataset, num_replicas: int = 1, rank: int = 0, seed: int = 0, shuffle: bool = True):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.start = 0

    def set_start(self, start: int) -> None:
        self.start = max(int(start), 0)

    def __iter__(self) -> Iterator[int]:
        return iter(list(super().__iter__())[self.start:])

    def __len__(self) -> int:
        return max(self.num_samples - self.start, 0)


# ----------------------------------------------------------------------- builders
def build_optimizer(params, cfg: TrainConfig) -> torch.optim.Optimizer:
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters")
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    raise ValueError(f"unknown optimizer {cfg.optimizer!r}")


def build_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """LambdaLR stepped once per training step with :func:`pipelines.config.lr_factor`."""
    schedule, total = cfg.schedule, cfg.steps

    def factor(step: int) -> float:  # a plain function: LambdaLR's state_dict then skips it
        return lr_factor(step, schedule, total)

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


# ---------------------------------------------------------------------- RNG states
def get_rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """torch / numpy (legacy global) / python / CUDA RNG states as tensors and plain values."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    out: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np.asarray(np_state[1], np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": {"version": int(py_state[0]), "state": torch.tensor(py_state[1], dtype=torch.int64),
                   "gauss_next": py_state[2]},
        "cuda": [],
    }
    if device is not None and torch.device(device).type == "cuda" and torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss_next"]))
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


# ---------------------------------------------------------------------- checkpoints
def _save(obj: dict, path: Path) -> None:
    torch_save_atomic(path, obj)  # a full disk is OSError(ENOSPC) naming the file; last.pt stays whole


def load_training_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a ``last.pt``/``best.pt`` with ``weights_only=True``; errors name the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated/corrupt zip, or objects a weights-only load refuses
        raise ValueError(f"{path}: not a readable training checkpoint ({torch_load_reason(e)})") from None
    if not isinstance(ck, dict) or ck.get("format") != TRAIN_STATE_FORMAT:
        raise ValueError(f"{path}: not a drpose training checkpoint (format {ck.get('format') if isinstance(ck, dict) else type(ck).__name__})")
    return ck


def load_weights(model: nn.Module, path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Load the model weights of a training checkpoint into ``model``; returns the checkpoint."""
    ck = load_training_checkpoint(path, map_location)
    unwrap_model(model).load_state_dict(ck["model"])
    return ck


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor in a (nested) dict/list/tuple batch to ``device``."""
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# ---------------------------------------------------------------------- training state
@dataclass
class TrainResult:
    step: int
    epoch: int
    seconds: float
    best_val: Optional[float]
    last_val: Optional[dict]
    resumed_from: Optional[int]
    nonfinite_steps: int

    def summary(self) -> dict:
        return asdict(self)


# Settings that may change between a run and its resumption without changing the result.
_OPERATIONAL = {"checkpoint_every", "log_every", "num_workers", "val_every"}


@dataclass
class _State:
    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    best_val: Optional[float] = None
    nonfinite: int = 0  # consecutive
    nonfinite_total: int = 0


def _weights(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().cpu() for k, v in unwrap_model(model).state_dict().items()}


def _seed_fresh(seed: int, rank: int) -> None:
    """A fresh run seeds the global RNGs (dropout, random ops in the model); ranks differ."""
    torch.manual_seed(seed * 1009 + rank)
    np.random.seed((seed * 1009 + rank) % 2**32)
    random.seed(seed * 1009 + rank)


def _save_last(path: Path, model: nn.Module, optim: "_Optimiser", st: _State, cfg: TrainConfig, *,
               info: DistInfo, device: torch.device, seed: int) -> None:
    """``last.pt``: all a resumed run needs to continue bit-identically. Every rank calls it
    (their RNG states are gathered); rank 0 writes."""
    rng: list[Any] = [get_rng_state(device)]
    if info.distributed:  # every rank's RNG, gathered (ranks draw different dropout masks)
        rng = [None] * info.world_size
        dist.all_gather_object(rng, get_rng_state(device))
    if not info.is_main:
        return
    _save({"format": TRAIN_STATE_FORMAT, "version": TRAIN_STATE_VERSION, "kind": "last", "model": _weights(model),
           **optim.state_dict(), "state": asdict(st), "rng": rng, "world_size": info.world_size, "seed": seed,
           "config": cfg.model_dump(mode="json")}, path)


def _save_best(path: Path, model: nn.Module, st: _State, vals: dict, cfg: TrainConfig) -> None:
    """``best.pt``: the weights at the best validation loss so far."""
    _save({"format": TRAIN_STATE_FORMAT, "version": TRAIN_STATE_VERSION, "kind": "best", "model": _weights(model),
           "step": st.step, "epoch": st.epoch, "val": vals, "config": cfg.model_dump(mode="json")}, path)


def _restore(path: Path, model: nn.Module, optim: "_Optimiser", cfg: TrainConfig, info: DistInfo) -> _State:
    """Load ``last.pt`` into the model, the optimiser and this rank's RNGs; returns the loop state.
    Warns when the resumed run cannot equal an uninterrupted one (other world size or settings)."""
    ck = load_training_checkpoint(path)
    unwrap_model(model).load_state_dict(ck["model"])
    optim.load_state_dict(ck)
    if ck.get("world_size", 1) != info.world_size:
        warnings.warn(f"{path}: saved with world size {ck.get('world_size')}, resuming with "
                      f"{info.world_size}: the sample order after resume differs from an uninterrupted run")
    now = cfg.model_dump(mode="json")
    changed = sorted(k for k in now if k not in _OPERATIONAL and ck.get("config", {}).get(k) != now[k])
    if changed:
        warnings.warn(f"{path}: resuming with changed training settings {changed}; "
                      "the result will differ from an uninterrupted run")
    rngs = ck["rng"]  # one entry per rank of the saving run
    set_rng_state(rngs[info.rank] if info.rank < len(rngs) else rngs[0])
    return _State(**ck["state"])


# ---------------------------------------------------------------------- the optimiser step
class _Optimiser:
    """Optimiser, LR schedule and gradient scaler of one run, and its guarded step."""

    def __init__(self, model: nn.Module, cfg: TrainConfig, amp: bool, distributed: bool):
        self.opt = build_optimizer(model.parameters(), cfg)
        self.sched = build_scheduler(self.opt, cfg)
        self.scaler = torch.amp.GradScaler("cuda", enabled=amp)
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.max_norm = cfg.grad_clip if cfg.grad_clip else float("inf")
        self.amp, self.distributed = amp, distributed

    @property
    def lr(self) -> float:
        return self.opt.param_groups[0]["lr"]

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
                "scaler": self.scaler.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])

    def step(self, loss: Tensor) -> bool:
        """Backward, clip and step when the loss (on every rank) and the gradient norm are
        finite; otherwise the weights stay as they are. The schedule advances either way.
        Returns whether the step was applied."""
        finite = torch.isfinite(loss.detach()).reshape(()).to(torch.float32)
        if self.distributed:  # every rank must take the same branch (backward all-reduces)
            dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        ok = bool(finite > 0)
        self.opt.zero_grad(set_to_none=True)
        if ok:
            self.scaler.scale(loss).backward()
            self.scaler.unscale_(self.opt)
            gnorm = torch.nn.utils.clip_grad_norm_(self.params, self.max_norm)
            # Under AMP inf gradients are the scaler's business (it skips and rescales).
            ok = self.amp or bool(torch.isfinite(gnorm))
            if ok:
                self.scaler.step(self.opt)
                self.scaler.update()
            else:
                self.opt.zero_grad(set_to_none=True)
        with warnings.catch_warnings():  # a skipped first step makes LambdaLR warn about order
            warnings.simplefilter("ignore", UserWarning)
            self.sched.step()
        return ok


# ---------------------------------------------------------------------- the metric window
def _scalar(x: Any) -> float:
    return float(x.detach().float().mean()) if isinstance(x, Tensor) else float(x)


class _MetricWindow:
    """Mean loss terms (of the applied steps) and samples/s since the last ``train`` record."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.sums: dict[str, float] = {}
        self.steps, self.samples, self.t0 = 0, 0, time.perf_counter()

    def add(self, loss: Tensor, metrics: Mapping[str, Any]) -> None:
        self.sums["loss"] = self.sums.get("loss", 0.0) + float(loss.detach())
        for k, v in dict(metrics).items():
            self.sums[k] = self.sums.get(k, 0.0) + _scalar(v)
        self.steps += 1

    def record(self, step: int, epoch: int, lr: float) -> dict[str, float]:
        """The window's ``train`` record; the window starts again."""
        dt = max(time.perf_counter() - self.t0, 1e-9)
        rec = {"step": step, "epoch": epoch, "lr": lr, "samples_per_s": self.samples / dt,
               **{k: v / max(self.steps, 1) for k, v in self.sums.items()}}
        self.reset()
        return rec


def _publish(kind: str, rec: Mapping[str, float], log: LogFn) -> None:
    """Log a ``train`` / ``val`` record. The stage's logger also feeds them to the curves
    (curves.png, metrics.csv) and, when the config asks, TensorBoard (pipelines.curves)."""
    log(kind, **rec)


# ---------------------------------------------------------------------- the loop
def _validate(val_fn: ValFn, model: nn.Module, st: _State, cfg: TrainConfig, best_path: Path,
              log: LogFn) -> dict[str, float]:
    """Run ``val_fn`` on the unwrapped model in eval mode; keep ``best.pt`` at the lowest loss."""
    m = unwrap_model(model)
    was_training = m.training
    m.eval()
    with torch.no_grad():
        vals = {k: _scalar(v) for k, v in dict(val_fn(m)).items()}
    m.train(was_training)
    if "loss" not in vals:
        raise ValueError(f"val_fn must return a dict with 'loss', got keys {sorted(vals)}")
    _publish("val", {"step": st.step, "epoch": st.epoch, **vals}, log)
    if math.isfinite(vals["loss"]) and (st.best_val is None or vals["loss"] < st.best_val):
        st.best_val = vals["loss"]
        _save_best(best_path, m, st, vals, cfg)
    return vals


def _loss(loss_fn: LossFn, net: nn.Module, batch: Any, device: torch.device,
          amp: bool) -> tuple[Tensor, Mapping[str, Any]]:
    """``loss_fn(net, batch)`` under autocast, its result checked."""
    with torch.autocast(device_type=device.type, enabled=amp):
        out = loss_fn(net, batch)
    if not (isinstance(out, tuple) and len(out) == 2):
        raise TypeError("loss_fn must return (loss, metrics dict)")
    loss, metrics = out
    if not isinstance(loss, Tensor) or loss.numel() != 1:
        raise TypeError(f"loss_fn must return a scalar loss tensor, got {type(loss).__name__}"
                        f"{tuple(loss.shape) if isinstance(loss, Tensor) else ''}")
    return loss, metrics


class _Loader:
    """The DataLoader of a run over a :class:`ResumableSampler`; :meth:`epoch` iterates one
    epoch from a given batch on, so a resumed run continues where it stopped."""

    def __init__(self, dataset: Dataset, cfg: TrainConfig, info: DistInfo, seed: int,
                 collate_fn: Optional[Callable], device: torch.device):
        self.dataset, self.seed, self.batch_size = dataset, seed, cfg.batch_size
        self.sampler = ResumableSampler(dataset, num_replicas=info.world_size, rank=info.rank, seed=seed)
        if self.sampler.num_samples == 0:
            raise ValueError("the training dataset is empty")
        self.generator = torch.Generator()
        self.loader = DataLoader(dataset, batch_size=cfg.batch_size, sampler=self.sampler,
                                 num_workers=cfg.num_workers, collate_fn=collate_fn,
                                 drop_last=self.sampler.num_samples >= cfg.batch_size,
                                 pin_memory=device.type == "cuda", generator=self.generator)

    def epoch(self, epoch: int, start_batch: int) -> Iterator[Any]:
        self.sampler.set_epoch(epoch)
        self.sampler.set_start(start_batch * self.batch_size)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        # The loader's own generator (not the global RNG) seeds its workers: reseeding it per
        # epoch keeps worker seeds independent of where a run was resumed.
        self.generator.manual_seed(self.seed * 1_000_003 + epoch)
        return iter(self.loader)


def _skipped(st: _State, loss: Tensor, cfg: TrainConfig, log: LogFn, last_path: Path) -> None:
    """Count a step the guard skipped; too many in a row stop the run."""
    st.nonfinite += 1
    st.nonfinite_total += 1
    log("nonfinite", step=st.step, consecutive=st.nonfinite, loss=float(loss.detach()))
    if st.nonfinite >= cfg.max_nonfinite:
        raise NonFiniteLossError(
            f"{last_path.parent}: stopped after {st.nonfinite} consecutive steps with a non-finite loss "
            f"or gradient (up to step {st.step}); the last checkpoint is {last_path}. Lower train.lr, "
            "set train.grad_clip, or check the data.")


def train_loop(
    model: nn.Module,
    loss_fn: LossFn,
    dataset: Dataset,
    cfg: TrainConfig,
    stage_dir: str | Path,
    *,
    collate_fn: Optional[Callable] = None,
    val_fn: Optional[ValFn] = None,
    device: str | torch.device = "cpu",
    log: Optional[LogFn] = None,
    seed: int = 0,
    resume: bool = True,
    progress: bool = True,
) -> TrainResult:
    """Train ``model`` for ``cfg.steps`` steps; resume from ``<stage_dir>/last.pt`` if present.

    Args:
        model: the network (moved to ``device``; wrapped in DDP when a process group of more
            than one rank exists or torchrun's WORLD_SIZE > 1).
        loss_fn: ``loss_fn(model, batch) -> (loss, metrics)``: scalar loss tensor and a dict of
            floats/0-d tensors to log. ``model`` is the (possibly DDP-wrapped) module: the
            forward must go through it for DDP to synchronise gradients.
        dataset: map-style dataset; the loop builds its own DataLoader (``cfg.batch_size``
            per process, ``cfg.num_workers``, a :class:`ResumableSampler` seeded by ``seed``),
            calling ``dataset.set_epoch(epoch)`` if it exists.
        val_fn: ``val_fn(model) -> {"loss": float, ...}``, run on rank 0 with the unwrapped
            model in eval mode every ``cfg.val_every`` steps and at the end; the lowest
            ``loss`` is kept in ``best.pt``.
        log: ``log(event, **fields)`` (e.g. :class:`pipelines.runner.JsonlLogger`, which also
            draws the training curves and feeds TensorBoard); called on rank 0 only.
        seed: seeds the sampler permutation and, on a fresh start, the global torch/numpy/python
            RNGs (``seed * 1009 + rank``); a resumed run restores them from last.pt instead.
        resume: False ignores an existing last.pt (it is overwritten).
    Raises:
        NonFiniteLossError after ``cfg.max_nonfinite`` consecutive NaN/inf steps.
    """
    stage_dir = Path(stage_dir)
    device = torch.device(device)
    info = setup_distributed(device)
    main = info.is_main
    log = log if (log is not None and main) else (lambda *a, **k: None)
    if main:
        stage_dir.mkdir(parents=True, exist_ok=True)

    model.to(device)
    amp = bool(cfg.amp and device.type == "cuda")
    optim = _Optimiser(model, cfg, amp, info.distributed)
    last_path, best_path = stage_dir / "last.pt", stage_dir / "best.pt"
    resumed_from = None
    if resume and last_path.exists():
        st = _restore(last_path, model, optim, cfg, info)
        resumed_from = st.step
        log("resume", step=st.step, epoch=st.epoch)
    else:
        st = _State()
        _seed_fresh(seed, info.rank)

    net: nn.Module = model
    if info.distributed:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index if device.index is not None else info.local_rank]
            if device.type == "cuda" else None)
    loader = _Loader(dataset, cfg, info, seed, collate_fn, device)
    bar = None
    if progress and main:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=st.step, desc=stage_dir.name, unit="step", dynamic_ncols=True)

    def run_val() -> Optional[dict]:
        if val_fn is None or not main:
            return None
        return _validate(val_fn, model, st, cfg, best_path, log)

    t0 = time.perf_counter()
    window = _MetricWindow()
    last_val: Optional[dict] = None
    net.train()
    try:
        while st.step < cfg.steps:
            batches = 0
            for batch in loader.epoch(st.epoch, st.batch_in_epoch):
                batches += 1
                loss, metrics = _loss(loss_fn, net, to_device(batch, device), device, amp)
                ok = optim.step(loss)
                st.step += 1
                st.batch_in_epoch += 1
                if ok:
                    st.nonfinite = 0
                    window.add(loss, metrics)
                else:
                    _skipped(st, loss, cfg, log, last_path)
                window.samples += cfg.batch_size * info.world_size
                if bar is not None:
                    bar.update(1)
                if st.step % cfg.log_every == 0 or st.step == cfg.steps:
                    rec = window.record(st.step, st.epoch, optim.lr)
                    _publish("train", rec, log)
                    if bar is not None:
                        bar.set_postfix(loss=f"{rec.get('loss', float('nan')):.4g}",
                                        sps=f"{rec['samples_per_s']:.1f}")
                if cfg.val_every and st.step % cfg.val_every == 0 and st.step < cfg.steps:
                    last_val = run_val() or last_val
                if st.step == cfg.steps:
                    last_val = run_val() or last_val
                if st.step % cfg.checkpoint_every == 0 or st.step == cfg.steps:
                    _save_last(last_path, model, optim, st, cfg, info=info, device=device, seed=seed)
                if st.step >= cfg.steps:
                    break
            else:
                if batches == 0 and st.batch_in_epoch == 0:
                    raise ValueError("the training loader yielded no batches")
                st.epoch += 1
                st.batch_in_epoch = 0
    finally:
        if bar is not None:
            bar.close()
    return TrainResult(step=st.step, epoch=st.epoch, seconds=time.perf_counter() - t0, best_val=st.best_val,
                       last_val=last_val, resumed_from=resumed_from, nonfinite_steps=st.nonfinite_total)
