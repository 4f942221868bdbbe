"""Rendering on a cluster: the Slurm job-array partition and one EGL device per render worker.

Both choices are pure functions of their inputs (the environment is an argument), so they are
tested without Slurm or a GPU (tests/test_cluster.py). docs/datagen.md, "Rendering at scale".

* :func:`resolve_partition`: ``--shard-index/--num-shards``, each falling back to the Slurm
  job array's task when not given (shard j belongs to partition j mod n).
* :func:`egl_device_plan`: the ``EGL_DEVICE_ID`` of every render worker of a node. pyrender
  reads that variable when an OffscreenRenderer is created (pyrender/offscreen.py) and picks
  that entry of EGL's device list; unset, every worker lands on device 0.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Sequence

__all__ = ["DevicePlan", "Partition", "egl_device_plan", "nvidia_device_minors", "resolve_partition",
           "visible_gpus"]

SLURM_TASK_ID = "SLURM_ARRAY_TASK_ID"
SLURM_TASK_COUNT = "SLURM_ARRAY_TASK_COUNT"
SLURM_TASK_MIN = "SLURM_ARRAY_TASK_MIN"
SLURM_TASK_STEP = "SLURM_ARRAY_TASK_STEP"
EGL_DEVICE_ID = "EGL_DEVICE_ID"
CUDA_VISIBLE_DEVICES = "CUDA_VISIBLE_DEVICES"


# ----------------------------------------------------------------------------- partitions
@dataclass(frozen=True)
class Partition:
    """This job's partition of a split's shards; ``source`` says where it came from ("" = options or defaults)."""

    index: int
    count: int
    source: str = ""


def _env_int(env: Mapping[str, str], key: str) -> Optional[int]:
    raw = env.get(key)
    if raw is None or raw.strip() == "":
        return None
    try:
        return int(raw)
    except ValueError:
        raise ValueError(f"{key}: {raw!r} is not an integer") from None


def _slurm_index(env: Mapping[str, str], task_id: int, count: Optional[int]) -> int:
    """The 0-based position of ``task_id`` in its array: (id - min) / step (``--array=1-8`` -> 0..7)."""
    lo = _env_int(env, SLURM_TASK_MIN)
    step = _env_int(env, SLURM_TASK_STEP) or 1
    if lo is None:
        return task_id
    if step <= 0 or (task_id - lo) % step:
        raise ValueError(f"{SLURM_TASK_ID}: task {task_id} is not min {lo} + k x step {step}; "
                         "pass --shard-index and --num-shards")
    index = (task_id - lo) // step
    if count is not None and not 0 <= index < count:  # e.g. --array=1,4,9: no even step
        raise ValueError(f"{SLURM_TASK_ID}: task {task_id} of an array of {count} (min {lo}, step {step}) is not "
                         "an evenly stepped range; pass --shard-index and --num-shards")
    return index


def resolve_partition(shard_index: Optional[int], num_shards: Optional[int],
                      env: Mapping[str, str]) -> Partition:
    """``(index, count)`` of this job: each option given wins; one not given comes from the Slurm
    job array (``SLURM_ARRAY_TASK_ID`` normalised by ``SLURM_ARRAY_TASK_MIN/STEP``,
    ``SLURM_ARRAY_TASK_COUNT``), else the defaults 0 and 1. Raises ValueError naming the option
    or variable: not an integer, or an index outside [0, count)."""
    count, count_from = num_shards, f"--num-shards {num_shards}"
    if count is None:
        count = _env_int(env, SLURM_TASK_COUNT)
        count_from = f"{SLURM_TASK_COUNT}={count}" if count is not None else "no --num-shards"
    index, index_from = shard_index, f"--shard-index {shard_index}"
    if index is None:
        task = _env_int(env, SLURM_TASK_ID)
        if task is not None:
            index = _slurm_index(env, task, count)
            index_from = f"{SLURM_TASK_ID}={task}"
    index = 0 if index is None else index
    count = 1 if count is None else count
    if count < 1:
        raise ValueError(f"{count_from}: the number of partitions must be >= 1")
    if not 0 <= index < count:
        raise ValueError(f"{index_from}: partition {index} is outside [0, {count}) ({count_from})")
    used = [f for f in (index_from, count_from) if f.startswith("SLURM_")]
    return Partition(index, count, ", ".join(used))


# ----------------------------------------------------------------------------- EGL devices
@dataclass(frozen=True)
class DevicePlan:
    """``devices[k]``: the ``EGL_DEVICE_ID`` of render worker k (None: pyrender's default);
    ``source``: one line for the log ("" when there is nothing to say)."""

    devices: tuple[Optional[int], ...]
    source: str = ""

    def describe(self) -> str:
        """``EGL devices per render worker: 0->0, 1->1 (round-robin over CUDA_VISIBLE_DEVICES=0,1)``."""
        pairs = ", ".join(f"{k}->{'default' if d is None else d}" for k, d in enumerate(self.devices))
        return f"EGL devices per render worker: {pairs}" + (f" ({self.source})" if self.source else "")


def nvidia_device_minors(dev: Path = Path("/dev")) -> list[int]:
    """Minor numbers N of the ``/dev/nvidiaN`` GPU device files (empty without the NVIDIA driver)."""
    try:
        names = [p.name for p in Path(dev).iterdir()]
    except OSError:
        return []
    return sorted(int(m.group(1)) for n in names if (m := re.fullmatch(r"nvidia(\d+)", n)))


def visible_gpus(env: Mapping[str, str], nvidia_minors: Sequence[int]) -> tuple[Optional[list[int]], str]:
    """The GPUs this process may render on, as integers, and where that came from.

    ``CUDA_VISIBLE_DEVICES`` decides when set: its integer entries (Slurm sets
    these), an empty list for ``""`` or ``-1``, and None when it names GPUs by UUID (``GPU-...``,
    ``MIG-...``), which EGL's device list cannot be matched with. Unset: every GPU of the driver
    (``nvidia_minors``, from :func:`nvidia_device_minors`).
    """
    raw = env.get(CUDA_VISIBLE_DEVICES)
    if raw is None:
        return sorted(int(m) for m in nvidia_minors), ""
    entries = [e.strip() for e in raw.split(",") if e.strip()]
    ids: list[int] = []
    for e in entries:
        if not re.fullmatch(r"-?\d+", e):
            return None, f"{CUDA_VISIBLE_DEVICES}={raw}"
        if int(e) < 0:  # CUDA ignores every entry from the first invalid one on
            break
        ids.append(int(e))
    return ids, f"{CUDA_VISIBLE_DEVICES}={raw}"


def egl_device_plan(workers: int, *, first_slot: int = 0, configured: Optional[Sequence[int]] = None,
                    env: Mapping[str, str], nvidia_minors: Sequence[int] = ()) -> DevicePlan:
    """``EGL_DEVICE_ID`` of each of ``workers`` render workers; worker k is slot ``first_slot + k``
    of the node (torchrun: ``LOCAL_RANK x workers``), so the ranks of a node spread over its GPUs.

    In order of precedence:

    1. ``configured`` (``render.egl_devices``): slot s renders on ``configured[s mod len]``, EGL
       indices as pyrender counts them.
    2. ``EGL_DEVICE_ID`` already in ``env``: every worker keeps it.
    3. The visible GPUs (:func:`visible_gpus`): slot s renders on ``gpus[s mod len]``. EGL's
       device list is not filtered by ``CUDA_VISIBLE_DEVICES``, so a visible GPU is addressed by
       its number there, the node's numbering (Slurm with device cgroups renumbers both from
       0); where EGL orders the GPUs otherwise, ``render.egl_devices`` says which to use.
    4. No GPU, or GPUs named by UUID: None (EGL's default device; Mesa's on a CPU machine).
    """
    if workers < 1:
        raise ValueError(f"workers: {workers} must be >= 1")
    slots = range(first_slot, first_slot + workers)
    if configured:
        bad = [d for d in configured if isinstance(d, bool) or not isinstance(d, int) or d < 0]
        if bad:
            raise ValueError(f"render.egl_devices: {list(configured)} must be EGL device indices >= 0")
        return DevicePlan(tuple(configured[s % len(configured)] for s in slots),
                          f"render.egl_devices {list(configured)}")
    if env.get(EGL_DEVICE_ID, "").strip():
        fixed = _env_int(env, EGL_DEVICE_ID)
        if fixed < 0:
            raise ValueError(f"{EGL_DEVICE_ID}: {fixed} must be >= 0")
        return DevicePlan((fixed,) * workers, f"{EGL_DEVICE_ID}={fixed} from the environment")
    gpus, where = visible_gpus(env, nvidia_minors)
    if gpus is None:
        return DevicePlan((None,) * workers, f"{where} names GPUs by UUID: EGL's default device; "
                                             "set render.egl_devices to spread the workers")
    if not gpus:
        return DevicePlan((None,) * workers)
    over = where or f"the {len(gpus)} GPU(s) of /dev/nvidia*"
    return DevicePlan(tuple(gpus[s % len(gpus)] for s in slots), f"round-robin over {over}")
