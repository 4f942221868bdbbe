"""Command-line config overrides: ``KEY=VALUE`` with a dotted key (docs/pipeline.md, "Overrides").

``drpose-pipeline all -c configs/small.yaml registration.train.steps=2000 name=exp2`` merges
each override into the YAML mapping read from the file *before* validation, so an unknown key
or a bad type is the same error as in the file, and the run's ``config.yaml`` (hence every stage
hash) holds the result. Rules:

* the value is YAML (``yaml.safe_load``): ``2000`` is an int, ``[a, b]`` a list, ``{steps: 10}``
  a mapping, ``null`` (or nothing after ``=``) None;
* the value replaces whatever the key held, a mapping too: change one key inside a mapping with
  its own dotted key;
* a key into a section the file does not have creates it (validation then names an unknown
  one); an integer part indexes an existing list (``data.categories.0.models=8``);
* overrides apply left to right, so a later one wins;
* a relative path given for a path key (:data:`PATH_KEYS`) is relative to the current
  directory, not to the config file.
"""
from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any, Optional, Sequence

import yaml

from drpose.utils.config import ConfigError

__all__ = ["PATH_KEYS", "Override", "parse_override", "parse_data_override", "apply_overrides",
           "override_source"]

# Dotted keys whose values are paths ('*' stands for a list index); the file's own relative
# paths are relative to the file (pipelines.config.resolve_config_paths).
PATH_KEYS = ("data.categories.*.folder", "data.meshes.shapenet_root", "data.scene.background", "evaluate.masks")
_PART = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$|^[0-9]+$")
_NOT_PATHS = {"evaluate.masks": ("gt", "predicted")}  # literal values of a path key


class Override:
    """One parsed ``KEY=VALUE``: ``parts`` (str keys, int list indices), the YAML ``value``."""

    def __init__(self, text: str, parts: list[str | int], value: Any):
        self.text, self.parts, self.value = text, parts, value

    @property
    def key(self) -> str:
        return ".".join(str(p) for p in self.parts)

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"Override({self.text!r})"


def _yaml_value(text: str, key: str) -> Any:
    try:
        return yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as e:
        what = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"command line: {key}: value {text!r} is not valid YAML ({what})") from None


def _is_path_key(parts: list[str | int]) -> Optional[str]:
    """The :data:`PATH_KEYS` pattern ``parts`` matches, or None."""
    for pattern in PATH_KEYS:
        pat = pattern.split(".")
        if len(pat) == len(parts) and all(p == "*" and isinstance(q, int) or p == q for p, q in zip(pat, parts)):
            return pattern
    return None


def parse_override(text: str, cwd: Optional[Path] = None) -> Override:
    """``"a.b=1"`` -> Override(parts ['a', 'b'], value 1). A relative path for a path key is
    made absolute against ``cwd`` (default: the current directory).

    Raises ConfigError ``command line: <text>: ...`` for text that is not ``KEY=VALUE`` with
    a dotted key of identifiers and list indices.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"command line: {text}: an override is KEY=VALUE with a dotted key "
                          "(e.g. registration.train.steps=2000)")
    names = key.split(".")
    if not all(_PART.match(p) for p in names):
        raise ConfigError(f"command line: {key}: not a dotted key (parts are names or list indices, "
                          "separated by '.')")
    if names[0].isdigit():
        raise ConfigError(f"command line: {key}: the top level is a mapping, not a list")
    parts: list[str | int] = [int(p) if p.isdigit() else p for p in names]
    value = _yaml_value(raw, key)
    pattern = _is_path_key(parts)
    if pattern and isinstance(value, str) and value not in _NOT_PATHS.get(pattern, ()):
        p = Path(value).expanduser()
        value = str(p if p.is_absolute() else (cwd or Path.cwd()) / p)
    return Override(text, parts, value)


def parse_data_override(text: str, cwd: Optional[Path] = None) -> Override:
    """An override of ``drpose-data render``, whose config is the data section alone: the key
    may leave out the leading ``data.`` (``render.egl_devices=[0,1]`` is
    ``data.render.egl_devices=[0,1]``). Returns the ``data.``-prefixed :class:`Override`."""
    key = text.partition("=")[0].strip()
    return parse_override(text if key == "data" or key.startswith("data.") else f"data.{text.lstrip()}", cwd)


def _set(data: dict[str, Any], ov: Override) -> None:
    """Set ``ov`` in ``data`` (in place); see the module docstring for the rules."""
    node: Any = data
    for i, part in enumerate(ov.parts):
        where = ".".join(str(p) for p in ov.parts[:i])
        if isinstance(part, int):
            if part >= len(node):  # descending checked that node is a list
                raise ConfigError(f"command line: {ov.key}: index {part} is out of range ({where} has "
                                  f"{len(node)} items)")
        if i == len(ov.parts) - 1:
            node[part] = copy.deepcopy(ov.value)
            return
        nxt = node[part] if isinstance(node, list) else node.get(part)
        here = f"{where}.{part}" if where else str(part)
        if isinstance(ov.parts[i + 1], int):
            if not isinstance(nxt, list):
                raise ConfigError(f"command line: {ov.key}: {here} is not a list in the config file, so it cannot "
                                  f"be indexed (give the whole list: {here}=[...])")
        elif isinstance(nxt, list):
            raise ConfigError(f"command line: {ov.key}: {here} is a list; index it with a number")
        elif not isinstance(nxt, dict):
            # A section the file lacks, or a scalar in the way: the override makes it a mapping,
            # as the same keys written in the file would; validation then judges it.
            nxt = {}
            node[part] = nxt
        node = nxt


def apply_overrides(data: dict[str, Any], overrides: Sequence[str | Override],
                    cwd: Optional[Path] = None) -> dict[str, Any]:
    """A copy of the YAML mapping ``data`` with ``overrides`` (``KEY=VALUE`` texts) merged in."""
    out = copy.deepcopy(data)
    for ov in overrides:
        _set(out, ov if isinstance(ov, Override) else parse_override(ov, cwd))
    return out


def override_source(key: str, overrides: Sequence[Override], file_source: str) -> str:
    """Who set the dotted ``key`` of a validation error: ``command line`` when an override set
    it, a key inside it or the section holding it; else ``file_source``."""
    for ov in overrides:
        k = ov.key
        if key == k or key.startswith(k + ".") or k.startswith(key + "."):
            return "command line"
    return file_source
