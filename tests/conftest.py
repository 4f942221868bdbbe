"""Shared test fixtures."""
from __future__ import annotations

import os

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
