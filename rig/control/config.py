"""Controller settings: frozen dataclasses loaded from TOML with validation, scaled to a car by similitude."""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from rig.control.allocation import AllocationConfig
from rig.control.pid import PidGains
from rig.estimation import EstimatorConfig

# TOML keys given in degrees at the edge, and the SI field each one fills.
_DEGREE_KEYS = {
    "threshold_deg": ("threshold", math.radians),
    "roll_ref_deg": ("roll_ref_rad", math.radians),
    "roll_norm_deg": ("roll_norm_rad", math.radians),
    "roll_rate_norm_dps": ("roll_rate_norm_radps", math.radians),
}


class ConfigError(ValueError):
    """A controller file that is missing a field, has an unknown one, or a value out of range."""


@dataclass(frozen=True)
class FuzzyConfig:
    """Input scaling of the Mamdani law (spec 7.4) and the resolution of its lookup surface."""

    roll_ref_rad: float
    roll_norm_rad: float
    roll_rate_norm_radps: float
    surface_points: int = 81

    def __post_init__(self) -> None:
        if not (self.roll_ref_rad >= 0.0 and self.roll_norm_rad > 0.0 and self.roll_rate_norm_radps > 0.0):
            raise ValueError("fuzzy roll_ref must be >= 0 and roll_norm, roll_rate_norm > 0")
        if not (isinstance(self.surface_points, int) and self.surface_points >= 11):
            raise ValueError(f"fuzzy surface_points must be an integer >= 11, got {self.surface_points!r}")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the rollover controller needs besides the car's parameters."""

    reference_car: str
    rate_hz: float
    pid_ltr: PidGains
    pid_roll: PidGains
    fuzzy: FuzzyConfig
    allocation: AllocationConfig
    estimator: EstimatorConfig

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise ValueError(f"controller rate_hz must be > 0, got {self.rate_hz!r}")

    def for_car(self, params) -> "ControllerConfig":
        """These settings moved from the reference car to `params` by Froude similitude (spec 8.3)."""
        length, mass = similitude_ratios(params, self.reference_car)
        if length == 1.0 and mass == 1.0:
            return self
        torque, time = mass * length, math.sqrt(length)
        return dataclasses.replace(
            self,
            reference_car=params.name,
            rate_hz=self.rate_hz / time,
            pid_ltr=self.pid_ltr.scaled(gain=torque, time=time),
            pid_roll=self.pid_roll.scaled(gain=torque, time=time),
            fuzzy=dataclasses.replace(self.fuzzy, roll_rate_norm_radps=self.fuzzy.roll_rate_norm_radps / time),
            estimator=self.estimator.scaled(time),
        )


def similitude_ratios(params, reference_car: str) -> tuple[float, float]:
    """(lambda_L, lambda_m) of a car against the car its controller settings were designed on."""
    if params.name == reference_car:
        return 1.0, 1.0
    if params.scale.reference != reference_car:
        raise ConfigError(f"car {params.name!r} declares no scale against {reference_car!r} "
                          f"([scale] reference = {params.scale.reference!r}); give it its own controller file")
    return params.scale.length_ratio, params.scale.mass_ratio


def _section(cls, table: Any, name: str, source: str):
    """Build one frozen dataclass from a TOML table, naming the file and field on any problem."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    values: dict[str, Any] = {}
    for key, value in table.items():
        field_name, convert = _DEGREE_KEYS.get(key, (key, None))
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {name}.{key} must be a number, got {value!r}")
        values[field_name] = convert(value) if convert else value
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {', '.join(f'{name}.{k}' for k in unknown)}; "
                          f"expected {', '.join(sorted(fields))}")
    missing = [k for k, f in fields.items() if k not in values
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{source}: missing field(s) {', '.join(f'{name}.{k}' for k in missing)}")
    for key, f in fields.items():
        if key in values and f.type in ("float", float):
            values[key] = float(values[key])
    try:
        return cls(**values)
    except ValueError as exc:
        raise ConfigError(f"{source}: [{name}] {exc}") from None


def config_from_dict(data: dict, source: str = "<dict>") -> ControllerConfig:
    """Validate a TOML-shaped dict into a ControllerConfig."""
    sections = {"pid_ltr": PidGains, "pid_roll": PidGains, "fuzzy": FuzzyConfig,
                "allocation": AllocationConfig, "estimator": EstimatorConfig}
    expected = {"reference_car", "rate_hz", *sections}
    unknown, missing = sorted(set(data) - expected), sorted(expected - set(data))
    if unknown or missing:
        raise ConfigError(f"{source}: " + "; ".join(
            part for part in (unknown and f"unknown key(s) {', '.join(unknown)}",
                              missing and f"missing key(s) {', '.join(missing)}") if part))
    if not (isinstance(data["reference_car"], str) and data["reference_car"]):
        raise ConfigError(f"{source}: reference_car must be the name of the car the settings were designed on")
    built = {name: _section(cls, data[name], name, source) for name, cls in sections.items()}
    rate = data["rate_hz"]
    if isinstance(rate, bool) or not isinstance(rate, (int, float)):
        raise ConfigError(f"{source}: rate_hz must be a number, got {rate!r}")
    try:
        return ControllerConfig(reference_car=data["reference_car"], rate_hz=float(rate), **built)
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_config(path: str | Path | None = None) -> ControllerConfig:
    """Load a controller file (the shipped SUV reference settings when path is None)."""
    if path is None:
        text, source = (resources.files("rig.control") / "defaults.toml").read_text(), "rig/control/defaults.toml"
    else:
        try:
            text, source = Path(path).read_text(), str(path)
        except OSError as exc:
            raise ConfigError(f"cannot read controller file {path}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return config_from_dict(data, source)
