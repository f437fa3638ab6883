"""Parameter uncertainty for Monte Carlo SIL studies: distributions from TOML, seeded correlated samples.

Each `[[parameter]]` names one quantity by its dotted path in the car file (`mass.sprung_kg`,
`geometry.sprung_cg_height_m`, `tire.mu`, `suspension.roll_stiffness_front_Nm_per_rad`,
`brake.delay_s`, ...) or in the SIL's sensor set (`sensors.gyro.bias`, `sensors.accel.noise_std`, ...),
with a normal (mean, std, optional min/max: truncated) or uniform (min, max) distribution. `relative = true`
makes the value a factor on the car's nominal value. `[[correlation]]` pairs (a, b, rho) correlate two
parameters through a Gaussian copula (each keeps its own marginal distribution). When a mass part changes,
mass.total_kg follows (the car file's mass balance). Shipped defaults: rig/studies/uncertainty/{suv,scale10}.toml.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import ndtr, ndtri

import sim
from firmware_proto.sensors import SensorConfig
from rollover.settings import ConfigError, from_mapping, load_resource, load_toml

DISTRIBUTIONS = ("normal", "uniform")
SENSOR_CHANNELS = ("accel", "gyro", "wheel_speed")
SENSOR_FIELDS = ("noise_std", "bias", "resolution", "latency_s")


@dataclass(frozen=True)
class Parameter:
    """One uncertain quantity: its dotted name and distribution (a factor on the nominal when relative)."""

    name: str
    distribution: str
    relative: bool = False
    mean: float | None = None
    std: float | None = None
    min: float | None = None
    max: float | None = None

    def __post_init__(self) -> None:
        where = f"parameter {self.name!r}"
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"{where}: distribution {self.distribution!r}; expected one of {', '.join(DISTRIBUTIONS)}")
        lo = -math.inf if self.min is None else self.min
        hi = math.inf if self.max is None else self.max
        if not lo < hi:
            raise ValueError(f"{where}: min {self.min!r} must be < max {self.max!r}")
        if self.distribution == "normal":
            if self.mean is None or self.std is None or not (math.isfinite(self.mean) and math.isfinite(self.std)
                                                             and self.std > 0.0):
                raise ValueError(f"{where}: a normal needs a finite mean and std > 0, got {self.mean!r}, {self.std!r}")
            if not lo <= self.mean <= hi:
                raise ValueError(f"{where}: mean {self.mean!r} outside [min, max] = [{self.min!r}, {self.max!r}]")
        else:
            if self.min is None or self.max is None or self.mean is not None or self.std is not None:
                raise ValueError(f"{where}: a uniform takes min and max only")
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"{where}: uniform bounds must be finite, got {self.min!r}, {self.max!r}")
        _check_name(self.name)

    def quantile(self, u: np.ndarray) -> np.ndarray:
        """The value at probability u in (0, 1) (the normal truncated to [min, max])."""
        if self.distribution == "uniform":
            return self.min + (self.max - self.min) * u
        a = 0.0 if self.min is None else ndtr((self.min - self.mean) / self.std)
        b = 1.0 if self.max is None else ndtr((self.max - self.mean) / self.std)
        x = self.mean + self.std * ndtri(a + u * (b - a))
        return np.clip(x, -np.inf if self.min is None else self.min, np.inf if self.max is None else self.max)


@dataclass(frozen=True)
class Correlation:
    """Rank-style correlation of two parameters' normal scores (Gaussian copula)."""

    a: str
    b: str
    rho: float

    def __post_init__(self) -> None:
        if not -1.0 < self.rho < 1.0:
            raise ValueError(f"correlation {self.a!r}-{self.b!r}: rho must be in (-1, 1), got {self.rho!r}")
        if self.a == self.b:
            raise ValueError(f"correlation of {self.a!r} with itself")


@dataclass(frozen=True)
class Uncertainty:
    """The uncertain parameters of one car and their correlations."""

    car: str
    parameter: tuple[Parameter, ...]
    correlation: tuple[Correlation, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        names = [p.name for p in self.parameter]
        if not names:
            raise ValueError("an uncertainty file needs at least one [[parameter]]")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"parameter {dup[0]!r} given twice")
        pairs = set()
        for c in self.correlation:
            for n in (c.a, c.b):
                if n not in names:
                    raise ValueError(f"correlation names {n!r}, which is no [[parameter]]; expected one of "
                                     f"{', '.join(names)}")
            key = frozenset((c.a, c.b))
            if key in pairs:
                raise ValueError(f"correlation {c.a!r}-{c.b!r} given twice")
            pairs.add(key)
        matrix = self.correlation_matrix()
        if np.min(np.linalg.eigvalsh(matrix)) <= 1e-12:
            raise ValueError("the correlations are not positive definite (no joint distribution has them)")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameter)

    def correlation_matrix(self) -> np.ndarray:
        names = self.names
        matrix = np.eye(len(names))
        for c in self.correlation:
            i, j = names.index(c.a), names.index(c.b)
            matrix[i, j] = matrix[j, i] = c.rho
        return matrix

    def sample(self, n: int, seed: int) -> np.ndarray:
        """(n, parameters) values (factors where relative): seeded, the same for the same n and seed."""
        if n < 1:
            raise ValueError(f"Monte Carlo needs n >= 1 variants, got {n}")
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
        z = rng.standard_normal((n, len(self.parameter))) @ np.linalg.cholesky(self.correlation_matrix()).T
        u = np.clip(ndtr(z), 1e-15, 1.0 - 1e-15)
        return np.column_stack([p.quantile(u[:, i]) for i, p in enumerate(self.parameter)])


def _check_name(name: str) -> None:
    parts = name.split(".")
    if parts[0] == "sensors":
        if len(parts) != 3 or parts[1] not in SENSOR_CHANNELS or parts[2] not in SENSOR_FIELDS:
            raise ValueError(f"parameter {name!r}: expected sensors.<{'|'.join(SENSOR_CHANNELS)}>."
                             f"<{'|'.join(SENSOR_FIELDS)}>")
        return
    sections = {f.name for f in dataclasses.fields(sim.VehicleParams)} - {"name", "description", "scale"}
    if len(parts) != 2 or parts[0] not in sections:
        raise ValueError(f"parameter {name!r}: expected <section>.<field> of the car file or "
                         "sensors.<channel>.<field>")
    if name == "mass.total_kg":
        raise ValueError("parameter 'mass.total_kg': vary the mass parts (sprung, unsprung); the total follows")


def load_uncertainty(path: str | Path) -> Uncertainty:
    """An uncertainty file."""
    return load_toml(lambda data, source: from_mapping(Uncertainty, data, source), path, what="uncertainty file")


def default_uncertainty(car_name: str) -> Uncertainty:
    """The shipped uncertainty of a preset car (suv, scale10)."""
    try:
        return load_resource(lambda data, source: from_mapping(Uncertainty, data, source), "rig.studies.uncertainty",
                             f"{car_name}.toml")
    except FileNotFoundError:
        raise ConfigError(f"no shipped uncertainty for car {car_name!r}; expected suv or scale10, "
                          "or give --uncertainty FILE.toml") from None


def check_relative(params: sim.VehicleParams, sensors: SensorConfig, uncertainty: Uncertainty) -> None:
    """A `relative` parameter needs a nominal value that is not zero: a factor on 0 (the suv's brake.delay_s,
    an empty wheel-speed bias) would vary nothing, silently. ConfigError naming the parameter."""
    doc = sim.params_to_dict(params)
    for p in uncertainty.parameter:
        if not p.relative:
            continue
        parts = p.name.split(".")
        if parts[0] == "sensors":
            nominal = getattr(getattr(sensors, parts[1]), parts[2])
            zero = not any(nominal) if isinstance(nominal, tuple) else nominal == 0.0
        else:
            value = (doc.get(parts[0]) or {}).get(parts[1])
            zero = isinstance(value, float) and value == 0.0
        if zero:
            raise ConfigError(f"uncertainty parameter {p.name!r}: relative = true, but the car {params.name!r} has "
                              f"{p.name} = {nominal if parts[0] == 'sensors' else value!r}, so every factor gives the "
                              "same value; give absolute values (relative = false)")


def apply(params: sim.VehicleParams, sensors: SensorConfig, uncertainty: Uncertainty,
          values: np.ndarray) -> tuple[sim.VehicleParams, SensorConfig]:
    """The car and sensors of one variant: each parameter set to its sampled value (or factor x nominal)."""
    doc = sim.params_to_dict(params)
    channels = {}
    for p, value in zip(uncertainty.parameter, values.tolist()):
        parts = p.name.split(".")
        if parts[0] == "sensors":
            channel = channels.get(parts[1]) or getattr(sensors, parts[1])
            nominal = getattr(channel, parts[2])
            if parts[2] == "bias":
                new = tuple(b * value for b in nominal) if p.relative else (value,)
            else:
                new = nominal * value if p.relative else value
            channels[parts[1]] = dataclasses.replace(channel, **{parts[2]: new})
            continue
        section, key = parts
        table = doc.get(section)
        if not isinstance(table, dict) or key not in table or not isinstance(table[key], float):
            raise ConfigError(f"uncertainty parameter {p.name!r}: the car {params.name!r} has no number {p.name}")
        table[key] = table[key] * value if p.relative else value
    m = doc["mass"]
    m["total_kg"] = m["sprung_kg"] + m["unsprung_front_kg"] + m["unsprung_rear_kg"]
    variant = sim.params_from_dict(doc, source=f"variant of {params.name}")
    return variant, dataclasses.replace(sensors, **channels) if channels else sensors
