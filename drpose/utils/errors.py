"""One-line error messages for the command lines: ``<path>: <what>`` in plain words.

Both CLIs (``drpose-data``, ``drpose-pipeline``) print :func:`error_message` of an input or
OS error as ``error: <message>`` and exit 2 (docs/pipeline.md, "Commands").
"""
from __future__ import annotations

import errno
import re
from pathlib import Path
from typing import Optional

__all__ = ["describe_oserror", "error_message", "not_text_reason", "oserror_words", "strip_torch_advice",
           "torch_load_reason"]

# Plain words for the errors a user can fix (disk, permissions, paths); others use strerror.
_ERRNO_WORDS = {
    errno.EROFS: "read-only file system",
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "file too large",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.ENOENT: "no such file or directory",
    errno.EISDIR: "is a directory",
    errno.ENOTDIR: "not a directory",
    errno.EEXIST: "already exists",
    errno.ENOTEMPTY: "directory not empty",
    errno.ENAMETOOLONG: "file name too long",
    errno.ELOOP: "too many levels of symbolic links",
    errno.EMFILE: "too many open files",
    errno.EIO: "input/output error",
    errno.EBUSY: "device or resource busy",
}


def oserror_words(e: OSError) -> str:
    """What went wrong, in plain words ("read-only file system", ...), without the file."""
    what = _ERRNO_WORDS.get(e.errno) if e.errno is not None else None
    if what is None and e.strerror:
        what = e.strerror[:1].lower() + e.strerror[1:]
    return what or str(e) or type(e).__name__


def describe_oserror(e: OSError, path: str | Path | None = None) -> str:
    """``<path>: <what>`` for an OSError; ``path`` is used when the error names no file."""
    what = oserror_words(e)
    where = e.filename if e.filename is not None else path
    if where is not None and e.filename2 is not None:
        where = f"{where} -> {e.filename2}"
    return f"{where}: {what}" if where is not None else what


def not_text_reason(e: UnicodeDecodeError, line: Optional[int] = None) -> str:
    """``not a text file (...)`` for bytes that are not UTF-8 (a binary file given as text)."""
    bad = e.object[e.start:e.start + 1]
    where = f"line {line}, " if line is not None else ""
    return f"not a text file ({where}byte 0x{bad.hex() or '??'} is not UTF-8)"


# torch.load's advice for a failed weights_only load ("re-run with weights_only=False",
# "add_safe_globals", "file an issue") is wrong for a corrupt file and unsafe for a foreign one.
_TORCH_ADVICE = re.compile(r"\s+(?:Please use `?torch\.serialization|This is an internal|If you are seeing|"
                           r"Please file an issue|Check the documentation)")


def _torch_reason(text: str) -> str:
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    elif text.startswith("Weights only load failed"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and "weights_only" not in ln and not ln.startswith("Check the documentation")]
    return _TORCH_ADVICE.split(lines[0])[0].strip().rstrip(".") if lines else ""


def torch_load_reason(e: BaseException) -> str:
    """The first meaningful line of a ``torch.load`` error, without torch's advice."""
    if isinstance(e, OSError) and e.errno is not None:
        return oserror_words(e)
    if isinstance(e, EOFError):
        return "unexpected end of file (empty or truncated)"
    return _torch_reason(str(e)) or type(e).__name__


def strip_torch_advice(message: str) -> str:
    """``message`` with an embedded ``torch.load`` error cut to its first meaningful line.

    For messages built as ``f"{path}: cannot read ... ({type(e).__name__}: {e})"`` around a
    torch error; other messages are returned unchanged.
    """
    m = re.search(r"Weights only load failed|PytorchStreamReader|WeightsUnpickler error", message)
    if m is None:
        return message
    head = message[:m.start()]
    reason = _torch_reason(message[m.start():].rstrip(")")) or "unreadable"
    return head + reason + (")" if head.count("(") > head.count(")") else "")


def error_message(e: BaseException) -> str:
    """The message a CLI prints after ``error:`` (OS errors in plain words, others as raised)."""
    if isinstance(e, OSError) and e.errno is not None:
        return describe_oserror(e)
    msg = strip_torch_advice(str(e).strip())  # also for load errors of modules that keep torch's text
    return msg or type(e).__name__
