"""Frozen-dataclass configuration from TOML-shaped dicts, with errors that name the bad field.

`from_mapping(Cls, data, source)` builds `Cls` (a frozen dataclass) from a dict: unknown keys are
refused, numbers are checked against the field's type, nested dataclass fields are built from
sub-tables, and the class's own `__post_init__` checks ranges by raising ConfigError.
"""
from __future__ import annotations

import dataclasses
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value or file that cannot be used; the message names it."""


def require(condition: bool, what: str, expected: str, got: Any) -> None:
    """Raise ConfigError('what: expected ..., got ...') unless condition holds."""
    if not condition:
        raise ConfigError(f"{what}: expected {expected}, got {got!r}")


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """value checked against a type hint (float, int, bool, tuple[float, ...], dataclass)."""
    if dataclasses.is_dataclass(hint):
        require(isinstance(value, Mapping), where, "a table", value)
        return from_mapping(hint, value, where)
    origin = typing.get_origin(hint)
    if origin is tuple:
        item = typing.get_args(hint)[0]
        require(isinstance(value, (list, tuple)), where, "an array", value)
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if hint is bool:
        require(isinstance(value, bool), where, "true or false", value)
        return value
    if hint is int:
        require(isinstance(value, int) and not isinstance(value, bool), where, "an integer", value)
        return value
    if hint is float:
        require(isinstance(value, (int, float)) and not isinstance(value, bool), where, "a number", value)
        return float(value)
    if hint is str:
        require(isinstance(value, str), where, "a string", value)
        return value
    raise TypeError(f"{where}: unsupported field type {hint!r}")


def from_mapping(cls: type[T], data: Mapping[str, Any], source: str = "<config>") -> T:
    """An instance of the frozen dataclass `cls` from a dict, unknown keys refused."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {unknown}; expected some of {names}")
    kwargs = {k: _coerce(v, hints[k], f"{source}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_toml(cls: type[T], path: str | Path) -> T:
    """An instance of `cls` from a TOML file; a missing or malformed file is a ConfigError."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return from_mapping(cls, data, str(path))
