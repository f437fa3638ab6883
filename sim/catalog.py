"""The maneuvers by name (spec 6 and the standards researchers also run), each defined on the model's own
response: NHTSA J-turn and roll-rate-feedback fishhook (amplitude a multiple of delta_0.3g, the handwheel
angle at 0.3 g from a left and a right slowly-increasing-steer run of the same model), FMVSS 126 sine with
dwell, ISO 7401 step steer, ISO 4138 steady-state circular driving, and from sim.maneuvers the ISO 3888-2
double lane change and any CSV steering profile. `resolve(name_or_path, params, speed_mps)` is the one way
from a CLI or config name to a Maneuver; `check(name_or_path)` validates a name without building it.

For identifying the car's longitudinal parameters: `coast-down`, and `straight-braking` with its brake program
(Maneuver.brake_program, three pulses of STRAIGHT_BRAKING_PULSES) that the rig, SIL and sim.simulate play
open loop on all four brakes; validation.identify tells their runs apart by these names.

This module sits above sim.simulate (delta_0.3g and the steady-state searches simulate the model).
"""
from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from .maneuvers import (DEG, Maneuver, ManeuverError, _ts, double_lane_change, is_csv, program_duty,
                        slowly_increasing_steer, steady_turn, steering_from_csv, understeer_gradient_rad_per_mps2)
from .params import G_MPS2, VehicleParams
from .simulate import simulate


def delta_03g_from_run(steer_rad: np.ndarray, ay_mps2: np.ndarray, steering_ratio: float,
                       band_g: tuple[float, float] = (0.1, 0.375)) -> float:
    """Handwheel angle at 0.3 g by linear regression of |a_y| on handwheel angle over band_g."""
    hw = np.abs(steer_rad) * steering_ratio
    ay_g = np.abs(ay_mps2) / G_MPS2
    sel = (ay_g >= band_g[0]) & (ay_g <= band_g[1])
    if sel.sum() < 10:
        raise ValueError(f"SIS run never spanned {band_g[0]}-{band_g[1]} g; cannot derive delta_0.3g")
    slope, intercept = np.polyfit(hw[sel], ay_g[sel], 1)
    return float((0.3 - intercept) / slope)


def delta_03g(params: VehicleParams) -> float:
    """NHTSA delta_0.3g (handwheel, rad): the mean of a left and a right SIS run on this model."""
    values = []
    for direction in (1, -1):
        res = simulate(params, slowly_increasing_steer(params, direction=direction),
                       stop_at_two_wheel_lift=False, until_ay_mps2=0.45 * G_MPS2)
        values.append(delta_03g_from_run(res["steer_rad"], res["ay_mps2"], params.steering.ratio))
    return float(np.mean(values))


def jturn(params: VehicleParams, speed_mps: float, direction: int = 1, scalar: float = 8.0,
          handwheel_03g_rad: float | None = None, duration_s: float | None = None) -> Maneuver:
    """NHTSA J-turn: handwheel step to scalar x delta_0.3g at 1000 deg/s, hold 4 s, return over 2 s."""
    ts = _ts(params)
    i_s = params.steering.ratio
    a = handwheel_03g_rad if handwheel_03g_rad is not None else delta_03g(params)
    return Maneuver(name="jturn", kind="ramp_hold", speed_mps=speed_mps, direction=direction,
                    start_s=0.5 * ts, amplitude_rad=scalar * a / i_s, rate_radps=1000 * DEG / i_s / ts,
                    hold_s=4.0 * ts, return_s=2.0 * ts,
                    duration_s=duration_s if duration_s is not None else 8.0 * ts,
                    cruise_gain_per_s=2.0 / ts)


def fishhook(params: VehicleParams, speed_mps: float, direction: int = 1, scalar: float = 6.5,
             handwheel_03g_rad: float | None = None, duration_s: float | None = None,
             trigger_roll_rate_radps: float | None = None) -> Maneuver:
    """NHTSA fishhook 1b: +/- scalar x delta_0.3g at 720 deg/s, countersteer when the roll rate
    falls to 1.5 deg/s (max dwell 1 s), hold 3 s, return over 2 s."""
    ts = _ts(params)
    i_s = params.steering.ratio
    a = handwheel_03g_rad if handwheel_03g_rad is not None else delta_03g(params)
    trig = trigger_roll_rate_radps if trigger_roll_rate_radps is not None else 1.5 * DEG / ts
    return Maneuver(name="fishhook", kind="fishhook", speed_mps=speed_mps, direction=direction,
                    start_s=0.5 * ts, amplitude_rad=scalar * a / i_s, rate_radps=720 * DEG / i_s / ts,
                    trigger_roll_rate_radps=trig, dwell_s=1.0 * ts, hold_s=3.0 * ts, return_s=2.0 * ts,
                    duration_s=duration_s if duration_s is not None else 10.0 * ts,
                    cruise_gain_per_s=2.0 / ts)


def _steady_point(params: VehicleParams, speed_mps: float, steer_rad: float) -> tuple[float, float]:
    """(a_y, path radius u/r) at the end of a steady turn at steer_rad with the speed held."""
    res = simulate(params, steady_turn(params, speed_mps, steer_rad), stop_at_two_wheel_lift=False)
    ay = float(np.mean(res["ay_mps2"][-50:]))
    r = float(np.mean(res["yaw_rate_radps"][-50:]))
    return ay, (speed_mps / r if r != 0 else math.inf)


def steady_steer_rad(params: VehicleParams, speed_mps: float, *, ay_mps2: float | None = None,
                     radius_m: float | None = None, rtol: float = 0.005) -> float:
    """The road-wheel angle at which the 8-DOF car, speed held, settles at lateral acceleration ay_mps2 or
    on a path of radius radius_m (one of the two), to rtol: secant steps on steady turns from the linear
    single-track guess (L + K_us u^2) kappa. A target the car cannot hold is a ManeuverError."""
    if (ay_mps2 is None) == (radius_m is None):
        raise ValueError("give exactly one of ay_mps2 and radius_m")
    wb = params.geometry.lf_m + params.geometry.lr_m
    k_us = understeer_gradient_rad_per_mps2(params)
    def measure(steer_rad: float) -> float:
        """The settled path curvature (1/m) or a_y (m/s^2) at steer_rad."""
        ay, radius = _steady_point(params, speed_mps, steer_rad)
        return 1.0 / radius if radius_m is not None else ay

    if radius_m is not None:
        target, what = 1.0 / radius_m, f"a path of radius {radius_m:g} m"
        guess = (wb + k_us * speed_mps ** 2) * target
    else:
        target, what = cast(float, ay_mps2), f"a_y {ay_mps2:g} m/s^2"  # the caller gives one of the two
        guess = (wb + k_us * speed_mps ** 2) * target / speed_mps ** 2
    lock = params.steering.max_road_wheel_rad
    d0, f0 = guess, measure(guess) - target
    d1 = guess * (1.0 + 0.05)
    for _ in range(12):
        if abs(f0) <= rtol * abs(target):
            return float(d0)
        f1 = measure(d1) - target
        if abs(f1) <= rtol * abs(target):
            return float(d1)
        if f1 == f0:
            break
        d0, f0, d1 = d1, f1, d1 - f1 * (d1 - d0) / (f1 - f0)
        if not (math.isfinite(d1) and 0.0 < d1 <= lock):
            break
    raise ManeuverError(f"{params.name} at {speed_mps:g} m/s: no steady state with {what} within the "
                        f"steering lock {lock:g} rad; expected a lower speed or a milder target")


def sine_with_dwell(params: VehicleParams, speed_mps: float, direction: int = 1, scalar: float = 6.5,
                    handwheel_03g_rad: float | None = None, frequency_hz: float = 0.7, dwell_s: float = 0.5,
                    duration_s: float | None = None) -> Maneuver:
    """FMVSS 126 (49 CFR 571.126 S7.9) sine with dwell: handwheel angle delta(t) = A sin(2 pi 0.7 Hz t),
    held for 500 ms at its second peak (-A, 3/4 period in), then the last quarter period back to zero.
    A = scalar x delta_0.3g, the SIS handwheel angle at 0.3 g (the standard steps scalar from 1.5 by 0.5 to
    6.5 or 270 deg); entered coasting at 80 km/h (throttle released at the first steer). The frequency and
    the dwell are Froude-scaled here (x sqrt(lambda_L) in time). The run: 0.5 s straight, 1.93 s of steering
    (1/0.7 s + 0.5 s), then 2.5 s, past the 1.0 s and 1.75 s after the steering's end at which the standard
    judges the yaw rate (S5.2): 4.93 s in all, scaled."""
    ts = _ts(params)
    a = handwheel_03g_rad if handwheel_03g_rad is not None else delta_03g(params)
    period = ts / frequency_hz
    return Maneuver(name="sine-with-dwell", kind="sine_dwell", speed_mps=speed_mps, direction=direction,
                    start_s=0.5 * ts, amplitude_rad=scalar * a / params.steering.ratio,
                    rate_radps=2 * math.pi / period, dwell_s=dwell_s * ts,
                    duration_s=duration_s if duration_s is not None else 0.5 * ts + period + dwell_s * ts + 2.5 * ts,
                    cruise_gain_per_s=2.0 / ts)


def step_steer(params: VehicleParams, speed_mps: float, direction: int = 1, ay_mps2: float = 4.0,
               steer_rad: float | None = None, handwheel_rate_radps: float = 500 * DEG,
               duration_s: float | None = None) -> Maneuver:
    """ISO 7401 step steer (transient response): from straight running at constant speed (throttle held;
    the standard's reference is 80 km/h) the steering wheel turns as fast as possible (the standard: 200 to
    500 deg/s, 10-90 % within 0.15 s; 500 deg/s here, Froude-scaled) to the angle that gives a steady lateral
    acceleration of 4 m/s^2, and is held. steer_rad (road wheel) overrides that angle; otherwise it is
    steady_steer_rad on this model at this speed (so ay_mps2 is met to 0.5 % in the steady state)."""
    ts = _ts(params)
    amp = abs(steer_rad) if steer_rad is not None else steady_steer_rad(params, speed_mps, ay_mps2=ay_mps2)
    return Maneuver(name="step-steer", kind="ramp_hold", speed_mps=speed_mps, direction=direction,
                    start_s=0.5 * ts, amplitude_rad=amp,
                    rate_radps=handwheel_rate_radps / params.steering.ratio / ts, hold_s=1e9,
                    duration_s=duration_s if duration_s is not None else 5.0 * ts,
                    cruise=True, cruise_gain_per_s=2.0 / ts)


def steady_circle(params: VehicleParams, speed_mps: float, direction: int = 1, radius_m: float | None = None,
                  duration_s: float | None = None) -> Maneuver:
    """ISO 4138 steady-state circular driving, constant-radius method at one speed: the speed held on a
    circle of radius R (default 100 m, the standard's preferred radius, x lambda_L on a scale car). The
    steer is found on this model (steady_steer_rad: the settled path radius u/r is R within 0.5 %), reached
    over 2 s (scaled) and held. The standard steps the speed up slowly on the same circle to plot steer and
    roll against a_y; here one run is one speed (sweep --speed for the curve)."""
    ts = _ts(params)
    radius = radius_m if radius_m is not None else 100.0 * params.scale.length_ratio
    amp = steady_steer_rad(params, speed_mps, radius_m=radius)
    return Maneuver(name="steady-circle", kind="ramp_hold", speed_mps=speed_mps, direction=direction,
                    start_s=0.2 * ts, amplitude_rad=amp, rate_radps=amp / (2.0 * ts), hold_s=1e9,
                    duration_s=duration_s if duration_s is not None else 10.0 * ts,
                    cruise=True, cruise_gain_per_s=2.0 / ts)


def coast_down(params: VehicleParams, speed_mps: float, duration_s: float | None = None) -> Maneuver:
    """Coast-down (SAE J2263's idea, one run): straight at speed_mps with the speed held until start_s (0.5 s,
    scaled), then the throttle released and the car left to roll out, wheels straight, for 3 s (scaled).
    What it measures: the road load (rolling resistance, drag) from the wheel speeds' decay."""
    ts = _ts(params)
    return Maneuver(name="coast-down", kind="ramp_hold", speed_mps=speed_mps, start_s=0.5 * ts, amplitude_rad=0.0,
                    hold_s=1e9, duration_s=duration_s if duration_s is not None else 3.5 * ts,
                    cruise_gain_per_s=2.0 / ts)


STRAIGHT_BRAKING_PULSES = ((0.3, 0.6, 0.15), (1.3, 1.6, 0.25), (2.3, 2.6, 0.32))  # (on, off, duty), full-scale s


def straight_braking(params: VehicleParams, speed_mps: float, duration_s: float | None = None) -> Maneuver:
    """Straight-line braking: wheels straight, the throttle released at start_s (0.5 s, scaled), the car coasting
    while the brake program (Maneuver.brake_program, from STRAIGHT_BRAKING_PULSES) pulses all four brakes. The
    rig, SIL and sim.simulate command at least the program's duty; a controller may ask for more."""
    return replace(coast_down(params, speed_mps, duration_s), name="straight-braking",
                   brake_program=_brake_program(params, STRAIGHT_BRAKING_PULSES))


def _brake_program(params: VehicleParams, pulses: tuple[tuple[float, float, float], ...]) -> tuple[tuple[float, float, float], ...]:
    """Full-scale (on, off, duty) pulses after the throttle's release to maneuver-time pulses on this car."""
    ts = _ts(params)
    start = 0.5 * ts
    return tuple((start + on * ts, start + off * ts, level) for on, off, level in pulses)


def straight_braking_duty(params: VehicleParams, t_s: npt.ArrayLike,
                          pulses: tuple[tuple[float, float, float], ...] = STRAIGHT_BRAKING_PULSES) -> np.ndarray:
    """The brake program of straight_braking: (n, 4) duties at maneuver times t_s, all four wheels alike.
    Three pulses of 0.3 s (scaled) at duties 0.15, 0.25 and 0.32, each starting 0.3 s after the throttle's
    release or the last pulse's end plus 0.7 s: each step in the duty is a step response of the actuator
    (its delay and lag), each level a deceleration (the map's gain) over the map's deadband and knee.
    At speeds of 3-5 m/s on scale10 the highest pulse decelerates ~5 m/s^2 and no wheel locks."""
    duty = program_duty(_brake_program(params, pulses), np.ravel(np.asarray(t_s, dtype=float)))
    return np.repeat(duty[:, None], 4, axis=1)


MANEUVERS: dict[str, Callable[..., Maneuver]] = {"jturn": jturn, "fishhook": fishhook, "sine-with-dwell": sine_with_dwell,
             "double-lane-change": double_lane_change, "step-steer": step_steer, "steady-circle": steady_circle,
             "straight-braking": straight_braking, "coast-down": coast_down}
NAMES = tuple(sorted(MANEUVERS))


_COMMON_KEYWORDS = ("handwheel_03g_rad", "direction", "duration_s")


def check(name_or_path: str) -> str:
    """name_or_path if it names a maneuver or a .csv steering file (existence is checked when built)."""
    if name_or_path in MANEUVERS or is_csv(name_or_path):
        return name_or_path
    raise ManeuverError(f"unknown maneuver {name_or_path!r}; expected one of {', '.join(NAMES)} "
                        f"or a FILE.csv steering profile (t_s,steer_rad)")


def resolve(name_or_path: str, params: VehicleParams, speed_mps: float, **kwargs: Any) -> Maneuver:
    """The maneuver a CLI or config names: a registry name or a CSV steering file, at speed_mps.

    Keywords a builder does not take are dropped (callers pass handwheel_03g_rad, direction and
    duration_s to every maneuver; the lane change and the CSV file have no use for delta_0.3g)."""
    check(name_or_path)
    build: Callable[..., Maneuver] = steering_from_csv if is_csv(name_or_path) else MANEUVERS[name_or_path]
    accepted = inspect.signature(build).parameters
    kw = {k: v for k, v in kwargs.items() if k in accepted or k not in _COMMON_KEYWORDS}
    if is_csv(name_or_path):
        return build(name_or_path, params, speed_mps, **kw)
    return build(params, speed_mps, **kw)


def build_maneuver(name: str, params: VehicleParams, speed_mps: float, **kwargs: Any) -> Maneuver:
    """A maneuver by CLI name or CSV path (see resolve)."""
    return resolve(name, params, speed_mps, **kwargs)
