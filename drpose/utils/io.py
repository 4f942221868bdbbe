"""Atomic file writes: write to a temporary sibling, fsync, rename."""
from __future__ import annotations

import errno
import io
import json
import os
import re
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


def _naming(e: OSError, path: Path) -> OSError:
    """``e`` naming ``path`` (a write's own error names no file, mkstemp's names the temp file)."""
    return OSError(e.errno, e.strerror or str(e), str(path))  # same subclass (PermissionError, ...)


@contextmanager
def atomic_path(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; it is renamed onto ``path`` on success.

    The temporary name starts with ``.tmp-`` so resumable writers can recognise and
    discard leftovers of an interrupted run. On any error the temporary file is removed and
    ``path`` is untouched; an OSError (read-only, disk full, ...) is re-raised naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)  # its error names the folder it could not make
    except FileExistsError as e:  # a file where a folder should be: say so, not "already exists"
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), e.filename) from None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}.", suffix=suffix, dir=path.parent)
    except OSError as e:
        raise _naming(e, path) from None
    try:  # mkstemp makes the file 0600; the result should have the mode a plain open() gives
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
    finally:
        os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        if e.errno is not None and e.filename in (None, str(tmp)):
            raise _naming(e, path) from None
        raise
    finally:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass  # never mask the original error


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_text_if_changed(path: str | Path, text: str) -> bool:
    """Write ``text`` atomically unless the file already holds exactly it; returns whether it wrote."""
    try:
        if Path(path).read_text(encoding="utf-8") == text:
            return False
    except (OSError, UnicodeDecodeError):
        pass
    write_text_atomic(path, text)
    return True


def write_json_atomic(path: str | Path, obj: Any, indent: int = 2) -> None:
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def torch_save_atomic(path: str | Path, obj: Any) -> None:
    """``torch.save`` atomically; a full disk raises ``OSError(ENOSPC)`` naming ``path``.

    torch's own file writer reports a full disk as ``RuntimeError: ... unexpected pos``, so
    the bytes are serialised in memory first and written with a plain file write.
    """
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    with atomic_path(path, suffix=Path(path).suffix) as tmp:
        with open(tmp, "wb") as f:
            f.write(buf.getbuffer())


def natural_key(name: str) -> tuple:
    """Sort key in which digit runs compare as numbers (``frame_2`` before ``frame_10``).

    ``re.split`` with a group alternates text and digit runs, so equal positions hold equal types.
    """
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))
