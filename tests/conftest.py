"""Shared test fixtures."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(scope="module")
def one_thread():
    """Tiny tensors: extra intra-op threads only add contention on a 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# Real read-only folders and full disks. As root, chmod does not stop writes, so a read-only
# folder is a read-only bind mount and a full disk a small tmpfs; where mount(8) is missing or
# refused, the tests using these fixtures are skipped with the reason (their simulated
# counterparts, which monkeypatch the failing call, always run).
def _mount(*args: str) -> None:
    if shutil.which("mount") is None or not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("needs root and mount(8) to make a read-only folder or a small tmpfs (chmod does not "
                    "stop root)")
    r = subprocess.run(["mount", *args], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"mounting is not permitted here (mount {' '.join(args)}: {r.stderr.strip()})")


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.fixture
def read_only(tmp_path):
    """(src, ro): ``ro`` shows ``src`` through a read-only bind mount."""
    src, ro = tmp_path / "src", tmp_path / "ro"
    src.mkdir()
    ro.mkdir()
    _mount("--bind", str(src), str(ro))
    try:
        _mount("-o", "remount,bind,ro", str(ro))
        yield src, ro
    finally:
        _umount(ro)


@pytest.fixture
def small_disk(tmp_path):
    """A function size_bytes -> a tmpfs folder of that size (remountable with a new size)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    mounted = []

    def make(size: int) -> Path:
        opts = f"size={max(size, 4096)}"
        if mounted:
            _mount("-o", f"remount,{opts}", str(mnt))
        else:
            _mount("-t", "tmpfs", "-o", opts, "tmpfs", str(mnt))
            mounted.append(mnt)
        return mnt

    try:
        yield make
    finally:
        if mounted:
            _umount(mnt)
