"""NHTSA maneuvers (spec 6): slowly-increasing steer, J-turn, roll-rate-feedback fishhook.

A Maneuver is data; its steering logic is the compiled state machine in sim.kernel, used by
`simulate` and, through `ManeuverDriver`, by any loop that drives a car tick by tick.
Times and rates are Froude-scaled by the car's `scale.length_ratio` (spec 8.3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import kernel as K
from .params import G_MPS2, VehicleParams

DEG = math.pi / 180.0
KINDS = {"ramp_hold": K.K_RAMP_HOLD, "fishhook": K.K_FISHHOOK, "prescribed": K.K_PRESCRIBED}


@dataclass(frozen=True)
class Maneuver:
    """A steering program at one entry speed; angles are road-wheel angles."""
    name: str
    kind: str
    speed_mps: float
    duration_s: float
    direction: int = 1                  # +1: first steer to the left
    start_s: float = 0.5
    amplitude_rad: float = 0.0
    rate_radps: float = 1.0
    trigger_roll_rate_radps: float = math.nan   # fishhook: countersteer when roll rate falls to this
    dwell_s: float = 1.0                # fixed dwell, or the longest wait for the trigger
    hold_s: float = 3.0
    return_s: float = 2.0
    cruise: bool = False                # hold speed throughout (else throttle off at the first steer)
    cruise_gain_per_s: float = 2.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"maneuver kind {self.kind!r}; expected one of {', '.join(KINDS)}")
        if self.direction not in (1, -1):
            raise ValueError(f"maneuver direction must be +1 or -1, got {self.direction}")
        # a prescribed-input run may start at rest; a steering program needs an entry speed
        speed_ok = self.speed_mps >= 0 if self.kind == "prescribed" else self.speed_mps > 0
        if not (speed_ok and self.duration_s > 0 and self.rate_radps > 0):
            raise ValueError("maneuver speed_mps, duration_s and rate_radps must be positive")

    def pack(self) -> np.ndarray:
        out = np.zeros(K.NM)
        out[[K.MK_KIND, K.MK_DIR, K.MK_T0, K.MK_AMP, K.MK_RATE, K.MK_TRIG, K.MK_DWELL,
             K.MK_HOLD, K.MK_RET, K.MK_CRUISE, K.MK_CGAIN, K.MK_SPEED]] = (
            KINDS[self.kind], self.direction, self.start_s, self.amplitude_rad, self.rate_radps,
            self.trigger_roll_rate_radps, self.dwell_s, self.hold_s, self.return_s,
            float(self.cruise), self.cruise_gain_per_s, self.speed_mps)
        return out

    def mirrored(self) -> "Maneuver":
        return replace(self, direction=-self.direction)

    def driver(self) -> "ManeuverDriver":
        return ManeuverDriver(self)


class ManeuverDriver:
    """Steps a maneuver tick by tick for a loop that steers a real or emulated car."""

    def __init__(self, maneuver: Maneuver):
        self.maneuver = maneuver
        self._packed = maneuver.pack()
        self._state = np.zeros(4)
        self._state[K.MS_TCS] = math.nan

    def update(self, t_s: float, roll_rate_radps: float, dt_s: float) -> tuple[float, bool]:
        """Road-wheel angle and whether the throttle is held, at maneuver time t_s."""
        delta, throttle = K.maneuver_update(self._packed, self._state, float(t_s),
                                            float(roll_rate_radps), float(dt_s))
        return float(delta), bool(throttle)

    @property
    def phase(self) -> str:
        return ("wait", "ramp", "dwell", "countersteer", "hold", "return", "done")[int(self._state[K.MS_PHASE])]

    @property
    def countersteer_time_s(self) -> float:
        return float(self._state[K.MS_TCS])

    @property
    def finished(self) -> bool:
        return int(self._state[K.MS_PHASE]) == K.PH_DONE


def _ts(params: VehicleParams) -> float:
    return params.scale.time_ratio


def slowly_increasing_steer(params: VehicleParams, speed_mps: float | None = None,
                            direction: int = 1) -> Maneuver:
    """SIS: 13.5 deg/s handwheel ramp to 270 deg at 50 mph (Froude-scaled), speed held."""
    ts = _ts(params)
    i_s = params.steering.ratio
    speed = speed_mps if speed_mps is not None else 80.47 / 3.6 * ts
    return Maneuver(name="sis", kind="ramp_hold", speed_mps=speed, direction=direction,
                    start_s=1.0 * ts, amplitude_rad=270 * DEG / i_s, rate_radps=13.5 * DEG / i_s / ts,
                    hold_s=1e9, duration_s=21.0 * ts, cruise=True, cruise_gain_per_s=2.0 / ts)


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
    from .simulate import simulate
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


def steady_turn(params: VehicleParams, speed_mps: float, steer_rad: float,
                duration_s: float | None = None) -> Maneuver:
    """Constant steer reached over 1 s (scaled) with the speed held: a steady cornering point."""
    ts = _ts(params)
    return Maneuver(name="steady", kind="ramp_hold", speed_mps=speed_mps, direction=1 if steer_rad >= 0 else -1,
                    start_s=0.2 * ts, amplitude_rad=abs(steer_rad), rate_radps=max(abs(steer_rad), 1e-6) / ts,
                    hold_s=1e9, duration_s=duration_s if duration_s is not None else 8.0 * ts,
                    cruise=True, cruise_gain_per_s=2.0 / ts)


MANEUVERS = {"jturn": jturn, "fishhook": fishhook}


def build_maneuver(name: str, params: VehicleParams, speed_mps: float, **kwargs) -> Maneuver:
    """A maneuver by CLI name ("jturn", "fishhook")."""
    try:
        return MANEUVERS[name](params, speed_mps, **kwargs)
    except KeyError:
        raise ValueError(f"unknown maneuver {name!r}; expected one of {', '.join(MANEUVERS)}") from None
