"""Maneuvers as data: the Maneuver record, its tick-by-tick driver, and the steering programs that need
no run of the model (spec 6): slowly-increasing steer (SIS), the steady turn, the ISO 3888-2 double lane
change (open loop, from the course's curvature) and any road-wheel-angle profile from a CSV file.

A Maneuver is data; its steering logic is the compiled state machine in sim.kernel, used by
`simulate` and, through `ManeuverDriver`, by any loop that drives a car tick by tick. The maneuvers whose
amplitude is found on the model (J-turn, fishhook, sine with dwell, step steer, steady circle) and the
registry by name are in sim.catalog, above sim.simulate; this module sits below it.
Times and rates are Froude-scaled by the car's `scale.length_ratio` (spec 8.3), lengths by the ratio
itself; accelerations (in g) are the same at every scale.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import overload

import numpy as np
import numpy.typing as npt

from rollover.csvtable import CsvError, read_table
from rollover.errors import InputError

from . import kernel as K
from .params import VehicleParams

DEG = math.pi / 180.0
KINDS = {"ramp_hold": K.K_RAMP_HOLD, "fishhook": K.K_FISHHOOK, "prescribed": K.K_PRESCRIBED,
         "sine_dwell": K.K_SINE_DWELL, "table": K.K_TABLE}


class ManeuverError(InputError, ValueError):
    """An unknown maneuver name, a bad steering file or a maneuver the car cannot drive."""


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
    # kind "table": (t_s, road-wheel angle rad) breakpoints, linearly interpolated, times increasing; the
    # angle is multiplied by direction. Kind "sine_dwell" reads rate_radps as the sine's 2 pi f.
    steer_table: tuple[tuple[float, float], ...] = ()
    # the brake program played open loop beside the steering: (on_s, off_s, duty) pulses in maneuver time, all
    # four wheels at duty while on_s <= t < off_s; the rig and SIL command at least this, the controller may ask more
    brake_program: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"maneuver kind {self.kind!r}; expected one of {', '.join(KINDS)}")
        if self.direction not in (1, -1):
            raise ValueError(f"maneuver direction must be +1 or -1, got {self.direction}")
        # a prescribed-input run may start at rest; a steering program needs an entry speed
        speed_ok = self.speed_mps >= 0 if self.kind == "prescribed" else self.speed_mps > 0
        if not (speed_ok and self.duration_s > 0 and self.rate_radps > 0):
            raise ValueError("maneuver speed_mps, duration_s and rate_radps must be positive")
        object.__setattr__(self, "steer_table", tuple((float(t), float(a)) for t, a in self.steer_table))
        if self.kind == "table":
            table = np.asarray(self.steer_table, dtype=float)
            if table.ndim != 2 or table.shape[0] < 2 or table.shape[1] != 2:
                raise ValueError("a table maneuver needs at least two (t_s, steer_rad) rows")
            if not np.all(np.isfinite(table)) or np.any(np.diff(table[:, 0]) <= 0):
                raise ValueError("a table maneuver's times must increase and every value be finite")
        elif self.steer_table:
            raise ValueError(f"steer_table is for kind 'table', not {self.kind!r}")
        object.__setattr__(self, "brake_program",
                           tuple((float(on), float(off), float(d)) for on, off, d in self.brake_program))
        for on, off, d in self.brake_program:
            if not (math.isfinite(on) and math.isfinite(off) and on < off and 0.0 <= d <= 1.0):
                raise ValueError(f"brake_program pulse ({on:g}, {off:g}, {d:g}): expected on_s < off_s and a duty "
                                 "in 0..1")

    @overload
    def brake_duty(self, t_s: float) -> float: ...
    @overload
    def brake_duty(self, t_s: np.ndarray) -> npt.NDArray[np.float64]: ...
    def brake_duty(self, t_s: float | np.ndarray) -> float | npt.NDArray[np.float64]:
        """The brake program's duty at maneuver time(s) t_s (the same shape; 0 outside every pulse)."""
        return program_duty(self.brake_program, t_s)

    def pack(self) -> np.ndarray:
        """The kernel layout: NM header entries, then a table's times and angles (kernel.K_TABLE)."""
        n = len(self.steer_table)
        out = np.zeros(K.NM + 2 * n)
        out[[K.MK_KIND, K.MK_DIR, K.MK_T0, K.MK_AMP, K.MK_RATE, K.MK_TRIG, K.MK_DWELL,
             K.MK_HOLD, K.MK_RET, K.MK_CRUISE, K.MK_CGAIN, K.MK_SPEED, K.MK_NTAB]] = (
            KINDS[self.kind], self.direction, self.start_s, self.amplitude_rad, self.rate_radps,
            self.trigger_roll_rate_radps, self.dwell_s, self.hold_s, self.return_s,
            float(self.cruise), self.cruise_gain_per_s, self.speed_mps, n)
        if n:
            table = np.asarray(self.steer_table, dtype=float)
            out[K.NM:K.NM + n] = table[:, 0]
            out[K.NM + n:] = table[:, 1]
        return out

    def mirrored(self) -> "Maneuver":
        return replace(self, direction=-self.direction)

    def driver(self) -> "ManeuverDriver":
        return ManeuverDriver(self)


@overload
def program_duty(program: tuple[tuple[float, float, float], ...], t_s: float) -> float: ...
@overload
def program_duty(program: tuple[tuple[float, float, float], ...],
                 t_s: np.ndarray) -> npt.NDArray[np.float64]: ...
def program_duty(program: tuple[tuple[float, float, float], ...], t_s: float | np.ndarray,
                 ) -> float | npt.NDArray[np.float64]:
    """Duty of a brake program of (on_s, off_s, duty) pulses at time(s) t_s: the highest pulse on at t_s, else 0.
    The one reading of a brake program, for the rig's loop, SIL and sim.simulate alike."""
    t = np.asarray(t_s, dtype=float)
    duty = np.zeros(t.shape)
    for on, off, level in program:
        duty = np.where((t >= on) & (t < off), np.maximum(duty, level), duty)
    return float(duty) if duty.ndim == 0 else duty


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


def steady_turn(params: VehicleParams, speed_mps: float, steer_rad: float,
                duration_s: float | None = None) -> Maneuver:
    """Constant steer reached over 1 s (scaled) with the speed held: a steady cornering point."""
    ts = _ts(params)
    return Maneuver(name="steady", kind="ramp_hold", speed_mps=speed_mps, direction=1 if steer_rad >= 0 else -1,
                    start_s=0.2 * ts, amplitude_rad=abs(steer_rad), rate_radps=max(abs(steer_rad), 1e-6) / ts,
                    hold_s=1e9, duration_s=duration_s if duration_s is not None else 8.0 * ts,
                    cruise=True, cruise_gain_per_s=2.0 / ts)




def understeer_gradient_rad_per_mps2(params: VehicleParams) -> float:
    """K_us of the linear single-track model, m/L (l_r/C_af - l_f/C_ar) with axle stiffnesses (2 tires)."""
    g, t = params.geometry, params.tire
    wb = g.lf_m + g.lr_m
    return params.mass.total_kg / wb * (g.lr_m / (2 * t.cornering_stiffness_front_N_per_rad)
                                        - g.lf_m / (2 * t.cornering_stiffness_rear_N_per_rad))


# ISO 3888-2 course, full scale: (section length m) entry lane, gap, offset lane, gap, exit lane; 61 m in all
DLC_SECTIONS_M = (12.0, 13.5, 11.0, 12.5, 12.0)


def double_lane_change_path(params: VehicleParams, vehicle_width_m: float | None = None
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Lane-centre path of the ISO 3888-2 obstacle-avoidance course, (x_m, y_m) sampled every 1 cm x lambda_L.

    Widths (w = vehicle width, default 1.2 x the wider track): entry lane 1.1 w + 0.25 m, offset lane w + 1 m,
    exit lane 1.3 w + 0.25 m (at least 3 m); the offset lane's right edge lies 1 m to the left of the entry
    lane's left edge, and the exit lane's right edge is in line with the entry lane's (the margins scale by
    lambda_L). The path moves from the middle of one lane section to the middle of the next on a half cosine
    (25 m and 24.5 m full scale); confined to the 13.5 m gap the same cosine would ask 46 m/s^2 at 80 km/h. It
    is a steering reference, not a cone-clearing line: at the entry lane's end it is 0.48 m off-centre
    (1.8 m wide car), more than the lane's 0.22 m margin."""
    lam = params.scale.length_ratio
    g = params.geometry
    w = vehicle_width_m if vehicle_width_m is not None else 1.2 * max(g.track_front_m, g.track_rear_m)
    w1, w3, w5 = 1.1 * w + 0.25 * lam, w + 1.0 * lam, max(1.3 * w + 0.25 * lam, 3.0 * lam)
    y3 = 0.5 * w1 + 1.0 * lam + 0.5 * w3
    y5 = 0.5 * (w5 - w1)
    ends = np.cumsum(DLC_SECTIONS_M) * lam
    mid1, mid3, mid5 = 0.5 * ends[0], 0.5 * (ends[1] + ends[2]), 0.5 * (ends[3] + ends[4])
    x = np.arange(0.0, ends[-1] + 1e-9, 0.01 * lam)
    y = np.zeros_like(x)
    for (a, b), (ya, yb) in (((mid1, mid3), (0.0, y3)), ((mid3, mid5), (y3, y5))):
        sel = (x >= a) & (x < b)
        y[sel] = ya + (yb - ya) * 0.5 * (1.0 - np.cos(math.pi * (x[sel] - a) / (b - a)))
    y[x >= mid5] = y5
    return x, y


def double_lane_change(params: VehicleParams, speed_mps: float, direction: int = 1,
                       vehicle_width_m: float | None = None, duration_s: float | None = None) -> Maneuver:
    """ISO 3888-2 severe lane change (obstacle avoidance), OPEN LOOP: the standard is a closed-loop test
    (a driver steers through cones, throttle released on entry); this is its steering approximated from the
    course, not a driver. The lane-centre path (double_lane_change_path) has curvature kappa(x); at the
    entry speed u the road-wheel angle is the linear single-track model's steady steer for that curvature,
    delta = (L + K_us u^2) kappa(u t), tabulated every 10 ms (scaled). It leads nothing and corrects
    nothing, so past the linear range the car leaves the path: it gives the car's response to the course's
    steering, not whether it clears the cones. Throttle held until the entry line (0.5 s, scaled), then
    released, as the standard says."""
    ts = _ts(params)
    x, y = double_lane_change_path(params, vehicle_width_m)
    dy = np.gradient(y, x)
    kappa = np.gradient(dy, x) / (1.0 + dy * dy) ** 1.5
    wb = params.geometry.lf_m + params.geometry.lr_m
    gain = wb + understeer_gradient_rad_per_mps2(params) * speed_mps ** 2
    t0 = 0.5 * ts
    t_course = x[-1] / speed_mps
    t = np.arange(0.0, t_course + 1e-12, 0.01 * ts)
    steer = gain * np.interp(t * speed_mps, x, kappa)
    table = tuple(zip((t0 + t).tolist(), steer.tolist()))
    return Maneuver(name="double-lane-change", kind="table", speed_mps=speed_mps, direction=direction,
                    start_s=t0, steer_table=table,
                    duration_s=duration_s if duration_s is not None else t0 + t_course + 1.5 * ts,
                    cruise_gain_per_s=2.0 / ts)


CSV_HEADER = ("t_s", "steer_rad")


def steering_from_csv(path: str | Path, params: VehicleParams, speed_mps: float, direction: int = 1,
                      duration_s: float | None = None) -> Maneuver:
    """A road-wheel-angle profile from a CSV file: header `t_s,steer_rad`, then one row per breakpoint,
    times (s since the maneuver's start, >= 0) strictly increasing, angles (rad, > 0 left, |angle| <= pi/2)
    linearly interpolated; blank lines are skipped. Before the first time the car holds its entry speed at
    the first angle, then the throttle is released; after the last time the last angle is held. The run
    lasts to the last time (or duration_s). A bad line is a one-line ManeuverError naming the file, the
    line number, the value and what was expected."""
    path = Path(path)
    try:
        csv_table = read_table(path, CSV_HEADER, exact=True, min_rows=2,
                               what=f"a steering profile: a CSV file {','.join(CSV_HEADER)}")
        table: list[tuple[float, float]] = []
        for row in csv_table.rows:
            t, a = (csv_table.number(row, name) for name in CSV_HEADER)
            where = f"{path}: line {row.line}, column"
            if not table and t < 0:
                raise ManeuverError(f"{where} 't_s': {t:g}; expected >= 0 (s since the maneuver's start)")
            if table and t <= table[-1][0]:
                raise ManeuverError(f"{where} 't_s': {t:g}; expected more than the previous row's {table[-1][0]:g} "
                                    f"(times must increase)")
            if abs(a) > math.pi / 2:
                raise ManeuverError(f"{where} 'steer_rad': {a:g}; expected a road-wheel angle within +-pi/2")
            table.append((t, a))
    except CsvError as exc:  # a profile that cannot be read is a maneuver that cannot be built
        raise ManeuverError(str(exc)) from None
    ts = _ts(params)
    return Maneuver(name=path.stem, kind="table", speed_mps=speed_mps, direction=direction,
                    start_s=table[0][0], steer_table=tuple(table),
                    duration_s=duration_s if duration_s is not None else table[-1][0],
                    cruise_gain_per_s=2.0 / ts)


def is_csv(name_or_path: str) -> bool:
    return str(name_or_path).lower().endswith(".csv")
