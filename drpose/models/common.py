"""Pieces shared by the networks: preset-aware configs, normalisation layers, small checks."""
from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import torch
from pydantic import BaseModel
from torch import Tensor, nn

from drpose.utils.config import ConfigError, StrictModel, validate_config

__all__ = [
    "NormKind",
    "PresetConfig",
    "make_norm",
    "check_points",
    "deep_merge",
]

# "group": GroupNorm -- per-instance statistics, identical in train and eval, any batch size.
# "batch": BatchNorm -- the reference layers; running statistics in eval mode.
NormKind = Literal["group", "batch"]


def deep_merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Recursively merge ``overrides`` into a copy of ``base`` (dicts merge, other values replace)."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, BaseModel):
            value = value.model_dump()
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


class PresetConfig(StrictModel):
    """A :class:`StrictModel` whose field defaults are the ``paper`` preset.

    Subclasses list the other presets in ``PRESETS`` as (nested) dicts of overrides.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {"paper": {}}

    @classmethod
    def preset(cls, name: str = "paper", **overrides: Any):
        """Build the named preset, then apply ``overrides`` (nested dicts merge key by key).

        Raises:
            ConfigError: unknown preset name or an override that does not validate.
        """
        if name not in cls.PRESETS:
            raise ConfigError(
                f"{cls.__name__}: unknown preset '{name}' (choose from {sorted(cls.PRESETS)})"
            )
        base = cls().model_dump()
        data = deep_merge(deep_merge(base, cls.PRESETS[name]), overrides)
        return validate_config(cls, data, source=f"{cls.__name__}.preset('{name}')")


def make_norm(kind: NormKind, channels: int, dims: int, groups: int = 8) -> nn.Module:
    """Normalisation over ``channels`` of a (B, C, L) (dims=1) or (B, C, H, W) (dims=2) tensor.

    GroupNorm uses gcd(channels, groups) groups so that any width works (e.g. 196).
    """
    if kind == "group":
        return nn.GroupNorm(math.gcd(channels, groups), channels)
    if kind == "batch":
        return nn.BatchNorm1d(channels) if dims == 1 else nn.BatchNorm2d(channels)
    raise ValueError(f"unknown norm kind {kind!r} (expected 'group' or 'batch')")


def check_points(name: str, points: Tensor, *, min_points: int = 1, batched: bool = True) -> None:
    """Raise ValueError unless ``points`` is a finite float (B, N, 3) (or (N, 3)) tensor."""
    if not isinstance(points, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    want = 3 if batched else 2
    if points.dim() != want or points.shape[-1] != 3:
        shape = "(B, N, 3)" if batched else "(N, 3)"
        raise ValueError(f"{name} must have shape {shape}, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {points.dtype}")
    if points.shape[-2] < min_points:
        raise ValueError(f"{name} needs at least {min_points} points, got {points.shape[-2]}")
    if batched and points.shape[0] < 1:
        raise ValueError(f"{name} has an empty batch")
    if not torch.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or inf")
