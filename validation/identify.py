"""Parameter identification: fit the uncertain parameters of the car to one or more logged runs.

    result = identify(["runs/<run1>", "runs/<run2>"], parameters=("roll_stiffness", "c_alpha_front"))
    result.estimates["roll_stiffness"].value, .ci95      # N*m/rad and its 95 % interval
    Path("car_identified.toml").write_text(sim.params_to_toml(result.params))

scipy.optimize.least_squares minimises the residuals of the key channels (simulation minus
measurement on a decimated grid, each channel divided by its measured standard deviation) over
log-factors of the parameters (so they stay positive and are scaled alike) and nuisance
parameters: the time offset between the log and the model (sensor latency) and, per run, the
entry speed (a factor, the wheel speeds' estimate is off by ~0.1 %) and a roll-rate bias
correction (the straight segment's gyro bias estimate is off by ~1e-4 rad/s, a drift of the
integrated roll). The Jacobian is by forward differences, re-simulating only what a column moves.
A parameter that scales a front/rear pair scales both; the CG height moves the sprung CG height by
the same amount times m / m_s, keeping the mass-weighted total consistent.

The 95 % intervals (METHOD, printed with every result) combine three standard uncertainties of
ln(parameter): the sandwich (J^T J)^-1 S (J^T J)^-1 with a Newey-West (Bartlett) long-run variance S
over hac_window_s within each run, the four channels' score terms summed per instant; a linearised
delete-one-channel jackknife (one Gauss-Newton step without each channel: measurement-chain errors
the channels disagree on, which the residuals of one fit cannot show); with 2+ runs a linearised
delete-one-run jackknife. The 95 % factor is Student's t at their Welch-Satterthwaite degrees of
freedom (HAC ~3 T / M, jackknives G - 1). Measured by tests/validation/test_identify_coverage.py on 16
synthetic data sets (1-5 runs, fishhooks and J-turns): 93.8-100 % per parameter, where the plain
Newey-West sandwich of before covered 50-88 % (8 data sets, 1 mrad steering noise). Noise on the steering is an input error the fit
cannot remove (errors in variables): at 1 mrad it biases the cornering stiffnesses and CG height by
a few tenths of a percent: on the same 16 sets with 1 mrad, front cornering stiffness 87.5 % (README).

Two groups of parameters are fitted apart (Parameter.group, one group per fit). The lateral ones (the
five above, the yaw inertia and the CG's distance to the front axle) to the IMU channels of steering runs,
the time offset fitted. The longitudinal ones (the brake delay, the brake map's gain, the rolling
resistance) to the four wheel speeds of straight runs (sim.catalog.straight_braking with its brake
program, coast_down), the time offset held at the wheel-speed sensor's 2.5 ms latency: in a straight run
a fitted offset and the delay move the wheel speeds alike. The delay is fitted on a linear scale
(value +/- k u), as a continuous shift of the commanded torque (validation.identify_brakes), from the best
of a 0-100 ms scan (each misaligned pulse edge is a local minimum of the cost). Measured by
tests/validation/test_identify_brakes_coverage.py (20 cars with delays of 5-40 ms and gains x0.7-1.3, 30 straight-
braking runs): delay 20 of 20, gain 19 of 20, median half-widths 0.50 ms and 0.25 %; and for the yaw
inertia and CG position by tests/validation/test_identify_inertia_coverage.py (12 cars, seven parameters, 24
steering runs): 12 of 12 each. `parameters_for` picks the group from the runs' maneuvers.

Intervals that cover the truth do not say the model is right: a car that differs in structure (mass,
roll inertia, a brake delay, the CG's position) is fitted as well as the five parameters can, with wide
intervals. `result.model_structure` (validation.structure) says whether the structure is adequate: the
residuals' whiteness and the cost against the floor the sensors' noise alone gives on the fitted
model's own output, and the time offset against the IMU's latency (simulated 1.5 s fishhooks: cost
x1.09 its floor for a car differing only in the fitted parameters, x11-354 for the mismatched ones).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import optimize
from scipy import stats

import sim
from firmware_proto.sensors import SensorConfig
from rollover.errors import InputError
from runformat.provenance import provenance

from .analysis import RunAnalysis, analyse
from .config import ValidationConfig, load_config
from .identify_brakes import brake_inputs
from .measured import WHEEL_CHANNELS
from .resim import resimulate
from .rundir import RunError, load_source
from .structure import (EXPECTED_LATENCY_S, FIT_CHANNELS, LIMITS, WHITENESS_HZ, ChannelAgreement, ModelStructure,
                        OffsetCheck, Target, assess, run_floor, whiteness_of)


@dataclass(frozen=True)
class Parameter:
    """An identifiable parameter: how to read it and how to set it on a VehicleParams.

    scale "log": fitted as ln(value / nominal) (positive, scaled alike), its interval value * exp(+/- k u);
    "linear": fitted as (value - nominal) / step (a value that may be zero, as a delay), within `limits`,
    its interval value +/- k u. group "lateral": fitted to the IMU channels (validation.structure.FIT_CHANNELS)
    of steering runs, the time offset fitted; "longitudinal": fitted to the four wheel speeds of straight
    runs, the time offset held at the wheel-speed sensor's latency (WHEEL_LATENCY_S: a fitted offset and the
    brake delay move the wheel speeds alike, and nothing else in a straight run tells them apart)."""

    name: str
    unit: str
    get: Callable[[sim.VehicleParams], float]
    set: Callable[[sim.VehicleParams, float], sim.VehicleParams]
    scale: str = "log"
    step: float = 1.0  # linear scale: the fitted variable's unit, in the parameter's unit
    limits: tuple[float, float] = (-math.inf, math.inf)  # linear scale: the physical range
    group: str = "lateral"
    start_grid: tuple[float, ...] = ()  # values scanned for the fit's starting point (the best one is taken)


def _scale_pair(section: str, front: str, rear: str):
    def get(p):
        s = getattr(p, section)
        return getattr(s, front) + getattr(s, rear)

    def set_(p, value):
        s = getattr(p, section)
        k = value / (getattr(s, front) + getattr(s, rear))
        return replace(p, **{section: replace(s, **{front: getattr(s, front) * k, rear: getattr(s, rear) * k})})
    return get, set_


def _field(section: str, name: str):
    def get(p):
        return getattr(getattr(p, section), name)

    def set_(p, value):
        return replace(p, **{section: replace(getattr(p, section), **{name: value})})
    return get, set_


def _set_cg_height(p: sim.VehicleParams, value: float) -> sim.VehicleParams:
    g = p.geometry
    dh = value - g.cg_height_m
    return replace(p, geometry=replace(g, cg_height_m=value,
                                       sprung_cg_height_m=g.sprung_cg_height_m + dh * p.mass.total_kg / p.mass.sprung_kg))


def _set_cg_to_front_axle(p: sim.VehicleParams, value: float) -> sim.VehicleParams:
    g = p.geometry
    wheelbase = g.cg_to_front_axle_m + g.cg_to_rear_axle_m
    return replace(p, geometry=replace(g, cg_to_front_axle_m=value, cg_to_rear_axle_m=wheelbase - value))


def _brake_gain(p: sim.VehicleParams) -> float:
    return p.brake.torque_max_front_Nm


def _set_brake_gain(p: sim.VehicleParams, value: float) -> sim.VehicleParams:
    b = p.brake
    k = value / b.torque_max_front_Nm
    return replace(p, brake=replace(b, torque_max_front_Nm=value, torque_max_rear_Nm=b.torque_max_rear_Nm * k))


PARAMETERS: dict[str, Parameter] = {
    "roll_stiffness": Parameter("roll_stiffness", "N*m/rad", *_scale_pair(
        "suspension", "roll_stiffness_front_Nm_per_rad", "roll_stiffness_rear_Nm_per_rad")),
    "roll_damping": Parameter("roll_damping", "N*m*s/rad", *_scale_pair(
        "suspension", "roll_damping_front_Nms_per_rad", "roll_damping_rear_Nms_per_rad")),
    "c_alpha_front": Parameter("c_alpha_front", "N/rad", *_field("tire", "cornering_stiffness_front_N_per_rad")),
    "c_alpha_rear": Parameter("c_alpha_rear", "N/rad", *_field("tire", "cornering_stiffness_rear_N_per_rad")),
    "cg_height": Parameter("cg_height", "m", lambda p: p.geometry.cg_height_m, _set_cg_height),
    # the CG's longitudinal position: the wheelbase kept, the rear distance its complement
    "cg_to_front_axle": Parameter("cg_to_front_axle", "m", lambda p: p.geometry.cg_to_front_axle_m,
                                  _set_cg_to_front_axle),
    "yaw_inertia": Parameter("yaw_inertia", "kg*m^2", *_field("inertia", "yaw_kgm2")),
    # the brake map's gain: the front wheel's torque at full duty, the rear's scaled alike (factor = map scale)
    "brake_gain": Parameter("brake_gain", "N*m", _brake_gain, _set_brake_gain, group="longitudinal"),
    # a pure delay's cost has a local minimum for each misaligned pulse edge: the fit starts from a scan. The
    # scans leave out the lower limit: least_squares' trust region steps a variable at its bound by its distance
    # to it, so a start there stays there (a delay and a rolling resistance started at 0 were not moved)
    "brake_delay": Parameter("brake_delay", "s", *_field("brake", "delay_s"), scale="linear", step=1e-3,
                             limits=(0.0, 0.2), group="longitudinal",
                             start_grid=tuple(float(v) for v in np.arange(0.0005, 0.1001, 0.0025))),
    "rolling_resistance": Parameter("rolling_resistance", "1", *_field("wheel", "rolling_resistance"),
                                    scale="linear", step=1e-3, limits=(0.0, 0.2), group="longitudinal",
                                    start_grid=(0.001, 0.005, 0.01, 0.02, 0.04)),
}
DEFAULT_PARAMETERS = ("roll_stiffness", "roll_damping", "c_alpha_front", "c_alpha_rear", "cg_height")
BRAKE_PARAMETERS = ("brake_delay", "brake_gain")  # what straight-line braking runs are fitted for by default
GROUP_CHANNELS = {"lateral": FIT_CHANNELS, "longitudinal": WHEEL_CHANNELS}
WHEEL_LATENCY_S = SensorConfig().wheel_speed.latency_s  # firmware_proto.sensors' wheel-speed latency, 2.5 ms
LONGITUDINAL_MANEUVERS = ("straight-braking", "coast-down")  # run.json maneuver names of straight runs


def parameters_for(maneuvers: Mapping[str, str | None]) -> tuple[str, ...]:
    """What `rig identify` fits by default, from each run's maneuver name (label -> run.json's maneuver name,
    None for a bare log): steering runs the lateral five (DEFAULT_PARAMETERS); straight-line braking runs
    the brake delay and gain, with coast-down runs also the rolling resistance; coast-downs alone the
    rolling resistance. Steering and straight runs mixed are an InputError (the two groups are fitted apart)."""
    straight = {k for k, m in maneuvers.items() if m in LONGITUDINAL_MANEUVERS}
    if not straight:
        return DEFAULT_PARAMETERS
    steering = sorted(set(maneuvers) - straight)
    if steering:
        raise InputError(f"runs {', '.join(steering)} are steering runs and {', '.join(sorted(straight))} straight "
                         f"({' or '.join(LONGITUDINAL_MANEUVERS)}); expected one kind per fit (identify them apart, "
                         f"or name the parameters with --params)")
    names = {maneuvers[k] for k in straight}
    return ((BRAKE_PARAMETERS if "straight-braking" in names else ())
            + (("rolling_resistance",) if "coast-down" in names else ()))


def default_parameters(run_dirs: Sequence[str | Path], car: sim.VehicleParams | None = None,
                       dbc: str | Path | None = None, car_source: str | None = None) -> tuple[str, ...]:
    """parameters_for the runs' maneuvers (read from their run.json)."""
    sources = [load_source(d, car, dbc, car_source) for d in run_dirs]
    return parameters_for({s.label: s.maneuver.name if s.maneuver is not None else None for s in sources})


def group_of(parameters: Sequence[str]) -> str:
    """The one group (lateral or longitudinal) of the parameters; a mix is an InputError (fit them apart)."""
    groups = {PARAMETERS[p].group for p in parameters}
    if len(groups) != 1:
        by = {g: [p for p in parameters if PARAMETERS[p].group == g] for g in sorted(groups)}
        raise InputError(f"parameters {', '.join(by['lateral'])} (lateral: IMU channels of steering runs) and "
                         f"{', '.join(by['longitudinal'])} (longitudinal: wheel speeds of straight runs); expected "
                         f"one group per fit (identify them in two fits)")
    return groups.pop()


@dataclass(frozen=True)
class Estimate:
    """One fitted parameter with its 95 % confidence interval. The standard uncertainties (log_std*) are of
    ln(value) for a parameter on the log scale, of the value itself (in its unit) on the linear scale."""

    name: str
    unit: str
    nominal: float
    value: float
    ci95: tuple[float, float]
    log_std: float  # combined standard uncertainty of ln(value) (of value, scale "linear")
    log_std_hac: float = math.nan  # its statistical part (Newey-West sandwich)
    log_std_jackknife: float = math.nan  # its channel-consistency part (delete-one-channel jackknife)
    dof: float = math.inf  # Welch-Satterthwaite effective degrees of freedom
    coverage_factor: float = 1.96  # Student t 97.5 % quantile at dof: ci95 = value * exp(+/- factor * log_std)
    log_std_runs: float = 0.0  # its run-to-run part (delete-one-run jackknife, 2+ runs)
    scale: str = "log"

    @property
    def factor(self) -> float:
        return self.value / self.nominal if self.nominal else math.nan

    def half_widths_off(self, truth: float) -> float:
        """How far the estimate is from `truth` in half-widths of its interval (<= 1: the interval covers it)."""
        if self.scale == "linear":
            return abs(self.value - truth) / (self.ci95[1] - self.value)
        return abs(math.log(self.value / truth)) / math.log(self.ci95[1] / self.value)

    def change(self) -> str:
        """The fitted value against the nominal: a factor (log scale) or a difference (linear)."""
        if self.scale == "linear":
            return f"{self.value - self.nominal:+.4g} {self.unit}"
        return f"x{self.factor:.4f}"


@dataclass(frozen=True)
class IdentifyResult:
    """The fit, its uncertainty and the scores before and after."""

    estimates: Mapping[str, Estimate]
    offset_s: float
    offset_ci95_s: tuple[float, float]
    params: sim.VehicleParams  # the car with the fitted values
    nominal: sim.VehicleParams
    cost_before: float
    cost_after: float
    n_residuals: int
    hac_window_s: float  # the Newey-West window the intervals allow for
    success: bool
    message: str
    n_evaluations: int
    before: list[RunAnalysis]
    after: list[RunAnalysis]
    method: str = ""  # how the intervals were computed
    correlations: Mapping[str, Mapping[str, float]] = dataclasses.field(default_factory=dict)  # of ln(estimates)
    unidentifiable: list[str] = dataclasses.field(default_factory=list)
    nuisance: Mapping[str, Mapping[str, float]] = dataclasses.field(default_factory=dict)  # run -> fitted nuisance
    model_structure: ModelStructure | None = None  # is the structure adequate for the data (validation.structure)
    group: str = "lateral"  # which parameters' group was fitted (Parameter.group)
    channels: tuple[str, ...] = FIT_CHANNELS  # the channels fitted
    offset_fixed: bool = False  # the time offset held (longitudinal fits), not fitted

    def score_table(self) -> list[dict]:
        """Per run and channel: overall ISO rating before and after."""
        rows = []
        for b, a in zip(self.before, self.after):
            for name in b.scores:
                rows.append({"run": b.source.label, "channel": name, "R_before": b.scores[name].iso.overall,
                             "R_after": a.scores[name].iso.overall, "grade_before": b.scores[name].iso.grade,
                             "grade_after": a.scores[name].iso.grade,
                             "rmse_before": b.scores[name].rmse, "rmse_after": a.scores[name].rmse})
        return rows

    def summary_lines(self) -> list[str]:
        """What `rig identify` prints: the fit, the estimates with their intervals, the offset, the method, the
        correlations and what cannot be separated, the model-structure verdict and its evidence, the scores."""
        lines = [f"fit: {self.message} ({self.n_evaluations} model runs, {self.n_residuals} residuals); "
                 f"cost {self.cost_before:.4g} -> {self.cost_after:.4g}"]
        for e in self.estimates.values():
            lines.append(f"  {e.name:<15} {e.nominal:10.5g} -> {e.value:10.5g} {e.unit:<10} ({e.change()}), "
                         f"95 % CI {e.ci95[0]:.5g} .. {e.ci95[1]:.5g}")
        if self.offset_fixed:
            lines.append(f"  time offset      {self.offset_s * 1e3:.3f} ms (held: the wheel-speed sensor's latency)")
        else:
            lines.append(f"  time offset      {self.offset_s * 1e3:.3f} ms (95 % CI {self.offset_ci95_s[0] * 1e3:.3f} "
                         f".. {self.offset_ci95_s[1] * 1e3:.3f} ms)")
        lines.append(f"  intervals: {self.method}")
        names = list(self.estimates)
        if len(names) > 1:
            lines.append("  correlations of the estimates: " + ", ".join(
                f"{a}/{b} {self.correlations[a][b]:+.2f}" for i, a in enumerate(names) for b in names[i + 1:]))
        lines += [f"  NOT SEPARABLE: {line}" for line in self.unidentifiable]
        if self.model_structure is not None:
            lines += self.model_structure.lines()
        lines += [f"  {row['run']}: {row['channel']:<22} R {row['R_before']:.3f} ({row['grade_before']}) -> "
                  f"{row['R_after']:.3f} ({row['grade_after']})" for row in self.score_table()]
        return lines

    def as_dict(self) -> dict:
        return {
            "parameters": {k: dataclasses.asdict(e) | {"factor": e.factor} for k, e in self.estimates.items()},
            "offset_s": self.offset_s, "offset_ci95_s": list(self.offset_ci95_s),
            "cost_before": self.cost_before, "cost_after": self.cost_after, "n_residuals": self.n_residuals,
            "hac_window_s": self.hac_window_s, "interval_method": self.method,
            "group": self.group, "channels": list(self.channels), "offset_fixed": self.offset_fixed,
            "correlations": self.correlations, "unidentifiable": self.unidentifiable, "nuisance": self.nuisance,
            "car": {"nominal": self.nominal.name, "identified": self.params.name},
            "success": self.success, "message": self.message,
            "n_evaluations": self.n_evaluations, "scores": self.score_table(),
            "passed_before": all(b.passed for b in self.before), "passed_after": all(a.passed for a in self.after),
            "model_structure": self.model_structure.as_dict() if self.model_structure is not None else None,
            "provenance": provenance().as_dict(),
        }


def with_values(params: sim.VehicleParams, values: Mapping[str, float]) -> sim.VehicleParams:
    """The car with the named parameters set."""
    for name, v in values.items():
        params = PARAMETERS[name].set(params, float(v))
    return params


class _Problem:
    """Residuals of all runs as a function of x = (fitted variables..., offset in ms, per run: log entry-speed
    factor, roll-rate bias correction in mrad/s), with a Jacobian that re-simulates only what a column moves.
    `free` marks what the optimiser moves: the offset is held at offset_s when that is given (longitudinal
    fits), the roll-rate bias corrections when no roll channel is fitted."""

    def __init__(self, analyses: Sequence[RunAnalysis], nominal: sim.VehicleParams, names: Sequence[str],
                 channels: Sequence[str], rate_hz: float, nuisance: bool = True, offset_s: float | None = None):
        self.analyses = analyses
        self.nominal = nominal
        self.names = tuple(names)
        self.specs = [PARAMETERS[n] for n in self.names]
        self.nuisance = nuisance
        self.rate_hz = rate_hz
        self.n_params = len(self.names)
        self.n_runs = len(analyses)
        self.base = np.array([PARAMETERS[n].get(nominal) for n in names])
        self.fit_gain = "brake_gain" in self.names
        self.fit_delay = "brake_delay" in self.names
        self.targets = []
        for a in analyses:
            per_run = []
            for ch in channels:
                c = a.measured[ch]
                step = max(1, int(round(c.rate_hz / rate_hz)))
                t, y = c.t_s[::step], c.values[::step]
                per_run.append((ch, t, y, max(float(np.std(y)), 1e-12), t - a.measured.t_start_s))
            self.targets.append(per_run)
        self.evaluations = 0
        self.size = self.n_params + 1 + (2 * self.n_runs if nuisance else 0)
        self.free = np.ones(self.size, bool)
        self.x_fixed = np.zeros(self.size)
        if offset_s is not None:
            self.free[self.n_params] = False
            self.x_fixed[self.n_params] = offset_s * 1e3
        if nuisance and not {"roll_rad", "roll_rate_radps"} & set(channels):
            self.free[self.n_params + 1 + self.n_runs:] = False

    def value(self, j: int, xj: float) -> float:
        """Parameter j's value at fitted variable xj."""
        spec = self.specs[j]
        return float(self.base[j] + xj * spec.step) if spec.scale == "linear" else float(self.base[j] * math.exp(xj))

    def variable(self, j: int, value: float) -> float:
        spec = self.specs[j]
        return (value - self.base[j]) / spec.step if spec.scale == "linear" else math.log(value / self.base[j])

    def params(self, x: np.ndarray) -> sim.VehicleParams:
        return with_values(self.nominal, {n: self.value(j, x[j]) for j, n in enumerate(self.names)})

    def full(self, x_free: np.ndarray) -> np.ndarray:
        x = self.x_fixed.copy()
        x[self.free] = x_free
        return x

    def _speed_log(self, x, i):
        return x[self.n_params + 1 + i] if self.nuisance else 0.0

    def _bias(self, x, i):
        return x[self.n_params + 1 + self.n_runs + i] * 1e-3 if self.nuisance else 0.0

    def _simulate(self, i: int, p: sim.VehicleParams, speed_log: float):
        self.evaluations += 1
        a = self.analyses[i]
        measured = a.measured
        inputs = measured.inputs
        if speed_log:
            inputs = replace(inputs, speed0_mps=inputs.speed0_mps * math.exp(speed_log))
        if self.fit_gain or self.fit_delay:
            p, inputs = brake_inputs(p, inputs, measured.t_start_s, measured.t_end_s, self.fit_gain, self.fit_delay)
        if inputs is not measured.inputs:
            measured = replace(measured, inputs=inputs)
        try:
            return resimulate(a.source.car, measured, params=p)
        except ValueError:
            return None

    def _run_residuals(self, i: int, s, offset_s: float, bias: float) -> np.ndarray:
        out = []
        for ch, t, y, scale, age in self.targets[i]:
            pred = s.sample(ch, t, offset_s) if s is not None else np.full_like(y, np.nan)
            target = y - bias * age if ch == "roll_rad" else (y - bias if ch == "roll_rate_radps" else y)
            r = (pred - target) / scale
            out.append(np.where(np.isfinite(r), r, 1e3))
        return np.concatenate(out)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        p = self.params(x)
        sims = [self._simulate(i, p, self._speed_log(x, i)) for i in range(self.n_runs)]
        return np.concatenate([self._run_residuals(i, s, x[self.n_params] * 1e-3, self._bias(x, i))
                               for i, s in enumerate(sims)])

    def residuals_free(self, x_free: np.ndarray) -> np.ndarray:
        return self.residuals(self.full(x_free))

    def jacobian_free(self, x_free: np.ndarray) -> np.ndarray:
        return self.jacobian(self.full(x_free))[:, self.free]

    def jacobian(self, x: np.ndarray, h: float = 1e-4) -> np.ndarray:
        """Forward differences; the offset and bias columns reuse the base simulations."""
        p = self.params(x)
        offset = x[self.n_params] * 1e-3
        sims = [self._simulate(i, p, self._speed_log(x, i)) for i in range(self.n_runs)]
        base = [self._run_residuals(i, s, offset, self._bias(x, i)) for i, s in enumerate(sims)]
        rows = np.cumsum([0] + [b.size for b in base])
        jac = np.zeros((rows[-1], self.size))
        for j in range(self.n_params):
            xj = x.copy()
            hj = h if self.specs[j].scale == "log" else 1e-2  # 1 % of the linear variable's step
            xj[j] += hj
            pj = self.params(xj)
            for i in range(self.n_runs):
                s = self._simulate(i, pj, self._speed_log(x, i))
                jac[rows[i]:rows[i + 1], j] = (self._run_residuals(i, s, offset, self._bias(x, i)) - base[i]) / hj
        h_ms = 0.01
        for i, s in enumerate(sims):
            shifted = self._run_residuals(i, s, offset + h_ms * 1e-3, self._bias(x, i))
            jac[rows[i]:rows[i + 1], self.n_params] = (shifted - base[i]) / h_ms
        if self.nuisance:
            for i in range(self.n_runs):
                s = self._simulate(i, p, self._speed_log(x, i) + h)
                jac[rows[i]:rows[i + 1], self.n_params + 1 + i] = (
                    self._run_residuals(i, s, offset, self._bias(x, i)) - base[i]) / h
                h_b = 0.01  # mrad/s
                moved = self._run_residuals(i, sims[i], offset, self._bias(x, i) + h_b * 1e-3)
                jac[rows[i]:rows[i + 1], self.n_params + 1 + self.n_runs + i] = (moved - base[i]) / h_b
        return jac

    def segment_lengths(self) -> list[int]:
        return [t.size for targets in self.targets for _, t, _, _, _ in targets]

    def segment_channels(self) -> list[str]:
        return [ch for targets in self.targets for ch, *_ in targets]

    def run_of_segments(self) -> list[int]:
        return [i for i, targets in enumerate(self.targets) for _ in targets]


def _segments(lengths: Sequence[int]) -> list[slice]:
    edges = np.concatenate([[0], np.cumsum(lengths)])
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def newey_west(jac: np.ndarray, r: np.ndarray, lengths: Sequence[int], lags: int,
               groups: Sequence[int] | None = None) -> np.ndarray:
    """HAC covariance of least-squares estimates, Bartlett kernel with `lags`, cov = B M B, B = (J^T J)^-1.

    Segments of one group (the channels of one run) that have the same length are one multivariate
    series: their score terms J_t r_t are summed per instant, so correlation between channels at the same
    time (one input drives them all) counts; groups are independent of each other."""
    bread = np.linalg.pinv(jac.T @ jac)
    g = jac * r[:, None]
    meat = np.zeros((jac.shape[1], jac.shape[1]))
    segs = _segments(lengths)
    groups = list(range(len(segs))) if groups is None else list(groups)
    series: dict[tuple[int, int], np.ndarray] = {}
    for seg, grp in zip(segs, groups):
        key = (grp, seg.stop - seg.start)
        series[key] = series[key] + g[seg] if key in series else g[seg].copy()
    for gs in series.values():
        meat += gs.T @ gs
        for lag in range(1, min(lags, gs.shape[0] - 1) + 1):
            w = 1.0 - lag / (lags + 1.0)
            cross = gs[lag:].T @ gs[:-lag]
            meat += w * (cross + cross.T)
    return bread @ meat @ bread


def jackknife_shifts(jac: np.ndarray, r: np.ndarray, labels: Sequence, lengths: Sequence[int]) -> np.ndarray:
    """Linearised delete-one-group jackknife: for each label (a channel or a run), the one Gauss-Newton step
    the estimate would take without that group's residuals, (J_-g^T J_-g)^+ J_g^T r_g; shape (groups, p)."""
    rows = np.concatenate([[0], np.cumsum(lengths)])
    keys = list(dict.fromkeys(labels))
    full = jac.T @ jac
    out = []
    for key in keys:
        sel = np.zeros(jac.shape[0], bool)
        for k, lab in enumerate(labels):
            if lab == key:
                sel[rows[k]:rows[k + 1]] = True
        jg, rg = jac[sel], r[sel]
        out.append(np.linalg.pinv(full - jg.T @ jg) @ (jg.T @ rg))
    return np.array(out)


def jackknife_cov(shifts: np.ndarray) -> np.ndarray:
    """(G - 1) / G times the sum of outer products of the centred shifts (the jackknife covariance)."""
    g = shifts.shape[0]
    d = shifts - shifts.mean(0)
    return (g - 1) / g * d.T @ d


def correlations(cov: np.ndarray) -> np.ndarray:
    std = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    return np.clip(cov / np.outer(std, std), -1.0, 1.0)


def unidentifiable(names: Sequence[str], corr: np.ndarray, pair_limit: float = 0.95,
                   eigen_limit: float = 0.01) -> list[str]:
    """Sentences naming the pairs and combinations of parameters the data cannot separate.

    A pair with |r| above pair_limit, and every eigenvector of the correlation matrix whose eigenvalue is
    below eigen_limit (the data fix only the orthogonal combinations; along it the estimates trade off)."""
    out = []
    n = len(names)
    for i in range(n):
        for j in range(i + 1, n):
            if abs(corr[i, j]) > pair_limit:
                out.append(f"{names[i]} and {names[j]} correlated r = {corr[i, j]:+.3f}: the data determine "
                           f"{'their ratio' if corr[i, j] > 0 else 'their product'} better than either")
    if n > 1:
        values, vectors = np.linalg.eigh(corr)
        for value, vec in zip(values, vectors.T):
            if value < eigen_limit:
                terms = " ".join(f"{c:+.2f} ln({names[k]})" for k, c in enumerate(vec) if abs(c) > 0.2)
                out.append(f"combination {terms} is nearly undetermined (eigenvalue {value:.2g} of the correlation matrix)")
    return out


METHOD = ("combined standard uncertainty of ln(parameter): (1) statistical, the sandwich covariance of the "
          "least-squares fit with a Newey-West (Bartlett) long-run variance over {window:g} s within each run (the "
          "key channels' score terms summed per instant, runs independent), (2) consistency, a linearised "
          "delete-one-channel jackknife (how far the estimate moves without each fitted channel: measurement-chain "
          "errors the channels disagree on), (3) with 2+ runs, a linearised delete-one-run jackknife (what the "
          "runs disagree on: maneuver-specific errors); per-run nuisance parameters (entry speed, roll-rate bias) fitted "
          "alongside; 95 % intervals with the Student t factor at the Welch-Satterthwaite degrees of freedom; "
          "coverage measured by tests/validation/test_identify_coverage.py, test_identify_inertia_coverage.py and "
          "test_identify_brakes_coverage.py")


LONGITUDINAL_METHOD = ("; longitudinal parameters (Parameter.group): the four wheel speeds fitted, the time offset "
                       "held at the wheel-speed sensor's latency {latency:g} ms (the brake delay is measured from the "
                       "command to the wheel speeds' response less that latency); the brake delay's interval is "
                       "value +/- k u (linear scale)")


def identify(run_dirs: Sequence[str | Path], parameters: Sequence[str] = DEFAULT_PARAMETERS,
             config: ValidationConfig | None = None, car: sim.VehicleParams | None = None,
             dbc: str | Path | None = None, channels: Sequence[str] | None = None, rate_hz: float = 200.0,
             bounds_factor: float = 3.0, hac_window_s: float = 0.5, nuisance: bool = True,
             car_source: str | None = None, log_window_s: tuple[float, float] | None = None,
             assess_structure: bool = True) -> IdentifyResult:
    """Fit `parameters` (of one group, Parameter.group) to the runs (all on one car), starting from the car's
    own values; `channels` default to the group's (GROUP_CHANNELS); `log_window_s` (T0, T1), seconds from each
    log's first frame, sets the window by hand (validation.window); `assess_structure` False leaves out the
    model-structure check (its noise floor costs 8 model runs a run)."""
    unknown = [p for p in parameters if p not in PARAMETERS]
    if unknown or not parameters:
        raise ValueError(f"unknown parameter {unknown[0] if unknown else '(none)'}; expected some of {', '.join(PARAMETERS)}")
    group = group_of(parameters)
    channels = tuple(channels) if channels is not None else GROUP_CHANNELS[group]
    config = config or load_config()
    before = [analyse(load_source(d, car, dbc, car_source), config, log_window_s=log_window_s) for d in run_dirs]
    nominal = before[0].source.car
    others = [b.source.label for b in before if sim.params_to_dict(b.source.car) != sim.params_to_dict(nominal)]
    if others:
        raise RunError(f"runs {others} name a different car than {before[0].source.label}; expected runs of one car "
                       f"(identify one car at a time)")
    offset_fixed = group == "longitudinal"
    problem = _Problem(before, nominal, parameters, channels, rate_hz, nuisance,
                       offset_s=WHEEL_LATENCY_S if offset_fixed else None)
    n_p = len(parameters)
    lim = math.log(bounds_factor)
    lower = np.r_[np.full(n_p, -lim), -100.0, np.full(problem.size - n_p - 1, -np.inf)]
    upper = np.r_[np.full(n_p, lim), 100.0, np.full(problem.size - n_p - 1, np.inf)]
    for j, spec in enumerate(problem.specs):
        if spec.scale == "linear":
            lower[j] = problem.variable(j, spec.limits[0])
            upper[j] = problem.variable(j, min(spec.limits[1], problem.base[j] + 100.0 * spec.step))
    if nuisance:  # entry speed within +/- 20 %
        lower[n_p + 1:n_p + 1 + problem.n_runs] = math.log(0.8)
        upper[n_p + 1:n_p + 1 + problem.n_runs] = math.log(1.2)
    free = problem.free
    start = np.clip(problem.x_fixed, lower, upper)
    for j, spec in enumerate(problem.specs):  # a scanned parameter starts at its grid's best value
        if spec.start_grid:
            trials = [np.where(np.arange(problem.size) == j, problem.variable(j, v), start) for v in spec.start_grid]
            costs = [float(np.sum(problem.residuals(np.clip(t, lower, upper)) ** 2)) for t in trials]
            start = np.clip(trials[int(np.argmin(costs))], lower, upper)
    x0 = start[free]
    r0 = problem.residuals_free(x0)
    fit = optimize.least_squares(problem.residuals_free, x0, jac=problem.jacobian_free,
                                 bounds=(lower[free], upper[free]), x_scale="jac",
                                 xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=100)
    x = problem.full(fit.x)
    m = fit.fun.size
    lags = max(1, int(round(hac_window_s * rate_hz)))
    lengths = problem.segment_lengths()
    runs_of = problem.run_of_segments()
    channels_of = problem.segment_channels()
    n_runs = len(set(runs_of))

    def embed(c: np.ndarray) -> np.ndarray:  # a covariance of the free variables, zero rows for the held ones
        out = np.zeros((problem.size, problem.size))
        out[np.ix_(free, free)] = c
        return out
    cov_hac = embed(newey_west(fit.jac, fit.fun, lengths, lags, runs_of))
    cov_jack = embed(jackknife_cov(jackknife_shifts(fit.jac, fit.fun, channels_of, lengths)))
    cov_runs = np.zeros((problem.size, problem.size))
    if n_runs > 1:  # the run-to-run part of the parameters and the offset (the nuisance is per run)
        cov_runs[:n_p + 1, :n_p + 1] = embed(jackknife_cov(jackknife_shifts(fit.jac, fit.fun, runs_of,
                                                                             lengths)))[:n_p + 1, :n_p + 1]
    cov = cov_hac + cov_jack + cov_runs
    u_hac = np.sqrt(np.maximum(np.diag(cov_hac), 0.0))
    u_jack = np.sqrt(np.maximum(np.diag(cov_jack), 0.0))
    u_runs = np.sqrt(np.maximum(np.diag(cov_runs), 0.0))
    std = np.sqrt(u_hac ** 2 + u_jack ** 2 + u_runs ** 2)
    # Welch-Satterthwaite: the HAC part has ~3 T / M degrees of freedom (Bartlett), each jackknife G - 1
    nu_hac = 3.0 * sum(lengths) / len(channels) / max(lags, 1)
    nu_jack = max(len(set(channels_of)) - 1, 1)
    nu_runs = max(n_runs - 1, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = std ** 4 / (u_hac ** 4 / nu_hac + u_jack ** 4 / nu_jack + u_runs ** 4 / nu_runs)
    nu = np.where(np.isfinite(nu), np.maximum(nu, 1.0), nu_hac)
    k95 = stats.t.ppf(0.975, nu)
    estimates = {}
    for i, (name, spec) in enumerate(zip(parameters, problem.specs)):
        value = problem.value(i, x[i])
        ci = (problem.value(i, x[i] - k95[i] * std[i]), problem.value(i, x[i] + k95[i] * std[i]))
        unit_std = spec.step if spec.scale == "linear" else 1.0  # linear: the std in the parameter's unit
        estimates[name] = Estimate(name, spec.unit, float(problem.base[i]), value, ci, float(std[i] * unit_std),
                                   float(u_hac[i] * unit_std), float(u_jack[i] * unit_std), float(nu[i]),
                                   float(k95[i]), float(u_runs[i] * unit_std), spec.scale)
    corr = correlations(cov[:n_p, :n_p])
    fitted = replace(problem.params(x), name=identified_name(nominal.name),
                     description=(f"{nominal.name} identified from {', '.join(b.source.label for b in before)}: "
                                  + ", ".join(f"{k} {e.change()}" for k, e in estimates.items())))
    after = [analyse(b.source, config, params=fitted, decoded=b.decoded, measured=b.measured, window=b.window)
             for b in before]
    offset = x[n_p] * 1e-3
    half = k95[n_p] * std[n_p] * 1e-3
    offset_check = None if offset_fixed else OffsetCheck(  # a held offset is no evidence
        float(offset), (float(offset - half), float(offset + half)),
        float(offset / (std[n_p] * 1e-3)) if std[n_p] > 0 else math.inf, (0.0, EXPECTED_LATENCY_S),
        bool(offset - half > EXPECTED_LATENCY_S or offset + half < 0.0))
    disagreement = {name: float(u_jack[i] / u_hac[i]) if u_hac[i] > 0 else math.inf for i, name in enumerate(parameters)}
    agreement = ChannelAgreement(disagreement, max(disagreement, key=disagreement.get), False)
    structure = (model_structure(problem, x, fit.fun, config, fitted, float(fit.cost), offset_check, agreement)
                 if assess_structure else None)
    return IdentifyResult(estimates, float(offset), (float(offset - half), float(offset + half)), fitted, nominal,
                          float(0.5 * r0 @ r0), float(fit.cost), m, lags / rate_hz, bool(fit.success), str(fit.message),
                          problem.evaluations, before, after, METHOD.format(window=lags / rate_hz) + (
                              LONGITUDINAL_METHOD.format(latency=WHEEL_LATENCY_S * 1e3) if offset_fixed else ""),
                          {a: {b: float(corr[i, j]) for j, b in enumerate(parameters)} for i, a in enumerate(parameters)},
                          unidentifiable(parameters, corr),
                          {b.source.label: {"entry_speed_factor": float(math.exp(x[n_p + 1 + i])),
                                            "roll_rate_bias_radps": float(x[n_p + 1 + problem.n_runs + i] * 1e-3)}
                           for i, b in enumerate(before)} if nuisance else {}, structure, group, channels,
                          offset_fixed)


def model_structure(problem: _Problem, x: np.ndarray, residuals: np.ndarray, config: ValidationConfig,
                    fitted: sim.VehicleParams, cost: float, offset: OffsetCheck | None, channels: ChannelAgreement,
                    seed: int = 0) -> ModelStructure:
    """The fit's residuals per run and channel against the noise floor the sensors alone give on the fitted
    model's own output (validation.structure), with the offset's and the channels' evidence."""
    limit = LIMITS.channel_disagreement
    channels = dataclasses.replace(channels, excess=bool(limit is not None and channels.ratios[channels.worst] > limit))
    rng = np.random.default_rng(seed)
    step = max(1, int(round(problem.rate_hz / WHITENESS_HZ)))
    segments = _segments(problem.segment_lengths())
    real: dict[str, list[np.ndarray]] = {}
    floors: dict[str, list[list[np.ndarray]]] = {}
    cost_floor, k = 0.0, 0
    for i, a in enumerate(problem.analyses):
        s = problem._simulate(i, fitted, problem._speed_log(x, i))
        targets = [Target(ch, t, y, scale, age) for ch, t, y, scale, age in problem.targets[i]]
        for j, tg in enumerate(targets):
            real.setdefault(tg.channel, []).append(residuals[segments[k + j]])
        k += len(targets)
        run_floors, floor_cost = run_floor(a, s, targets, config, rng)
        cost_floor += floor_cost
        for ch, draws in run_floors.items():
            floors.setdefault(ch, []).append(draws)
    label = ", ".join(a.source.label for a in problem.analyses)
    whiteness = [whiteness_of(label, ch, real[ch], floors[ch], step) for ch in real]
    return assess(whiteness, cost, cost_floor, offset, channels)


def identified_name(name: str) -> str:
    """The identified car's own name: <nominal>_identified (once, however often it is re-identified)."""
    return name if name.endswith("_identified") else f"{name}_identified"
