"""The NHTSA rollover procedures defined on the model's own response (spec 6): the J-turn and the
roll-rate-feedback fishhook, whose handwheel amplitude is a multiple of delta_0.3g, the handwheel angle
at 0.3 g lateral acceleration from a left and a right slowly-increasing-steer run of the same model.

They sit above sim.simulate (delta_0.3g simulates the SIS runs); sim.maneuvers, the maneuver data and
its driver, sits below it.
"""
from __future__ import annotations

import numpy as np

from .maneuvers import DEG, Maneuver, slowly_increasing_steer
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
    ts = params.scale.time_ratio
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
    ts = params.scale.time_ratio
    i_s = params.steering.ratio
    a = handwheel_03g_rad if handwheel_03g_rad is not None else delta_03g(params)
    trig = trigger_roll_rate_radps if trigger_roll_rate_radps is not None else 1.5 * DEG / ts
    return Maneuver(name="fishhook", kind="fishhook", speed_mps=speed_mps, direction=direction,
                    start_s=0.5 * ts, amplitude_rad=scalar * a / i_s, rate_radps=720 * DEG / i_s / ts,
                    trigger_roll_rate_radps=trig, dwell_s=1.0 * ts, hold_s=3.0 * ts, return_s=2.0 * ts,
                    duration_s=duration_s if duration_s is not None else 10.0 * ts,
                    cruise_gain_per_s=2.0 / ts)


MANEUVERS = {"jturn": jturn, "fishhook": fishhook}


def build_maneuver(name: str, params: VehicleParams, speed_mps: float, **kwargs) -> Maneuver:
    """A maneuver by CLI name ("jturn", "fishhook")."""
    try:
        return MANEUVERS[name](params, speed_mps, **kwargs)
    except KeyError:
        raise ValueError(f"unknown maneuver {name!r}; expected one of {', '.join(MANEUVERS)}") from None
