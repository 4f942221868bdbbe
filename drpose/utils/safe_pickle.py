"""Unpickling that cannot run code: a pickle may reference numpy array and scalar types only.

Result and ground-truth pickles of NOCS/SPD/DR-Pose hold dicts and lists of numpy arrays,
strings and numbers. A plain ``pickle.load`` calls whatever callable the file names (e.g.
``os.system``); :class:`RestrictedUnpickler` refuses every global outside the allowlist, so
``--trust-pickles`` only means "read this format", never "run this file's code".
"""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

__all__ = ["ALLOWED_GLOBALS", "RestrictedUnpickler", "UnsafePickleError", "load_restricted", "PICKLE_ERRORS"]

# (module, name) a pickle may reference; numpy.core is numpy 1's name of numpy._core.
ALLOWED_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),  # protocol 5
    ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # bytes in protocol-2 pickles written by Python 3
})  # fmt: skip

# What a malformed (not malicious) pickle raises while loading.
PICKLE_ERRORS = (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, KeyError,
                 TypeError, ValueError)


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle references a global outside :data:`ALLOWED_GLOBALS` (it could run code)."""


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS`."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in ALLOWED_GLOBALS:
            raise UnsafePickleError(f"refers to {module}.{name}, which is not a numpy array type "
                                    "(only numpy arrays, scalars, strings and numbers are unpickled)")
        if module.startswith("numpy.core"):
            module = module.replace("numpy.core", "numpy._core" if hasattr(np, "_core") else "numpy.core", 1)
        return super().find_class(module, name)


def load_restricted(file: str | Path | BinaryIO, *, encoding: str = "latin1") -> Any:
    """Unpickle ``file`` (a path or a binary file object) with :class:`RestrictedUnpickler`.

    ``latin1`` decodes the byte strings of Python-2 era pickles (the NOCS release).
    """
    if isinstance(file, (str, Path)):
        with open(file, "rb") as f:
            return RestrictedUnpickler(f, encoding=encoding).load()
    return RestrictedUnpickler(file, encoding=encoding).load()
