"""sil_prediction.json: the SIL's prediction of every test of a campaign (schema "rig-sil-prediction/1").

    write(campaign_dir / SIL_PREDICTION, SilPrediction(model_car="scale10", seed=7, rows=(SilTest(...), ...)))
    prediction = read(campaign_dir / SIL_PREDICTION)      # the same dataclasses back; a bad field named
    prediction.test("fishhook", 40.0, "pid-ltr").estimate.peak_roll_rad

`rig campaign` writes it once, before the runs (rig.campaign.campaign.ensure_sil_prediction: the rig's model car
driven in rig.studies.sil with each test's maneuver and controller settings); the campaign report reads it
(validation.campaign_report) and sets it next to the car's runs. Layout (SI units):

    schema      "rig-sil-prediction/1"
    model_car   the plan's model car (its name or file)
    rows        one per test of the campaign, in the manifest's order of first appearance; a test (maneuver,
                speed_kph, controller) appears once:
                  maneuver, speed_kph (the plan's entry speed, km/h as planned), controller,
                  car (the model car's name), speed_mps (the maneuver's entry speed), duration_s (its duration),
                  rate_hz (the SIL's control rate), two_wheel_lift (true/false: did the simulated car lift),
                  estimate and truth: the maneuver's figures (Peaks) from the controller's estimates and from
                  the plant's true state: peak_roll_rad, peak_abs_ltr (1), peak_roll_rate_radps (peak |.|),
                  speed_lost_mps (first - last sample; negative if the car gained speed)
    seed        the plan's seed (the SIL's sensor noise)

Every figure is a finite number: NaN would be written as null and is refused on both sides, like a
missing field, so a reader never meets a hole. This module knows the file only.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import jsonio
from .run import RunFormatError

SCHEMA = "rig-sil-prediction/1"
SIL_PREDICTION = "sil_prediction.json"


def _finite(value: Any, where: str, positive: bool = False) -> float:
    """value as a float if it is a finite number (positive if asked), else a RunFormatError naming `where`."""
    expected = "a finite number > 0" if positive else "a finite number"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RunFormatError(f"{where}: {_short(value)}; expected {expected}")
    out = float(value)
    if not math.isfinite(out) or (positive and out <= 0):
        raise RunFormatError(f"{where}: {out!r}; expected {expected}")
    return out


def _text(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise RunFormatError(f"{where}: {_short(value)}; expected a non-empty string")
    return value


def _at(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _short(value: Any) -> str:
    """A value as a message names it: null for None, at most 60 characters."""
    text = "null" if value is None else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _object(doc: Any, cls: type, where: str) -> Mapping[str, Any]:
    """doc, once it is an object holding every field of cls and nothing else."""
    if not isinstance(doc, Mapping):
        raise RunFormatError(f"{where or 'document'}: {_short(doc)}; expected an object with "
                             f"{', '.join(_names(cls))}")
    for name in _names(cls):
        if name not in doc:
            raise RunFormatError(f"{_at(where, name)}: missing; expected {_EXPECTED.get(name, 'a finite number')}")
    unknown = sorted(set(doc) - set(_names(cls)))
    if unknown:
        raise RunFormatError(f"{_at(where, unknown[0])}: unknown field; expected only {', '.join(_names(cls))}")
    return doc


def _names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.name != "schema"]


_EXPECTED = {"maneuver": "a non-empty string", "controller": "a non-empty string", "car": "a non-empty string",
             "model_car": "a non-empty string", "two_wheel_lift": "true or false", "estimate": "an object of peaks",
             "truth": "an object of peaks", "rows": "a list of tests", "seed": "an integer"}


@dataclass(frozen=True)
class Peaks:
    """A maneuver's figures, the ones the campaign report compares with the car's runs (SI)."""

    peak_roll_rad: float
    peak_abs_ltr: float
    peak_roll_rate_radps: float
    speed_lost_mps: float

    def __post_init__(self) -> None:
        for name in _names(Peaks):
            object.__setattr__(self, name, _finite(getattr(self, name), name))

    @classmethod
    def from_dict(cls, doc: Any, where: str) -> Peaks:
        doc = _object(doc, cls, where)
        return cls(*(_finite(doc[name], _at(where, name)) for name in _names(cls)))


@dataclass(frozen=True)
class SilTest:
    """The SIL's run of one test of the campaign."""

    maneuver: str
    speed_kph: float  # the plan's entry speed, as planned
    controller: str
    car: str  # the model car's name
    speed_mps: float  # the maneuver's entry speed
    duration_s: float
    rate_hz: float
    estimate: Peaks  # from the controller's estimates, like the car's runs
    truth: Peaks  # from the simulated plant's true state
    two_wheel_lift: bool

    def __post_init__(self) -> None:
        for name in ("maneuver", "controller", "car"):
            _text(getattr(self, name), name)
        for name in ("speed_kph", "speed_mps", "duration_s", "rate_hz"):
            object.__setattr__(self, name, _finite(getattr(self, name), name, positive=True))
        for name in ("estimate", "truth"):
            if not isinstance(getattr(self, name), Peaks):
                raise RunFormatError(f"{name}: {_short(getattr(self, name))}; expected Peaks")
        if not isinstance(self.two_wheel_lift, bool):
            raise RunFormatError(f"two_wheel_lift: {_short(self.two_wheel_lift)}; expected true or false")

    @property
    def test(self) -> tuple[str, float, str]:
        """What names the test in the campaign (runformat.campaign.Entry.test)."""
        return self.maneuver, self.speed_kph, self.controller

    @classmethod
    def from_dict(cls, doc: Any, where: str) -> SilTest:
        doc = _object(doc, cls, where)
        values: dict[str, Any] = {}
        for name in _names(cls):
            at = _at(where, name)
            if name in ("maneuver", "controller", "car"):
                values[name] = _text(doc[name], at)
            elif name in ("estimate", "truth"):
                values[name] = Peaks.from_dict(doc[name], at)
            elif name == "two_wheel_lift":
                if not isinstance(doc[name], bool):
                    raise RunFormatError(f"{at}: {_short(doc[name])}; expected true or false")
                values[name] = doc[name]
            else:
                values[name] = _finite(doc[name], at, positive=True)
        return cls(**values)


@dataclass(frozen=True)
class SilPrediction:
    """The whole sil_prediction.json."""

    model_car: str
    rows: tuple[SilTest, ...]
    seed: int
    schema: str = SCHEMA

    def __post_init__(self) -> None:
        object.__setattr__(self, "rows", tuple(self.rows))
        _text(self.model_car, "model_car")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise RunFormatError(f"seed: {self.seed!r}; expected an integer")
        seen: dict[tuple[str, float, str], int] = {}
        for i, row in enumerate(self.rows):
            if not isinstance(row, SilTest):
                raise RunFormatError(f"rows[{i}]: {row!r}; expected a SilTest")
            if row.test in seen:
                maneuver, speed, controller = row.test
                raise RunFormatError(f"rows[{i}]: test {maneuver} at {speed:g} km/h with {controller} again "
                                     f"(rows[{seen[row.test]}]); expected each test once")
            seen[row.test] = i

    def test(self, maneuver: str, speed_kph: float, controller: str) -> SilTest | None:
        """The prediction of one test, or None when the SIL did not run it."""
        for row in self.rows:
            if row.test == (maneuver, float(speed_kph), controller):
                return row
        return None

    def to_dict(self) -> dict[str, Any]:
        """The document, its keys in the order rig-sil-prediction/1 has always been written in."""
        return {"schema": self.schema, "model_car": self.model_car,
                "rows": [dataclasses.asdict(row) for row in self.rows], "seed": self.seed}

    @classmethod
    def from_dict(cls, doc: Any) -> SilPrediction:
        """The prediction of a parsed document; RunFormatError names the field (from the document's root)."""
        if not isinstance(doc, Mapping):
            raise RunFormatError(f"document: {_short(doc)}; expected a {SCHEMA} object")
        if doc.get("schema") != SCHEMA:
            raise RunFormatError(f"schema: {_short(doc.get('schema'))}; expected {SCHEMA!r}")
        doc = _object({k: v for k, v in doc.items() if k != "schema"}, cls, "")
        rows = doc["rows"]
        if not isinstance(rows, list):
            raise RunFormatError(f"rows: {_short(rows)}; expected a list of tests")
        seed = doc["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise RunFormatError(f"seed: {_short(seed)}; expected an integer")
        tests = tuple(SilTest.from_dict(row, f"rows[{i}]") for i, row in enumerate(rows))
        return cls(model_car=_text(doc["model_car"], "model_car"), rows=tests, seed=seed)


def write(path: str | Path, doc: SilPrediction) -> Path:
    """Write the prediction atomically (runformat.jsonio); the path written."""
    path = Path(path)
    jsonio.write_atomic(path, doc.to_dict())
    return path


def read(path: str | Path) -> SilPrediction:
    """The prediction in the file at `path`; RunFormatError (or jsonio.JsonError) names the file, the field, the
    value and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise RunFormatError(f"{path}: no SIL prediction; expected the {SCHEMA} file `rig campaign` writes "
                             "before the runs")
    doc = jsonio.read(path)
    try:
        return SilPrediction.from_dict(doc)
    except RunFormatError as exc:
        raise RunFormatError(f"{path}: {exc}") from None
