"""Frozen-dataclass settings from TOML: every key checked, every error naming the file, key and what was expected.

    params = from_mapping(Cls, tomllib.loads(text), "car.toml")   # or load_toml(Cls, "car.toml", what="car file")

`from_mapping` walks a TOML-shaped dict into the frozen dataclass `Cls`: unknown keys are refused
and missing required ones reported (with their dotted path), values are checked against the field's
type hint (bool, int, float, str, `X | None`, `tuple[X, ...]`, a nested dataclass from a sub-table),
ints become floats where a float is wanted, and the class's own `__post_init__` range errors
(ValueError) come back as ConfigError with the source and table. Field metadata may add:
  "key":   the TOML key when it differs from the field name (e.g. "pass", a Python keyword);
  "doc":   what the field is, quoted when it is missing;
  "allow_inf": True (ALLOW_INF) lets a float be +-inf; otherwise every float must be finite (NaN never is);
  "check": a callable(value) -> None when fine, else a phrase like "must be positive"; `bounded(lo, hi,
           unit, why)` makes the usual one (a finite number in a physical range, with the reason), and
           `check_fields(self, table)` in __post_init__ holds dataclasses.replace to the same checks.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from rollover.errors import InputError

T = TypeVar("T")
Builder = Callable[[dict[str, Any], str], T]  # (TOML-shaped dict, source) -> settings

_EXPECTED = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
_PLURAL = {bool: "true/false values", int: "integers", float: "numbers", str: "strings"}


class ConfigError(InputError, ValueError):
    """A settings file or value that cannot be used; the message names the file, the key and what was expected."""


@dataclasses.dataclass(frozen=True)
class Bounded:
    """A field check: a finite number in [lo, hi] (an open end with lo_open / hi_open), with the physical reason.

    Called with a value it returns None when fine, else the phrase from_mapping quotes ("must be in
    [0.02, 1] s: ...). `describe(scale, unit)` states the range in another unit (a command-line option
    in ms or km/h), so a config file and an option share one bound.
    """

    lo: float
    hi: float
    unit: str = ""
    why: str = ""
    lo_open: bool = False
    hi_open: bool = False

    def contains(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below

    def describe(self, scale: float = 1.0, unit: str | None = None) -> str:
        """'in [lo, hi] unit (why)' with the ends divided by scale (the option's unit per SI unit)."""
        unit = self.unit if unit is None else unit
        text = (f"{'(' if self.lo_open else '['}{self.lo / scale:g}, {self.hi / scale:g}"
                f"{')' if self.hi_open else ']'}{' ' + unit if unit else ''}")
        return f"in {text}" + (f" ({self.why})" if self.why else "")

    def __call__(self, value: Any) -> str | None:
        return None if self.contains(value) else f"must be a finite number {self.describe()}"


def bounded(lo: float, hi: float, unit: str = "", why: str = "", *, lo_open: bool = False,
            hi_open: bool = False, **metadata: Any) -> dict[str, Any]:
    """Field metadata with a Bounded check: `x_s: float = field(default=0.1, metadata=bounded(0, 1, "s", why))`."""
    return {**metadata, "check": Bounded(lo, hi, unit, why, lo_open, hi_open)}


def check_fields(obj: Any, table: str = "") -> None:
    """Run every field's metadata check on the dataclass instance obj (for __post_init__, so that
    dataclasses.replace and direct construction are held to the same bounds as a TOML file)."""
    for f in dataclasses.fields(obj):
        check = f.metadata.get("check")
        value = getattr(obj, f.name)
        problem = check(value) if check is not None and value is not None else None  # None: `X | None` unset
        if problem:
            raise ConfigError(f"{_join(table, f.metadata.get('key', f.name))} {problem}, got {value!r}")


def field_bound(cls: type, name: str) -> Bounded:
    """The Bounded check declared on the field `name` of the dataclass cls."""
    check = next(f for f in dataclasses.fields(cls) if f.name == name).metadata.get("check")
    if not isinstance(check, Bounded):
        raise TypeError(f"{cls.__name__}.{name} declares no bounded(...) check")
    return check


ALLOW_INF: Mapping[str, Any] = types.MappingProxyType({"allow_inf": True})
"""Field metadata for a float setting that may be +-inf (never NaN): field(default=math.inf, metadata=ALLOW_INF)."""


def require(condition: bool, what: str, expected: str, got: Any) -> None:
    """Raise ConfigError('what: expected ..., got ...') unless condition holds (for __post_init__ checks)."""
    if not condition:
        raise ConfigError(f"{what}: expected {expected}, got {got!r}")


@functools.cache
def _fields(cls: type) -> dict[str, tuple[dataclasses.Field[Any], Any]]:
    """TOML key -> (field, resolved type hint) of the dataclass cls's init fields."""
    hints = typing.get_type_hints(cls)
    return {f.metadata.get("key", f.name): (f, hints[f.name]) for f in dataclasses.fields(cls) if f.init}


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _required(f: dataclasses.Field[Any]) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _optional_base(hint: Any) -> Any:
    """X of `X | None` (TOML has no null, so an optional key is just one that may be left out), else hint."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _missing_message(missing: list[tuple[str, dataclasses.Field[Any], Any]]) -> str:
    """'missing key a.b (doc)', 'missing section [c]', 'missing keys a.b, [c]'."""
    items = [f"[{path}]" if dataclasses.is_dataclass(_optional_base(hint))
             else path + (f" ({f.metadata['doc']})" if f.metadata.get("doc") else "")
             for path, f, hint in missing]
    word = "section" if all(i.startswith("[") for i in items) else "key"
    return f"missing {word}{'s' if len(items) > 1 else ''} {', '.join(items)}"


def coerce(value: Any, hint: Any, source: str, path: str, allow_inf: bool = False, finite: bool = True) -> Any:
    """value checked against the type hint (and converted: int to float, list to tuple, table to dataclass).

    A float must be finite (TOML spells nan and inf, and one of them in a gain or a limit would reach a
    division or a timeout): NaN is always refused, +-inf only accepted where the field opts in with
    metadata ALLOW_INF (a limit whose infinity means "none"). finite=False leaves that to the caller
    (from_mapping lets a field's own bound, which names the range, speak first)."""
    hint = _optional_base(hint)
    if dataclasses.is_dataclass(hint):
        return from_mapping(typing.cast(type, hint), value, source, path)
    if typing.get_origin(hint) is tuple:
        item, *rest = typing.get_args(hint)
        if rest != [Ellipsis]:
            raise TypeError(f"{path}: unsupported setting type {hint!r}; expected tuple[X, ...]")
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{source}: {path} must be a list of {_PLURAL.get(item, 'tables')}, got {value!r}")
        return tuple(coerce(v, item, source, f"{path}[{i}]", allow_inf, finite) for i, v in enumerate(value))
    if hint not in _EXPECTED:
        raise TypeError(f"{path}: unsupported setting type {hint!r}")
    ok = (isinstance(value, (int, float) if hint is float else hint)
          and (hint is bool or not isinstance(value, bool)))
    if not ok:
        raise ConfigError(f"{source}: {path} must be {_EXPECTED[hint]}, got {value!r}")
    if finite:
        _require_finite(value, hint, source, path, allow_inf)
    return float(value) if hint is float else value


def _require_finite(value: Any, hint: Any, source: str, path: str, allow_inf: bool) -> None:
    """A float (or a tuple of them) that is NaN, or +-inf where the field does not allow it, is refused."""
    items = value if isinstance(value, tuple) else (value,)
    for v in items:
        if isinstance(v, float) and not (math.isfinite(v) or (allow_inf and math.isinf(v))):
            raise ConfigError(f"{source}: {path} must be a finite number{' or inf' if allow_inf else ''}, got {v!r}")


def from_mapping(cls: type[T], data: Any, source: str = "<config>", prefix: str = "") -> T:
    """An instance of the frozen dataclass cls from a TOML table; prefix is the table's dotted path in source."""
    if not isinstance(data, Mapping):
        where = f"[{prefix}]" if prefix else "the document"
        raise ConfigError(f"{source}: {where} must be a table, got {type(data).__name__} {data!r}")
    fields = _fields(typing.cast(type, cls))
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ConfigError(f"{source}: unknown key{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(_join(prefix, k) for k in unknown)}; expected one of {', '.join(sorted(fields))}")
    missing = [(_join(prefix, k), f, hint) for k, (f, hint) in fields.items() if k not in data and _required(f)]
    if missing:
        raise ConfigError(f"{source}: {_missing_message(missing)}")
    values = {}
    for key, value in data.items():
        f, hint = fields[key]
        path = _join(prefix, key)
        values[f.name] = value = coerce(value, hint, source, path, f.metadata.get("allow_inf", False), finite=False)
        problem = f.metadata["check"](value) if "check" in f.metadata else None
        if problem:
            raise ConfigError(f"{source}: {path} {problem}, got {value!r}")
        # a non-finite number the field's own bound did not refuse (its message names the range)
        _require_finite(value, hint, source, path, f.metadata.get("allow_inf", False))
    try:
        return cls(**values)
    except ValueError as exc:  # the class's own range checks (ConfigError included)
        raise ConfigError(f"{source}: [{prefix}] {exc}" if prefix else f"{source}: {exc}") from None


def _build(build: type[T] | Builder[T], text: str, source: str) -> T:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    if isinstance(build, type) and dataclasses.is_dataclass(build):
        return typing.cast(T, from_mapping(build, data, source))
    return build(data, source)


def load_toml(build: type[T] | Builder[T], path: str | Path, what: str = "settings file") -> T:
    """Settings from a TOML file: build is a frozen dataclass or a builder(data, source); what names the file kind."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {path}: expected UTF-8 text (TOML), got byte 0x{exc.object[exc.start]:02x} "
                          f"at offset {exc.start}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {getattr(exc, 'strerror', None) or exc}") from None
    except ValueError as exc:  # a name the OS cannot take, e.g. with a NUL byte
        raise ConfigError(f"{what} {str(path)!r}: not a usable file name ({exc}); expected a path to a TOML file") \
            from None
    return _build(build, text, str(path))


def load_resource(build: type[T] | Builder[T], package: str, name: str) -> T:
    """Settings shipped as the TOML file name inside package (read through importlib.resources, so from a wheel too)."""
    text = resources.files(package).joinpath(name).read_text(encoding="utf-8")
    return _build(build, text, f"{package.replace('.', '/')}/{name}")
