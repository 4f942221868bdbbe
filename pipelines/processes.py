"""Child processes of the pipeline (``all --parallel``'s stages, the evaluate stage's GT-mask
pass): tied to their parent's life, their console in a file (docs/pipeline.md).
"""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

__all__ = ["die_with_parent", "console_to", "console_tail"]


def die_with_parent() -> None:
    """Linux: SIGTERM this process when its parent ends (a killed run leaves no child running
    on its own); elsewhere nothing."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def console_to(path: str | Path, header: str) -> None:
    """Send this process's stdout and stderr (Python's and the file descriptors', so C-level
    output and a traceback too) to the end of ``path``, after a line with the time, the pid and
    ``header``."""
    log = open(path, "a", buffering=1)
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
    sys.stdout = sys.stderr = log
    print(f"--- {time.strftime('%Y-%m-%dT%H:%M:%S%z')} pid {os.getpid()}: {header}")


def console_tail(path: str | Path, lines: int = 5) -> str:
    """The last ``lines`` lines of a child's console file ('' when it cannot be read)."""
    try:
        return "".join(Path(path).read_text(errors="replace").splitlines(keepends=True)[-lines:])
    except OSError:
        return ""
