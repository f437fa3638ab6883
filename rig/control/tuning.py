"""Ziegler-Nichols tuning of the rollover PIDs against the model (spec 7.3).

The sim is linearised numerically (central differences of `Model.step`) around a steady cornering point
(e.g. 0.5 g at 50 km/h full-scale equivalent, throttle off as in the maneuvers). The loop seen by the
PID is: outer-front (+ k_r outer-rear) brake command -> transport delay (actuator + sensor latency) ->
first-order actuator lag -> car -> measured roll angle or LTR (through the estimator's a_y filter for
LTR). Its ultimate gain K_u and period T_u come from the phase crossover of that discrete loop; the ZN
rules give the gains, and a detuning factor (0.5 by default) leaves margin for the nonlinear fishhook.
The actuator's rate limit and the threshold are nonlinearities the linear loop does not see.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

import sim
from rig.control.config import ControllerConfig
from rig.control.pid import PidGains
from rig.control.sensors import reference_sensors

# ZN closed-loop rules: (K_p / K_u, T_i / T_u, T_d / T_u); T_i = inf means no integral.
ZN_RULES = {"zn-p": (0.5, math.inf, 0.0), "zn-pi": (0.45, 1.0 / 1.2, 0.0), "zn-pid": (0.6, 0.5, 0.125)}
LOOPS = ("ltr", "roll")
_DYNAMIC = sim.DYNAMIC_STATES


@dataclass(frozen=True)
class OperatingPoint:
    """A steady left turn: the state, the road-wheel angle and the lateral acceleration it gives."""

    state: np.ndarray
    steer_rad: float
    speed_mps: float
    ay_mps2: float


@dataclass(frozen=True)
class LinearLoop:
    """Discrete loop x+ = A x + B u, y = C x + D u from brake command (N·m, outer front) to the measurement."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    dt_s: float

    def response(self, omega_radps: np.ndarray | float) -> np.ndarray:
        """Frequency response of the plant as the PID sees it: -(measurement)/(brake torque), at omega."""
        omegas = np.atleast_1d(np.asarray(omega_radps, dtype=float))
        n = self.A.shape[0]
        out = np.empty(omegas.shape, dtype=complex)
        for i, w in enumerate(omegas):
            z = np.exp(1j * w * self.dt_s)
            out[i] = -(self.C @ np.linalg.solve(z * np.eye(n) - self.A, self.B) + self.D)
        return out

    def closed_loop_radius(self, gain: float) -> float:
        """Spectral radius of the loop closed with a proportional brake law T = gain * measurement."""
        a_cl = self.A + gain * np.outer(self.B, self.C) / (1.0 - gain * self.D)
        return float(np.max(np.abs(np.linalg.eigvals(a_cl))))


@dataclass(frozen=True)
class ZnResult:
    """Ultimate gain and period of one loop, and the gains the chosen rule and detuning give."""

    loop: str
    rule: str
    ultimate_gain: float
    ultimate_period_s: float
    detune: float
    gains: PidGains
    speed_mps: float
    ay_mps2: float


def steady_cornering(params, speed_mps: float, ay_target_mps2: float, settle_s: float | None = None,
                     iterations: int = 4) -> OperatingPoint:
    """Settle the model in a steady left turn at speed_mps with |a_y| near the target (speed held)."""
    model = sim.Model(params)
    settle = settle_s if settle_s is not None else 6.0 * params.scale.time_ratio
    dt = params.integration.max_step_s
    steer = ay_target_mps2 * params.geometry.wheelbase_m / speed_mps ** 2
    for _ in range(iterations):
        maneuver = sim.steady_turn(params, speed_mps, steer, duration_s=settle)
        driver = maneuver.driver()
        x = model.initial_state(speed_mps)
        for k in range(int(round(settle / dt))):
            delta, _ = driver.update(k * dt, model.roll_rate_radps(x), dt)
            drive = model.cruise_torque_Nm(x, maneuver)
            x = model.step(x, sim.Inputs(steer_rad=delta, drive_torque_Nm=drive), dt)
        ay = model.outputs(x, sim.Inputs(steer_rad=steer)).ay_mps2
        steer *= ay_target_mps2 / ay
    return OperatingPoint(state=x, steer_rad=float(delta), speed_mps=model.speed_mps(x), ay_mps2=float(ay))


def linearise(params, point: OperatingPoint, loop: str, rear_share: float, sensor_latency_s: float,
              measurement_filter_s: float = 0.0) -> LinearLoop:
    """The discrete loop around `point` at the car's stable step, with actuator, delays and filter added."""
    if loop not in LOOPS:
        raise ValueError(f"unknown loop {loop!r}; expected one of {', '.join(LOOPS)}")
    model = sim.Model(params)
    dt = params.integration.max_step_s
    share = np.array([0.0, 1.0, 0.0, rear_share])  # left turn: the right wheels are outer
    x0 = point.state

    def step(xd: np.ndarray, torque: float) -> tuple[np.ndarray, float]:
        x = x0.copy()
        x[_DYNAMIC] = xd
        inputs = sim.Inputs(steer_rad=point.steer_rad, brake_torque_Nm=torque * share)
        y = model.outputs(x, inputs)
        return model.step(x, inputs, dt)[_DYNAMIC], (y.ltr if loop == "ltr" else y.roll_rad)

    base = x0[_DYNAMIC]
    scale = np.maximum(np.abs(base), 1e-2)
    n = base.size
    A, C = np.empty((n, n)), np.empty(n)
    for j in range(n):
        h = 1e-6 * scale[j]
        e = np.zeros(n)
        e[j] = h
        (xp, yp), (xm, ym) = step(base + e, 0.0), step(base - e, 0.0)
        A[:, j], C[j] = (xp - xm) / (2 * h), (yp - ym) / (2 * h)
    torque_step = 1e-4 * params.brake.torque_max_front_Nm
    (xp, yp), (xm, ym) = step(base, torque_step), step(base, -torque_step)
    B, D = (xp - xm) / (2 * torque_step), (yp - ym) / (2 * torque_step)
    return _with_actuator_and_delay(A, B, C, D, dt, params.brake.time_constant_s,
                                    params.brake.delay_s + sensor_latency_s, measurement_filter_s)


def _with_actuator_and_delay(A, B, C, D, dt, tau_s, delay_s, filter_s) -> LinearLoop:
    """Prepend a delay line and a first-order lag to the plant input; append a first-order output filter."""
    n, d = A.shape[0], int(round(delay_s / dt))
    a_act = math.exp(-dt / tau_s)
    a_f = math.exp(-dt / filter_s) if filter_s > 0 else 0.0
    size = n + 1 + d + 1  # plant, actuator torque, delay line, filtered measurement
    Aa, Ba, Ca = np.zeros((size, size)), np.zeros(size), np.zeros(size)
    act, line, filt = n, n + 1, n + 1 + d
    Aa[:n, :n] = A
    Aa[:n, act] = B
    Aa[act, act] = a_act
    if d:
        Aa[act, line + d - 1] = 1.0 - a_act
        Ba[line] = 1.0
        for i in range(1, d):
            Aa[line + i, line + i - 1] = 1.0
    else:
        Ba[act] = 1.0 - a_act
    # the filter reads the plant output y = C x + D T_actual
    Aa[filt, :n] = (1.0 - a_f) * C
    Aa[filt, act] = (1.0 - a_f) * D
    Aa[filt, filt] = a_f
    Ca[filt] = 1.0
    return LinearLoop(A=Aa, B=Ba, C=Ca, D=0.0, dt_s=dt)


class NoUltimateGain(sim.RunFailed, ValueError):
    """The linearised loop has no stability boundary, so Ziegler-Nichols has nothing to tune against."""


def ultimate(loop: LinearLoop) -> tuple[float, float]:
    """(K_u, T_u): the gain and period at which the proportional loop sits on the stability boundary."""
    omegas = np.geomspace(0.01, 0.9 * math.pi / loop.dt_s, 4000)
    phase = np.unwrap(np.angle(loop.response(omegas)))
    below = np.flatnonzero(phase <= -math.pi)
    if below.size == 0 or below[0] == 0:
        raise NoUltimateGain("the loop's phase never crosses -180 deg: no ultimate gain")
    i = below[0]

    w_u = brentq(lambda w: _phase_at(loop, w, phase[i - 1]) + math.pi, omegas[i - 1], omegas[i], xtol=1e-9)
    return 1.0 / abs(loop.response(w_u)[0]), 2.0 * math.pi / w_u


def _phase_at(loop: LinearLoop, w: float, near: float) -> float:
    """The loop's phase at w, unwrapped to the branch closest to `near`."""
    ph = float(np.angle(loop.response(w)[0]))
    return ph + 2.0 * math.pi * round((near - ph) / (2.0 * math.pi))


def zn_gains(rule: str, ultimate_gain: float, ultimate_period_s: float, detune: float,
             template: PidGains) -> PidGains:
    """Parallel gains K_p, K_i = K_p/T_i, K_d = K_p T_d from a ZN rule, times the detuning factor."""
    try:
        kp_ratio, ti_ratio, td_ratio = ZN_RULES[rule]
    except KeyError:
        raise ValueError(f"unknown rule {rule!r}; expected one of {', '.join(ZN_RULES)}") from None
    kp = detune * kp_ratio * ultimate_gain
    ki = kp / (ti_ratio * ultimate_period_s) if math.isfinite(ti_ratio) else 0.0
    kd = kp * td_ratio * ultimate_period_s
    return dataclasses.replace(template, kp=kp, ki=ki, kd=kd)


def tune(params, config: ControllerConfig, loop: str, rule: str = "zn-pid", speed_mps: float | None = None,
         ay_mps2: float = 0.5 * sim.G_MPS2, detune: float = 0.5, sensor_latency_s: float | None = None,
         point: OperatingPoint | None = None) -> ZnResult:
    """ZN gains for one loop of `params` (config already at the car's scale: thresholds, filters).

    sensor_latency_s defaults to the IMU latency of the SIL's sensors on this car.
    """
    speed = speed_mps if speed_mps is not None else sim.car_speed_mps(params, 50.0 / 3.6)
    point = point or steady_cornering(params, speed, ay_mps2)
    latency = sensor_latency_s if sensor_latency_s is not None else reference_sensors(params).gyro.latency_s
    filt = config.estimator.accel_filter_tau_s if loop == "ltr" else 0.0
    lin = linearise(params, point, loop, config.allocation.rear_share, latency, filt)
    k_u, t_u = ultimate(lin)
    template = config.pid_ltr if loop == "ltr" else config.pid_roll
    return ZnResult(loop=loop, rule=rule, ultimate_gain=k_u, ultimate_period_s=t_u, detune=detune,
                    gains=zn_gains(rule, k_u, t_u, detune, template), speed_mps=point.speed_mps,
                    ay_mps2=point.ay_mps2)


# ---- plain-Python controllers ------------------------------------------------------------------------

TUNABLE_LOOP = "tunable_loop"   # the class attribute a tunable plain-Python controller declares
GAIN_KEYS = ("kp", "ki", "kd")
TUNE_NEEDS = (f"a class attribute {TUNABLE_LOOP} = \"ltr\" or \"roll\" (the PID loop it closes: |LTR| or roll "
              "angle above a threshold to outer-side brake torque) and settings kp, ki, kd in N·m per unit (of LTR or "
              "of roll in rad) at the car's own scale (docs/writing-controllers.md, Tuning)")


@dataclass(frozen=True)
class TunedController:
    """The ZN result for a plain-Python controller and the settings table that applies it."""

    result: ZnResult
    settings: dict


def tunable_loop(loaded) -> str:
    """The loop a plain-Python controller (rig.control.loading.LoadedController) declares tunable, or a one-line
    InputError naming what `rig tune` needs."""
    from rollover.errors import InputError
    loop = getattr(loaded.cls, TUNABLE_LOOP, None)
    if loop not in LOOPS:
        got = "declares none" if loop is None else f"declares {TUNABLE_LOOP} = {loop!r}"
        raise InputError(f"controller {loaded.name} ({loaded.source.spec}) {got}; rig tune needs {TUNE_NEEDS}")
    return loop


def tune_controller(loaded, params, config: ControllerConfig, rule: str = "zn-pid", detune: float = 0.5,
                    point: OperatingPoint | None = None) -> TunedController:
    """ZN gains for a plain-Python controller that declares `tunable_loop` (see TUNE_NEEDS): its settings with
    kp, ki, kd replaced, checked by building it for the car and calling it once (rig.control.loading.probe).

    The loop is the built-in PID's (rig.control.tuning.linearise) with the controller's outer-rear share: the
    built instance's `rear_share` attribute when it has one, else the shipped allocation's k_r; the LTR loop
    reads through the shipped estimator's a_y filter (config.estimator)."""
    from rig.control.loading import load_controller, probe
    loop = tunable_loop(loaded)
    instance = loaded.build(params)
    share = getattr(instance, "rear_share", None)
    rear_share = float(share) if isinstance(share, (int, float)) else config.allocation.rear_share
    config = dataclasses.replace(config, allocation=dataclasses.replace(config.allocation, rear_share=rear_share))
    result = tune(params, config, loop, rule, point=point, detune=detune)
    settings = {**loaded.source.settings, **{k: float(getattr(result.gains, k)) for k in GAIN_KEYS}}
    probe(load_controller(loaded.source.spec, settings), params, 1.0 / config.rate_hz)  # its own ranges
    return TunedController(result, settings)
