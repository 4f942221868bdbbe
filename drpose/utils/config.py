"""Typed, strictly validated YAML configs.

Every config model derives from :class:`StrictModel` (unknown keys are errors) and is
loaded through :func:`load_config`, which turns pydantic's errors into one readable
message naming the file and the dotted key.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Callable, Optional, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from drpose.utils.errors import not_text_reason, oserror_words

M = TypeVar("M", bound=BaseModel)


class ConfigError(ValueError):
    """A config file is unreadable or does not validate; the message names file and key."""


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


def _yaml_problem(e: yaml.YAMLError) -> str:
    """One line for a YAML error: what is wrong and where (PyYAML's own text spans lines)."""
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    what = getattr(e, "problem", None) or str(e).splitlines()[0]
    return f"{what} (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else what


def read_text_file(path: str | Path, what: str, error: type[Exception]) -> str:
    """The UTF-8 text of a small input file; ``error("<path>: <reason>")`` when it cannot be
    read or is not text (``what`` names the file's role: "config", "camera file")."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise error(f"{path}: cannot read {what}: {oserror_words(e)}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise error(f"{path}: {not_text_reason(e, line)}") from None


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping with ``yaml.safe_load``; errors name the file (one line each)."""
    path = Path(path)
    text = read_text_file(path, "config", ConfigError)
    if "\x00" in text:
        raise ConfigError(f"{path}: not a text file (it contains NUL bytes)")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: invalid YAML: {_yaml_problem(e)}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def validation_problems(err: ValidationError, prefix: str = "") -> list[tuple[str, str]]:
    """(dotted key, what is wrong) for each error of ``err``, in plain words."""
    out = []
    for e in err.errors():
        key = ".".join(str(p) for p in (prefix.split(".") if prefix else []) + list(e["loc"]))
        if e["type"] == "extra_forbidden":
            msg = "unknown key (misspelled?)"
        elif e["type"] == "missing":
            msg = "required key is missing"
        else:
            msg = e["msg"].removeprefix("Value error, ")  # our validators' ValueError text
        out.append((key, msg))
    return out


def format_validation_error(err: ValidationError, source: str, prefix: str = "",
                            source_for: Optional[Callable[[str], str]] = None) -> str:
    """One line per error: ``<source>: <dotted key>: <what is wrong>``. ``source_for(key)``,
    when given, names the source of each key instead (e.g. ``command line`` for an override)."""
    return "\n".join(f"{source_for(key) if source_for else source}: {key}: {msg}"
                     for key, msg in validation_problems(err, prefix))


def validate_config(model: type[M], data: Any, source: str = "<config>", prefix: str = "",
                    source_for: Optional[Callable[[str], str]] = None) -> M:
    """Validate ``data`` into ``model``; raise :class:`ConfigError` naming ``source`` (or
    ``source_for(key)``) and the key."""
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, source, prefix, source_for)) from None


def load_config(model: type[M], path: str | Path, section: str | None = None) -> M:
    """Load ``path`` (optionally only its top-level ``section``) into ``model``."""
    data = read_yaml(path)
    if section is not None:
        if section not in data:
            raise ConfigError(f"{path}: missing top-level section '{section}'")
        data = data[section]
    return validate_config(model, data, str(path), prefix=section or "")


def config_hash(obj: BaseModel | dict | list | Any) -> str:
    """Stable short hash of a config (or section) for staleness checks."""
    if isinstance(obj, BaseModel):
        obj = obj.model_dump(mode="json")
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
