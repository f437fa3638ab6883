"""No settings file can carry a NaN or an infinity into the code: rollover.settings.coerce refuses a
non-finite float in every float field of every settings dataclass (only fields marked ALLOW_INF take inf).

The dataclasses are found by walking the project's packages, not listed by hand: every dataclass that
from_mapping can rebuild from its own defaults (the settings tables) gets NaN, inf and -inf in each of its
float fields, nested tables and lists included, and the answer must be one ConfigError naming the source,
the dotted key, the value and what was expected ("a finite number", or the field's own range where it has one).
"""
from __future__ import annotations

import dataclasses
import importlib
import math
import pkgutil
import typing

import pytest

import sim
from rollover.settings import ConfigError, coerce, from_mapping

PACKAGES = ("sim", "rig", "validation", "firmware_proto", "runformat", "rollover")


def _settings_classes() -> list[type]:
    found = {}
    for package in PACKAGES:
        root = importlib.import_module(package)
        names = [package] + [m.name for m in pkgutil.walk_packages(root.__path__, package + ".")]
        for name in names:
            if name.endswith("__main__"):
                continue
            try:
                module = importlib.import_module(name)
            except Exception:  # noqa: BLE001 - a module needing optional hardware libraries
                continue
            for obj in vars(module).values():
                if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == name:
                    found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [found[k] for k in sorted(found)]


def _as_toml(value):
    """A dataclass instance as the TOML-shaped mapping from_mapping reads (None: the key left out)."""
    if dataclasses.is_dataclass(value):
        return {f.metadata.get("key", f.name): _as_toml(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.init and getattr(value, f.name) is not None}
    if isinstance(value, tuple):
        return [_as_toml(v) for v in value]
    return value


def _float_paths(cls: type, data: dict, prefix: tuple = ()):
    """Every (path, allow_inf) of a float leaf in data, following cls's type hints into tables and lists."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f.metadata.get("key", f.name)
        if not f.init or key not in data:
            continue
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        base = args[0] if typing.get_origin(hint) in (typing.Union, __import__("types").UnionType) else hint
        if base is float:
            yield prefix + (key,), f.metadata.get("allow_inf", False)
        elif dataclasses.is_dataclass(base):
            yield from _float_paths(base, data[key], prefix + (key,))
        elif typing.get_origin(base) is tuple and data[key]:
            item = typing.get_args(base)[0]
            if item is float:
                yield prefix + (key, 0), f.metadata.get("allow_inf", False)
            elif dataclasses.is_dataclass(item):
                yield from _float_paths(item, data[key][0], prefix + (key, 0))


def _buildable():
    rows = []
    for cls in _settings_classes():
        try:
            data = _as_toml(cls())
            from_mapping(cls, data, "defaults.toml")
        except Exception:  # noqa: BLE001 - not a settings table (required fields, or not TOML-shaped)
            continue
        rows.append((cls, data))
    car = sim.load_preset("scale10")
    rows.append((type(car), sim.params_to_dict(car)))
    from rig.control.config import load_config
    controller = load_config()  # required PID gains: the shipped defaults as the valid table
    try:
        from_mapping(type(controller), _as_toml(controller), "defaults.toml")
        rows.append((type(controller), _as_toml(controller)))
    except ConfigError:
        pass  # its TOML shape differs from the dataclass (a builder converts units); its floats pass coerce too
    return rows


ROWS = _buildable()


def test_the_walk_finds_the_settings_tables():
    names = {cls.__name__ for cls, _ in ROWS}
    assert len(ROWS) >= 10 and {"VehicleParams", "LoopConfig", "ValidationConfig"} <= names, sorted(names)


def _set(data, path, value):
    data = __import__("copy").deepcopy(data)
    node = data
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize("cls,data", ROWS, ids=[cls.__qualname__ for cls, _ in ROWS])
def test_a_non_finite_float_in_any_field_is_one_config_error(cls, data):
    paths = list(_float_paths(cls, data))
    for path, allow_inf in paths:
        dotted = ".".join(str(p) for p in path if not isinstance(p, int))
        for bad in (math.nan, math.inf, -math.inf):
            if allow_inf and math.isinf(bad):
                continue
            with pytest.raises(ConfigError) as info:
                from_mapping(cls, _set(data, path, bad), "bad.toml")
            message = str(info.value)
            assert message.startswith("bad.toml: ") and "\n" not in message, message
            assert dotted.split(".")[-1] in message and repr(bad) in message, message
            # what was expected: "a finite number", or the field's or the class's own range (which names it)
            assert any(w in message for w in ("finite number", "expected", "must be")), message


def test_coerce_refuses_nan_always_and_inf_unless_the_field_opts_in():
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ConfigError, match=r"^f.toml: a.b must be a finite number, got "):
            coerce(bad, float, "f.toml", "a.b")
    assert coerce(math.inf, float, "f.toml", "a.b", allow_inf=True) == math.inf
    with pytest.raises(ConfigError, match="finite number or inf"):
        coerce(math.nan, float, "f.toml", "a.b", allow_inf=True)
    with pytest.raises(ConfigError, match=r"a\[1\] must be a finite number"):
        coerce([1.0, math.nan], tuple[float, ...], "f.toml", "a")
    assert coerce(3, float, "f.toml", "a") == 3.0
