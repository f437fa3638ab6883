"""The one settings loader (rollover.settings): types, optionals, tuples, nested tables, key paths, checks,
files."""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import pytest

from rollover.settings import ConfigError, from_mapping, load_resource, load_toml, require


@dataclass(frozen=True)
class Inner:
    gain: float
    count: int = 3
    on: bool = True
    bias: tuple[float, ...] = ()

    def __post_init__(self):
        require(self.count >= 1, "count", ">= 1", self.count)


@dataclass(frozen=True)
class Outer:
    name: str = field(metadata={"doc": "what this is"})
    inner: Inner
    limit_s: float | None = None
    tags: tuple[str, ...] = ("a",)
    rate_hz: float = field(default=1.0, metadata={"check": lambda v: None if v > 0 else "must be positive"})
    pass_rules: Inner = field(default=Inner(gain=1.0), metadata={"key": "pass"})


def build(data, source="x.toml"):
    return from_mapping(Outer, data, source)


def test_values_are_typed_and_converted():
    cfg = build({"name": "n", "inner": {"gain": 2, "bias": [1, 0.5]}, "limit_s": 3, "tags": ["p", "q"],
                 "pass": {"gain": 0.5, "count": 7, "on": False}})
    assert cfg.inner == Inner(gain=2.0, bias=(1.0, 0.5)) and isinstance(cfg.inner.gain, float)
    assert cfg.limit_s == 3.0 and isinstance(cfg.limit_s, float) and cfg.tags == ("p", "q")
    assert cfg.pass_rules == Inner(gain=0.5, count=7, on=False)
    assert build({"name": "n", "inner": {"gain": 1.0}}).limit_s is None


@pytest.mark.parametrize("data, message", [
    ({"inner": {"gain": 1.0}}, "x.toml: missing key name (what this is)"),
    ({"name": "n"}, "x.toml: missing section [inner]"),
    ({"name": "n", "inner": {}}, "x.toml: missing key inner.gain"),
    ({"name": "n", "inner": {"gain": 1.0, "gian": 2.0}}, "x.toml: unknown key inner.gian; expected one of bias, count, gain, on"),
    ({"name": "n", "inner": {"gain": 1.0}, "pass_rules": {}}, "unknown key pass_rules; expected one of"),
    ({"name": "n", "inner": {"gain": True}}, "x.toml: inner.gain must be a number, got True"),
    ({"name": "n", "inner": {"gain": 1.0, "count": 2.0}}, "x.toml: inner.count must be an integer, got 2.0"),
    ({"name": "n", "inner": {"gain": 1.0, "on": 1}}, "x.toml: inner.on must be true or false, got 1"),
    ({"name": 5, "inner": {"gain": 1.0}}, "x.toml: name must be a string, got 5"),
    ({"name": "n", "inner": 4}, "x.toml: [inner] must be a table, got int 4"),
    ({"name": "n", "inner": {"gain": 1.0, "bias": 0.1}}, "x.toml: inner.bias must be a list of numbers, got 0.1"),
    ({"name": "n", "inner": {"gain": 1.0, "bias": [0.1, "z"]}}, "x.toml: inner.bias[1] must be a number, got 'z'"),
    ({"name": "n", "inner": {"gain": 1.0}, "limit_s": "soon"}, "x.toml: limit_s must be a number, got 'soon'"),
    ({"name": "n", "inner": {"gain": 1.0}, "rate_hz": 0}, "x.toml: rate_hz must be positive, got 0.0"),
    ({"name": "n", "inner": {"gain": 1.0}, "pass": {"gain": 1.0, "count": 0}},
     "x.toml: [pass] count: expected >= 1, got 0"),
])
def test_errors_name_the_file_key_and_what_was_expected(data, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        build(data)


def test_files_and_resources(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('name = "n"\n[inner]\ngain = 2.0\n')
    assert load_toml(Outer, path).inner.gain == 2.0
    assert load_toml(lambda data, source: (data["name"], source), path) == ("n", str(path))
    with pytest.raises(ConfigError, match=r"widget file .*absent.toml does not exist"):
        load_toml(Outer, tmp_path / "absent.toml", what="widget file")
    with pytest.raises(ConfigError, match=r"cannot read settings file"):
        load_toml(Outer, tmp_path)
    path.write_text("name = \n")
    with pytest.raises(ConfigError, match=r"s.toml: not valid TOML"):
        load_toml(Outer, path)
    assert load_resource(lambda data, source: source, "sim.presets", "suv.toml") == "sim/presets/suv.toml"
