"""Controller settings: frozen dataclasses loaded from TOML with validation, scaled to a car by similitude."""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from pathlib import Path

from rig.control.allocation import AllocationConfig
from rig.control.pid import PidGains
from rig.control.estimation import EstimatorConfig
from rollover.settings import Bounded, ConfigError, check_fields, coerce, from_mapping, load_resource, load_toml

# one bound for the controller's rate, in a controller file, on the car it is scaled to and on the command line
RATE_BOUND = Bounded(10.0, 10_000.0, "Hz", "the controller rate: below 10 Hz it misses the 1/10 car's 0.12 s roll "
                     "period, above 10 kHz it outruns every IMU")

# TOML keys given in degrees at the edge, and the SI field each one fills.
_DEGREE_KEYS = {
    "threshold_deg": ("threshold", math.radians),
    "roll_ref_deg": ("roll_ref_rad", math.radians),
    "roll_norm_deg": ("roll_norm_rad", math.radians),
    "roll_rate_norm_dps": ("roll_rate_norm_radps", math.radians),
}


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
    rate_hz: float = dataclasses.field(metadata={"check": RATE_BOUND})
    pid_ltr: PidGains
    pid_roll: PidGains
    fuzzy: FuzzyConfig
    allocation: AllocationConfig
    estimator: EstimatorConfig

    def __post_init__(self) -> None:  # a file's rate_hz = 1e9 hung `rig sil`; every user of the settings is held to it
        check_fields(self)

    def for_car(self, params) -> "ControllerConfig":
        """These settings moved from the reference car to `params` by Froude similitude (spec 8.3)."""
        length, mass = similitude_ratios(params, self.reference_car)
        if length == 1.0 and mass == 1.0:
            return self
        torque, time = mass * length, math.sqrt(length)
        if not RATE_BOUND.contains(self.rate_hz / time):
            raise ConfigError(f"controller rate_hz {self.rate_hz:g} Hz on {self.reference_car} is "
                              f"{self.rate_hz / time:g} Hz on {params.name}; expected {RATE_BOUND.describe()}")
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


def _si_keys(data: dict, source: str) -> dict:
    """The document with each degree key turned into the SI field it fills, in the sections that have that field."""
    hints = typing.get_type_hints(ControllerConfig)
    out = dict(data)
    for name, table in data.items():
        cls = hints.get(name)
        if not (dataclasses.is_dataclass(cls) and isinstance(table, dict)):
            continue
        fields = {f.name for f in dataclasses.fields(cls)}
        out[name] = table = dict(table)
        for key, (field_name, convert) in _DEGREE_KEYS.items():
            if key in table and field_name in fields:
                if field_name in table:
                    raise ConfigError(f"{source}: {name}.{key} and {name}.{field_name} both given; expected one")
                table[field_name] = convert(coerce(table.pop(key), float, source, f"{name}.{key}"))
    return out


def config_from_dict(data: dict, source: str = "<dict>") -> ControllerConfig:
    """Validate a TOML-shaped dict into a ControllerConfig."""
    config = from_mapping(ControllerConfig, _si_keys(data, source), source)
    if not config.reference_car:
        raise ConfigError(f"{source}: reference_car must be the name of the car the settings were designed on")
    return config


def load_config(path: str | Path | None = None) -> ControllerConfig:
    """Load a controller file (the shipped SUV reference settings when path is None)."""
    if path is None:
        return load_resource(config_from_dict, "rig.control", "defaults.toml")
    return load_toml(config_from_dict, path, what="controller file")
