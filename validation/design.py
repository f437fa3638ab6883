"""Experiment design: which test sets determine which parameters, from the Fisher information at the nominal car.

    table = design_table(sim.load_preset("scale10"))
    print(table.markdown())                    # python -m validation.design [CAR]

Each test is one run of a sim.catalog maneuver on the nominal car (steering open loop, no brakes, except
straight-line braking with its brake program). The information is the fit's own (validation.identify):
the model re-simulated from the run's steering and brake commands (validation.resim, the brake delay and
gain through validation.identify_brakes), the channels of a parameter's group sampled at FIT_RATE_HZ, each
sample's error the sensor model's white noise (firmware_proto.sensors.SensorConfig defaults: gyro
1.1 mrad/s, accelerometer 0.015 m/s^2, wheel speeds 0.2 rad/s). F = J^T W J over the runs of a set, J the
sensitivities of the channels to the fitted variables (ln of the value, or the value for a linear-scale
parameter) and to the fit's nuisance: each run's entry speed and roll-rate bias and, for the lateral group,
the time offset (the longitudinal group holds it, as the fit does). The standard errors are the square roots
of diag(F^-1), with every group's parameters unknown at once: the Cramer-Rao bound, the best any unbiased
fit of white-noise data can do (the fit's intervals are wider: they also count correlated noise and the
channels' and runs' disagreement). A parameter is determined where its standard error is under
DETERMINED_BELOW: 10 % (log scale), 1 ms for the delay, 0.002 for the rolling resistance.
"""
from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

import sim
from firmware_proto.sensors import SensorConfig
from sim import catalog

from .identify import GROUP_CHANNELS, PARAMETERS, with_values
from .identify_brakes import brake_inputs
from .inputs import Inputs
from .resim import resimulate_inputs

FIT_RATE_HZ = 200.0  # validation.identify's default grid
LATERAL = ("roll_stiffness", "roll_damping", "c_alpha_front", "c_alpha_rear", "cg_height", "cg_to_front_axle",
           "yaw_inertia")
LONGITUDINAL = ("brake_delay", "brake_gain", "rolling_resistance")
DETERMINED_BELOW = {"brake_delay": 1e-3, "rolling_resistance": 0.002}  # else 0.1 of ln (10 %)
RELATIVE_BELOW = 0.1
# the fitted channels' noise: the sensor model's defaults (roll_rad is the integral of roll_rate: no new information)
_S = SensorConfig()
NOISE = {"roll_rate_radps": _S.gyro.noise_std, "yaw_rate_radps": _S.gyro.noise_std, "ay_mps2": _S.accel.noise_std,
         **{f"wheel_speed_{w}_radps": _S.wheel_speed.noise_std for w in sim.WHEELS}}
CHANNELS = {"lateral": tuple(c for c in GROUP_CHANNELS["lateral"] if c in NOISE),
            "longitudinal": GROUP_CHANNELS["longitudinal"]}


@dataclass(frozen=True)
class Test:
    """One run of a design: the maneuver and its brake program (None: no brakes)."""

    label: str
    maneuver: sim.Maneuver
    brake_duty: Callable[[np.ndarray], np.ndarray] | None = None


def _speed(car: sim.VehicleParams, kmh_full_scale: float) -> float:
    return kmh_full_scale / 3.6 * math.sqrt(car.scale.length_ratio)


# the catalog's tests at Froude-scaled speeds: fishhook and J-turn at 50 km/h (full scale), the steady circle
# (the standard's 100 m radius) at 40 km/h, step steer and sine with dwell at 80 km/h, straight-line braking and
# coast-down at 50 km/h; `a03` is the car's delta_0.3g (sim.catalog.delta_03g)
TESTS: dict[str, Callable[[sim.VehicleParams, Callable[[], float]], Test]] = {
    "fishhook": lambda car, a03: Test("fishhook", catalog.fishhook(car, _speed(car, 50), handwheel_03g_rad=a03())),
    "jturn": lambda car, a03: Test("J-turn", catalog.jturn(car, _speed(car, 50), handwheel_03g_rad=a03())),
    "steady-circle": lambda car, a03: Test("steady circle", catalog.steady_circle(car, _speed(car, 40))),
    "step-steer": lambda car, a03: Test("step steer", catalog.step_steer(car, _speed(car, 80))),
    "sine-with-dwell": lambda car, a03: Test("sine with dwell", catalog.sine_with_dwell(
        car, _speed(car, 80), handwheel_03g_rad=a03())),
    "straight-braking": lambda car, a03: Test("straight-line braking", catalog.straight_braking(car, _speed(car, 50)),
                                              lambda t: catalog.straight_braking_duty(car, t)),
    "coast-down": lambda car, a03: Test("coast-down", catalog.coast_down(car, _speed(car, 50))),
}


# cumulative test sets, as a rig campaign grows
TEST_SETS = (("fishhook + J-turn", ("fishhook", "jturn")), ("+ steady circle", ("steady-circle",)),
             ("+ step steer", ("step-steer",)), ("+ sine with dwell", ("sine-with-dwell",)),
             ("+ straight-line braking", ("straight-braking",)), ("+ coast-down", ("coast-down",)))
BRAKE_PERIOD_S = 0.01  # the commands as the rig logs them (BRAKE_CMD, 100 Hz)


def run_inputs(car: sim.VehicleParams, test: Test) -> tuple[Inputs, float, float]:
    """What the run's log would give the fit: the nominal car's steering and brake commands, t0..t1."""
    man = test.maneuver
    t_brake = np.arange(0.0, man.duration_s + 1e-12, BRAKE_PERIOD_S)
    duty = test.brake_duty(t_brake) if test.brake_duty is not None else np.zeros((t_brake.size, 4))
    dt = car.integration.max_step_s
    grid = np.arange(int(round(man.duration_s / dt)) + 1) * dt
    held = duty[np.clip(np.floor(grid / BRAKE_PERIOD_S + 1e-9).astype(int), 0, t_brake.size - 1)]
    res = sim.simulate(car, man, dt_s=dt, stop_at_two_wheel_lift=False,
                       brake_command_Nm=car.brake.duty_to_torque_Nm(held))
    inputs = Inputs(res.t_s, res["steer_rad"], t_brake, duty, car.brake.duty_to_torque_Nm(duty), man.speed_mps)
    return inputs, float(res.t_s[0]), float(res.t_s[-1])


def _series(params: sim.VehicleParams, inputs: Inputs, t0: float, t1: float, names: Sequence[str],
            channels: Sequence[str], t_s: np.ndarray, offset_s: float = 0.0) -> np.ndarray:
    """The channels' samples (stacked) of the fit's model for trial car `params`."""
    model, inputs = brake_inputs(params, inputs, t0, t1, "brake_gain" in names, "brake_delay" in names)
    s = resimulate_inputs(model, inputs, t0, t1)
    return np.concatenate([s.sample(ch, t_s, offset_s) / NOISE[ch] for ch in channels])


def run_jacobian(car: sim.VehicleParams, inputs: Inputs, t0: float, t1: float, group: str,
                 names: Sequence[str]) -> np.ndarray:
    """Noise-weighted sensitivities of one run's channels: columns the parameters' variables, then the offset
    (lateral), the entry speed (log) and the roll-rate bias (lateral)."""
    channels = CHANNELS[group]
    t_s = np.arange(t0, t1, 1.0 / FIT_RATE_HZ)
    base = _series(car, inputs, t0, t1, names, channels, t_s)
    cols = []
    for n in names:
        spec = PARAMETERS[n]
        v = spec.get(car)
        h = 1e-2 * spec.step if spec.scale == "linear" else 1e-4
        trial = with_values(car, {n: v + h if spec.scale == "linear" else v * math.exp(h)})
        cols.append((_series(trial, inputs, t0, t1, names, channels, t_s) - base) / (h / spec.step
                                                                                  if spec.scale == "linear" else h))
    if group == "lateral":
        h_s = 1e-5
        cols.append((_series(car, inputs, t0, t1, names, channels, t_s, h_s) - base) / h_s)
    h = 1e-4
    faster = replace(inputs, speed0_mps=inputs.speed0_mps * math.exp(h))
    cols.append((_series(car, faster, t0, t1, names, channels, t_s) - base) / h)
    if group == "lateral":  # a roll-rate bias b moves the roll-rate target by b (1 rad/s column)
        cols.append(np.concatenate([np.full(t_s.size, 1.0 / NOISE[ch] if ch == "roll_rate_radps" else 0.0)
                                    for ch in channels]))
    return np.column_stack(cols)


@dataclass(frozen=True)
class Cell:
    """One parameter in one test set: its Cramer-Rao standard error and whether that determines it."""

    std: float  # of ln(value) (log scale) or of the value in its unit (linear)
    determined: bool

    def text(self, scale: str, below: float) -> str:
        """'**yes** (SE)' or 'no (SE)'; an error over 10 times the bar (100 % on the log scale) as '> that'."""
        worst = 1.0 if scale == "log" else 10.0 * below
        if not math.isfinite(self.std) or self.std > worst:
            return f"no (> {worst:.0%})" if scale == "log" else f"no (> {worst:g})"
        shown = f"{self.std:.2%}" if scale == "log" else f"{self.std:.3g}"
        return f"{'**yes**' if self.determined else 'no'} ({shown})"


@dataclass(frozen=True)
class DesignTable:
    car: str
    parameters: tuple[str, ...]
    rows: tuple[tuple[str, Mapping[str, Cell]], ...]

    def markdown(self) -> str:
        units = {n: ("rel. SE" if PARAMETERS[n].scale == "log" else f"SE, {PARAMETERS[n].unit}")
                 for n in self.parameters}
        head = "| test set | " + " | ".join(f"{n} ({units[n]})" for n in self.parameters) + " |"
        lines = [head, "|" + " --- |" * (len(self.parameters) + 1)]
        for label, cells in self.rows:
            lines.append(f"| {label} | " + " | ".join(
                cells[n].text(PARAMETERS[n].scale, DETERMINED_BELOW.get(n, RELATIVE_BELOW)) for n in self.parameters)
                + " |")
        return "\n".join(lines)


def _determined(name: str, std: float) -> bool:
    return std < DETERMINED_BELOW.get(name, RELATIVE_BELOW)


def standard_errors(jacobians: Sequence[np.ndarray], n_params: int, shared: int) -> np.ndarray:
    """sqrt(diag(F^-1)) of the first n_params variables; each run's matrix has n_params + shared columns
    common to all runs, then its own nuisance columns. A direction the data do not see gets a huge error
    (F is regularised by 1e-12 of its largest diagonal, not pseudo-inverted)."""
    n_common = n_params + shared
    own = [j.shape[1] - n_common for j in jacobians]
    size = n_common + sum(own)
    f = np.zeros((size, size))
    at = n_common
    for j, k in zip(jacobians, own):
        idx = np.r_[np.arange(n_common), at + np.arange(k)]
        f[np.ix_(idx, idx)] += j.T @ j
        at += k
    f += np.eye(size) * 1e-12 * max(float(np.max(np.diag(f))), 1e-300)
    cov = np.linalg.inv(f)
    return np.sqrt(np.maximum(np.diag(cov)[:n_params], 0.0))


SINGLE_TESTS = tuple((label, (key,)) for key, label in (
    ("fishhook", "fishhook alone"), ("jturn", "J-turn alone"), ("steady-circle", "steady circle alone"),
    ("step-steer", "step steer alone"), ("sine-with-dwell", "sine with dwell alone"),
    ("straight-braking", "straight-line braking alone"), ("coast-down", "coast-down alone")))


def design_table(car: sim.VehicleParams, test_sets=TEST_SETS,
                 groups: Mapping[str, Sequence[str]] | None = None, cumulative: bool = True) -> DesignTable:
    """The determination of every group's parameters (all unknown at once) by each test set: each set adds
    its tests to the ones before (cumulative) or stands alone."""
    groups = groups or {"lateral": LATERAL, "longitudinal": LONGITUDINAL}
    a03: list[float] = []

    def handwheel_03g() -> float:  # computed once, by the first test that needs it
        if not a03:
            a03.append(catalog.delta_03g(car))
        return a03[0]
    jac: dict[tuple[str, str], np.ndarray] = {}
    for _, added in test_sets:
        for key in added:
            inputs, t0, t1 = run_inputs(car, TESTS[key](car, handwheel_03g))
            for group, names in groups.items():
                jac[(key, group)] = run_jacobian(car, inputs, t0, t1, group, names)
    rows = []
    keys: list[str] = []
    for label, added in test_sets:
        keys = keys + list(added) if cumulative else list(added)
        cells: dict[str, Cell] = {}
        for group, names in groups.items():
            std = standard_errors([jac[(k, group)] for k in keys], len(names), 1 if group == "lateral" else 0)
            std = std * np.array([PARAMETERS[n].step if PARAMETERS[n].scale == "linear" else 1.0 for n in names])
            cells.update({n: Cell(float(s), _determined(n, float(s))) for n, s in zip(names, std)})
        rows.append((label, cells))
    return DesignTable(car.name, tuple(n for names in groups.values() for n in names), tuple(rows))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m validation.design",
                                     description="the experiment-design table (Fisher information) of a car")
    parser.add_argument("car", nargs="?", default="scale10", help="car preset or TOML file (default scale10)")
    args = parser.parse_args(argv)
    car = sim.load_params(args.car) if args.car.endswith(".toml") else sim.load_preset(args.car)
    print("Each test set adds its tests to the ones above:\n")
    print(design_table(car).markdown())
    print("\nEach test alone:\n")
    print(design_table(car, SINGLE_TESTS, cumulative=False).markdown())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
