"""Whole runs of the 8-DOF model: maneuver-driven, input-driven, and parallel batches."""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from . import kernel as K
from .maneuvers import Maneuver
from .params import WHEELS, VehicleParams

_WHEEL_COLS = [
    ("wheel_speed_{w}_radps", K.REC_X + K.OM, "rad/s"),
    ("brake_torque_{w}_Nm", K.REC_TB, "N*m"),
    ("drive_torque_{w}_Nm", K.REC_TD, "N*m"),
    ("normal_force_{w}_N", K.REC_AUX + K.A_FZ, "N"),
    ("tire_fx_{w}_N", K.REC_AUX + K.A_FXW, "N"),
    ("tire_fy_{w}_N", K.REC_AUX + K.A_FYW, "N"),
    ("slip_ratio_{w}", K.REC_AUX + K.A_SIG, "1"),
    ("slip_angle_{w}_rad", K.REC_AUX + K.A_TANA, "rad"),
    ("wheel_lifted_{w}", K.REC_AUX + K.A_LIFT, "1"),
]
_SCALAR_COLS = [
    ("t_s", K.REC_T, "s"), ("speed_mps", K.REC_X + K.U, "m/s"),
    ("lateral_velocity_mps", K.REC_X + K.V, "m/s"), ("yaw_rate_radps", K.REC_X + K.R, "rad/s"),
    ("roll_rad", K.REC_X + K.PHI, "rad"), ("roll_rate_radps", K.REC_X + K.PR, "rad/s"),
    ("x_m", K.REC_X + K.XE, "m"), ("y_m", K.REC_X + K.YE, "m"), ("yaw_rad", K.REC_X + K.PSI, "rad"),
    ("steer_rad", K.REC_DELTA, "rad"),
    ("ax_mps2", K.REC_AUX + K.A_AXCG, "m/s^2"), ("ay_mps2", K.REC_AUX + K.A_AYCG, "m/s^2"),
    ("ltr", K.REC_AUX + K.A_LTR, "1"), ("ltr_front", K.REC_AUX + K.A_LTRF, "1"),
    ("ltr_rear", K.REC_AUX + K.A_LTRR, "1"),
]
SIGNALS: dict[str, tuple[int, str]] = {name: (col, unit) for name, col, unit in _SCALAR_COLS}
for _name, _col, _unit in _WHEEL_COLS:
    for _i, _w in enumerate(WHEELS):
        SIGNALS[_name.format(w=_w)] = (_col + _i, _unit)


@dataclass(frozen=True)
class Result:
    """Named, unit-labelled time series of one run, with its peaks."""
    params: VehicleParams
    maneuver: Maneuver | None
    dt_s: float
    data: np.ndarray              # (n_samples, kernel.NREC)
    peak_values: np.ndarray       # kernel.NPK

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.data[:, SIGNALS[name][0]]
        except KeyError:
            raise KeyError(f"no signal {name!r}; signals are {', '.join(SIGNALS)}") from None

    @property
    def t_s(self) -> np.ndarray:
        return self["t_s"]

    @property
    def units(self) -> dict[str, str]:
        return {name: unit for name, (_, unit) in SIGNALS.items()}

    def wheel(self, pattern: str) -> np.ndarray:
        """(n, 4) array of a per-wheel signal, e.g. wheel("normal_force_{w}_N")."""
        return np.stack([self[pattern.format(w=w)] for w in WHEELS], axis=1)

    @property
    def wheel_lift_time_s(self) -> float:
        return float(self.peak_values[K.PK_LIFT1])

    @property
    def two_wheel_lift_time_s(self) -> float:
        return float(self.peak_values[K.PK_LIFT2])

    def peaks(self) -> dict[str, float | bool | None]:
        return peaks_dict(self.peak_values, self.maneuver.speed_mps if self.maneuver else self["speed_mps"][0])

    def to_csv(self, path: str | Path) -> None:
        names = list(SIGNALS)
        cols = [SIGNALS[n][0] for n in names]
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            w.writerows(np.round(self.data[:, cols], 9).tolist())

    def peaks_to_json(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        doc = {"car": self.params.name, "maneuver": self.maneuver.name if self.maneuver else None,
               "dt_s": self.dt_s, "peaks": self.peaks(), **(extra or {})}
        Path(path).write_text(json.dumps(doc, indent=2, allow_nan=False, default=_json_default) + "\n")


def _json_default(obj: object) -> Any:
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    raise TypeError(type(obj).__name__)


def peaks_dict(pk: np.ndarray, speed0_mps: float) -> dict[str, float | bool | None]:
    """Peak figures of a run from the kernel's peaks vector (SI units; None where absent)."""
    def opt(v: float) -> float | None:
        return None if math.isnan(v) else float(v)
    return {
        "peak_roll_rad": float(pk[K.PK_PHI]), "peak_roll_rate_radps": float(pk[K.PK_P]),
        "peak_ay_mps2": float(pk[K.PK_AY]), "peak_yaw_rate_radps": float(pk[K.PK_R]),
        "peak_abs_ltr": float(pk[K.PK_LTR]),
        "wheel_lift": not math.isnan(pk[K.PK_LIFT1]), "wheel_lift_time_s": opt(pk[K.PK_LIFT1]),
        "two_wheel_lift": not math.isnan(pk[K.PK_LIFT2]), "two_wheel_lift_time_s": opt(pk[K.PK_LIFT2]),
        "speed_end_mps": float(pk[K.PK_UEND]), "speed_lost_mps": float(speed0_mps - pk[K.PK_UEND]),
        "countersteer_time_s": opt(pk[K.PK_TCS]), "end_time_s": float(pk[K.PK_TEND]),
    }


def _steps(duration_s: float, dt_s: float) -> int:
    return int(round(duration_s / dt_s)) + 1


def simulate(params: VehicleParams, maneuver: Maneuver, dt_s: float | None = None,
             stop_at_two_wheel_lift: bool = True, until_ay_mps2: float | None = None,
             brake_command_Nm: np.ndarray | None = None) -> Result:
    """Run a maneuver open loop (or with a brake-command schedule, one row per step).

    A maneuver's brake program (Maneuver.brake_program) is commanded through the car's PWM map when no
    schedule is given. until_ay_mps2 ends the run early once |a_y| passes it (used by the SIS).
    """
    dt = float(dt_s if dt_s is not None else params.integration.max_step_s)
    if dt > params.integration.max_step_s * (1 + 1e-9):
        raise ValueError(f"dt_s {dt} exceeds the car's stable step {params.integration.max_step_s}")
    n = _steps(maneuver.duration_s, dt)
    if brake_command_Nm is None and maneuver.brake_program:
        duty = maneuver.brake_duty(np.arange(n) * dt)
        brake_command_Nm = np.array([params.brake.duty_to_torque_Nm(np.full(4, d)) for d in duty])
    brake = np.zeros((0, 4)) if brake_command_Nm is None else np.ascontiguousarray(brake_command_Nm, float)
    if brake.shape[0] not in (0, n):
        raise ValueError(f"brake_command_Nm needs {n} rows (one per step), got {brake.shape[0]}")
    x0 = _initial_state(params, maneuver.speed_mps)
    P = K.pack_params(params)
    if until_ay_mps2 is not None:
        n = _steps_until_ay(P, maneuver, x0, dt, n, until_ay_mps2)
        brake = brake[:n] if brake.shape[0] else brake
    rec = np.zeros((n, K.NREC))
    pk = np.zeros(K.NPK)
    k_rec, _ = K.run_one(P, maneuver.pack(), x0, dt, n, np.zeros(0), brake, np.zeros((0, 4)),
                         True, rec, 1, pk, stop_at_two_wheel_lift)
    return Result(params, maneuver, dt, _angles(rec[:k_rec]), pk)


def _angles(rec: np.ndarray) -> np.ndarray:
    """The kernel records tan(slip angle); the series carry the angle."""
    cols = slice(K.REC_AUX + K.A_TANA, K.REC_AUX + K.A_TANA + 4)
    rec[:, cols] = np.arctan(rec[:, cols])
    return rec


def _steps_until_ay(P: np.ndarray, maneuver: Maneuver, x0: np.ndarray, dt: float, n: int,
                    ay_limit: float) -> int:
    rec = np.zeros((n, K.NREC))
    pk = np.zeros(K.NPK)
    k_rec, _ = K.run_one(P, maneuver.pack(), x0, dt, n, np.zeros(0), np.zeros((0, 4)),
                         np.zeros((0, 4)), True, rec, 1, pk, False)
    over = np.flatnonzero(np.abs(rec[:k_rec, K.REC_AUX + K.A_AYCG]) > ay_limit)
    return int(over[0]) + 1 if over.size else n


def _initial_state(params: VehicleParams, speed_mps: float) -> np.ndarray:
    x = np.zeros(K.NX)
    x[K.U] = speed_mps
    x[K.OM:K.OM + 4] = speed_mps / params.wheel.radius_m
    return x


def simulate_inputs(params: VehicleParams, t_s: np.ndarray, steer_rad: np.ndarray, speed0_mps: float,
                    brake_torque_Nm: np.ndarray | None = None, drive_torque_Nm: np.ndarray | None = None,
                    through_actuator: bool = False, dt_s: float | None = None) -> Result:
    """Re-simulate measured inputs (road-wheel angle, per-wheel brake torques) from speed0_mps.

    Inputs are interpolated onto a uniform grid no coarser than the car's stable step.
    through_actuator passes the torques through the brake actuator model (commanded torques);
    otherwise they are applied as delivered torques. One InputRun advanced over the whole grid.
    """
    t_s = np.asarray(t_s, float)
    if t_s.ndim != 1 or t_s.size < 2 or np.any(np.diff(t_s) <= 0):
        raise ValueError("t_s must be an increasing 1-D array of at least two samples")
    dt = float(dt_s if dt_s is not None else params.integration.max_step_s)
    grid = t_s[0] + np.arange(_steps(t_s[-1] - t_s[0], dt)) * dt
    grid = grid[grid <= t_s[-1] + 1e-12]

    def resample(a: npt.ArrayLike, name: str) -> np.ndarray:
        a = np.asarray(a, float)
        if a.shape[0] != t_s.size:
            raise ValueError(f"{name} has {a.shape[0]} samples, t_s has {t_s.size}")
        if a.ndim == 1:
            return np.interp(grid, t_s, a)  # type: ignore[no-any-return]  # np.interp is Any
        return np.ascontiguousarray(np.stack([np.interp(grid, t_s, a[:, i]) for i in range(a.shape[1])], 1))

    steer = resample(steer_rad, "steer_rad")
    brake = resample(brake_torque_Nm, "brake_torque_Nm") if brake_torque_Nm is not None else None
    drive = resample(drive_torque_Nm, "drive_torque_Nm") if drive_torque_Nm is not None else None
    man = Maneuver(name="prescribed", kind="prescribed", speed_mps=float(speed0_mps),
                   duration_s=float(grid[-1] - grid[0]) or dt)
    run = InputRun(params, speed0_mps, dt, through_actuator=through_actuator, t0_s=float(grid[0]))
    rec, pk = run.advance(steer, brake, drive)
    return Result(params, man, dt, rec, pk)


class InputRun:
    """simulate_inputs in pieces, for a model that runs alongside a measurement (rig.hil.twin).

    Each `advance` runs the kernel's prescribed-input path (run_one) over the next samples of the uniform
    grid, from the state the previous piece ended in; the brake actuator's state (lag, rate limit,
    delay ring) is carried too (kernel.brake_series, run_one's own actuator step, then run_one applies
    the delivered torques). So n pieces give the same samples as one call, bit for bit
    (tests/sim/test_sim_model.py: test_input_run_in_pieces_equals_one_run)."""

    def __init__(self, params: VehicleParams, speed0_mps: float, dt_s: float | None = None, *,
                 through_actuator: bool = True, t0_s: float = 0.0):
        self.params = params
        self.dt_s = float(dt_s if dt_s is not None else params.integration.max_step_s)
        self.t0_s = float(t0_s)
        self.through_actuator = bool(through_actuator)
        self.steps = 0  # samples advanced so far
        self._P = K.pack_params(params)
        self._Mp = Maneuver(name="prescribed", kind="prescribed", speed_mps=float(speed0_mps),
                            duration_s=self.dt_s).pack()
        self.x = _initial_state(params, float(speed0_mps))
        self._tb = np.zeros(4)
        self._ring = np.zeros((int(round(self._P[K.DELAYB] / self.dt_s)), 4))
        self._ring_pos = np.zeros(1, np.int64)
        self._tmax = np.array([self._P[K.TBMF], self._P[K.TBMF], self._P[K.TBMR], self._P[K.TBMR]])

    def advance(self, steer_rad: np.ndarray, brake_torque_Nm: np.ndarray | None = None,
                drive_torque_Nm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The next len(steer_rad) grid samples: (records (n, kernel.NREC), the piece's peaks (kernel.NPK)).

        Row k is the state at grid time t0_s + (steps + k) dt_s and the outputs there (run_one's layout)."""
        steer = np.ascontiguousarray(steer_rad, dtype=np.float64)
        n = steer.shape[0]
        brake = np.zeros((n, 4)) if brake_torque_Nm is None else np.ascontiguousarray(brake_torque_Nm, np.float64)
        drive = np.zeros((0, 4)) if drive_torque_Nm is None else np.ascontiguousarray(drive_torque_Nm, np.float64)
        if brake.shape != (n, 4) or drive.shape[0] not in (0, n):
            raise ValueError(f"brake and drive torques need ({n}, 4) rows, got {brake.shape} and {drive.shape}")
        rec = np.zeros((n, K.NREC))
        pk = np.zeros(K.NPK)
        if n == 0:
            return rec, pk
        if self.through_actuator:
            delivered = np.empty((n, 4))
            K.brake_series(brake, self._tb, self._ring, self._ring_pos, self._tmax, self._P[K.TAUB],
                           self._P[K.RATEB], self.dt_s, delivered)
            brake = delivered
        k_rec, x = K.run_one(self._P, self._Mp, self.x, self.dt_s, n, steer, brake, drive, False, rec, 1, pk, False)
        self.x = x
        rec = _angles(rec[:k_rec])
        rec[:, K.REC_T] = self.t0_s + (self.steps + np.arange(k_rec)) * self.dt_s
        self.steps += k_rec
        return rec, pk


def simulate_batch(variants: list[VehicleParams], maneuver: Maneuver, dt_s: float | None = None,
                   stop_at_two_wheel_lift: bool = True) -> list[dict[str, float | bool | None]]:
    """Peaks of one maneuver over many parameter variants, run in parallel on all cores."""
    if not variants:
        return []
    dt = float(dt_s if dt_s is not None else min(v.integration.max_step_s for v in variants))
    Pmat, x0 = pack_batch(variants, maneuver.speed_mps)
    pk = np.zeros((len(variants), K.NPK))
    K.run_batch(Pmat, maneuver.pack(), x0, dt, _steps(maneuver.duration_s, dt), pk, stop_at_two_wheel_lift)
    return [peaks_dict(row, maneuver.speed_mps) for row in pk]


def pack_batch(variants: list[VehicleParams], speed_mps: float) -> tuple[np.ndarray, np.ndarray]:
    Pmat = np.stack([K.pack_params(v) for v in variants])
    x0 = np.stack([_initial_state(v, speed_mps) for v in variants])
    return Pmat, x0
