"""Network checkpoints: one weights_only-loadable dict per file, written atomically.

Layout (version 1)::

    {'format': 'drpose-checkpoint', 'version': 1, 'kind': str,
     'config': config.model_dump(mode='json'), 'config_class': str,
     'state_dict': {name: tensor (CPU)}, 'extra': dict}

Only tensors, dicts, lists, tuples, str, numbers, bools and None are stored, so
``torch.load(..., weights_only=True)`` reads it and no code runs on load.
"""
from __future__ import annotations

import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping, Union

import torch
from torch import Tensor, nn

from drpose.utils.config import ConfigError, StrictModel, validate_config
from drpose.utils.errors import oserror_words, torch_load_reason
from drpose.utils.io import torch_save_atomic

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "CheckpointNotFoundError",
    "save_checkpoint",
    "load_checkpoint",
    "build_from_checkpoint",
    "unwrap_model",
]

CHECKPOINT_FORMAT = "drpose-checkpoint"
CHECKPOINT_VERSION = 1

# A registry maps a checkpoint kind to the network class (with a ``config_class``
# attribute, built as ``cls(config)``) or to a (config class, factory) pair.
RegistryEntry = Union[type, tuple[type[StrictModel], Callable[[Any], nn.Module]]]


class CheckpointError(ValueError):
    """A checkpoint is unreadable, not a drpose checkpoint, or not the expected kind."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist."""


def unwrap_model(model: nn.Module) -> nn.Module:
    """Strip DistributedDataParallel/DataParallel (``.module``) and torch.compile wrappers."""
    while True:
        if isinstance(model, (nn.parallel.DistributedDataParallel, nn.DataParallel)):
            model = model.module
        elif hasattr(model, "_orig_mod") and isinstance(model._orig_mod, nn.Module):
            model = model._orig_mod
        else:
            return model


def _check_safe(value: Any, where: str) -> None:
    """Raise TypeError unless ``value`` is made only of weights_only-loadable types."""
    if value is None or isinstance(value, (bool, int, float, str, Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_safe(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: dict keys must be str or int, got {type(k).__name__}")
            _check_safe(v, f"{where}[{k!r}]")
        return
    raise TypeError(
        f"{where}: {type(value).__name__} cannot be stored in a weights_only checkpoint "
        "(use tensors, dicts, lists, str, numbers, bool or None)"
    )


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    config: StrictModel,
    kind: str,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a checkpoint atomically (a file that exists is whole) and return the saved dict.

    Args:
        path: destination file (parent folders are created).
        model: the network (DDP / DataParallel / compiled wrappers are unwrapped).
        config: its typed config (stored as JSON-compatible data plus the class name).
        kind: what the network is, e.g. 'prior', 'completion', 'deformation', 'registration'.
        extra: more weights_only-safe data (epoch, optimiser state, metrics, ...).
    """
    if not isinstance(config, StrictModel):
        raise TypeError(f"config must be a StrictModel, got {type(config).__name__}")
    if not isinstance(kind, str) or not kind:
        raise ValueError("kind must be a non-empty string")
    extra = {} if extra is None else extra
    if not isinstance(extra, dict):
        raise TypeError(f"extra must be a dict or None, got {type(extra).__name__}")
    _check_safe(extra, "extra")
    state = {k: v.detach().cpu() for k, v in unwrap_model(model).state_dict().items()}
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": kind,
        "config": config.model_dump(mode="json"),
        "config_class": type(config).__name__,
        "state_dict": state,
        "extra": extra,
    }
    torch_save_atomic(path, ckpt)  # a full disk is an OSError naming the file, not torch's "unexpected pos"
    return ckpt


def load_checkpoint(
    path: str | Path, map_location: str | torch.device | None = "cpu", *, kind: str | None = None
) -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)`` and validate its layout.

    Args:
        path: the file.
        map_location: where tensors go (default CPU).
        kind: if given, the checkpoint must be of this kind.

    Raises:
        CheckpointNotFoundError: no such file.
        CheckpointError: corrupt/unreadable file, not a drpose checkpoint, unsupported
            version, or a different kind.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFoundError(f"{path}: checkpoint not found")
    try:
        with warnings.catch_warnings():  # torch warns about the pickle protocol of foreign files
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read checkpoint: {oserror_words(e)}") from None
    except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError, ValueError) as e:
        raise CheckpointError(f"{path}: cannot read checkpoint (corrupt or not a torch file): "
                              f"{torch_load_reason(e)}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a drpose checkpoint (missing format '{CHECKPOINT_FORMAT}')")
    version = ckpt.get("version")
    if not isinstance(version, int) or not 1 <= version <= CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: unsupported checkpoint version {version!r} (this drpose reads 1)")
    for key, typ in (("kind", str), ("config", dict), ("config_class", str), ("state_dict", dict), ("extra", dict)):
        if not isinstance(ckpt.get(key), typ):
            raise CheckpointError(f"{path}: checkpoint field '{key}' is missing or not a {typ.__name__}")
    if kind is not None and ckpt["kind"] != kind:
        raise CheckpointError(f"{path}: expected a '{kind}' checkpoint, found '{ckpt['kind']}'")
    return ckpt


def build_from_checkpoint(
    path: str | Path,
    registry: Mapping[str, RegistryEntry],
    map_location: str | torch.device | None = "cpu",
    *,
    kind: str | None = None,
) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild a network from its stored config and load its weights (strictly).

    Args:
        path: checkpoint file.
        registry: kind -> network class (with ``config_class``) or (config class, factory).
        map_location: device of the returned network and tensors.
        kind: optional expected kind.

    Returns:
        (model in eval mode, the checkpoint dict).
    """
    ckpt = load_checkpoint(path, map_location, kind=kind)
    k = ckpt["kind"]
    if k not in registry:
        raise CheckpointError(f"{path}: no network registered for kind '{k}' (known: {sorted(registry)})")
    entry = registry[k]
    if isinstance(entry, tuple):
        config_cls, factory = entry
    else:
        config_cls, factory = getattr(entry, "config_class", None), entry
        if config_cls is None:
            raise CheckpointError(f"registry entry for '{k}' has no config_class")
    if ckpt["config_class"] != config_cls.__name__:
        raise CheckpointError(
            f"{path}: config class '{ckpt['config_class']}' does not match '{config_cls.__name__}' for kind '{k}'"
        )
    try:
        config = validate_config(config_cls, ckpt["config"], source=f"{path} [config]")
    except ConfigError as e:
        raise CheckpointError(str(e)) from None
    model = factory(config)
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the stored config: {e}") from None
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    return model.eval(), ckpt
