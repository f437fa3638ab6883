"""What drove the car in a run, and the rules that put it on the model's grid: one module for the
re-simulation (validation.resim, inputs decoded from the frames) and the rig's live twin (rig.hil.twin,
inputs from the trace batches as they arrive). numpy and sim only (no scipy, no cantools), so the
record writer process that runs the twin imports it in ~1 s, the model's own import.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import sim


@dataclass(frozen=True)
class Inputs:
    """What drove the car: measured road-wheel angle and commanded brake duty and torque."""

    steer_t_s: np.ndarray
    steer_rad: np.ndarray
    brake_t_s: np.ndarray
    brake_duty: np.ndarray  # (n, 4)
    brake_torque_cmd_Nm: np.ndarray  # (n, 4), through the car's PWM map
    speed0_mps: float  # entry speed at t_start_s, from the wheel speeds


def grid_between(t_start_s: float, t_end_s: float, dt_s: float, first: int = 0) -> np.ndarray:
    """The uniform grid t_start_s + k dt_s for k = first, ... while <= t_end_s (to 1e-9 of a step)."""
    n = int(np.floor((t_end_s - t_start_s) / dt_s + 1e-9)) + 1
    return t_start_s + np.arange(first, max(n, first)) * dt_s


def steer_on(grid: np.ndarray, t_s: np.ndarray, steer_rad: np.ndarray) -> np.ndarray:
    """The measured road-wheel angle, linear between samples (held at the ends)."""
    return np.interp(grid, t_s, steer_rad)


def brake_torque_on(grid: np.ndarray, t_s: np.ndarray, torque_Nm: np.ndarray) -> np.ndarray:
    """Commanded torque held from each BRAKE_CMD frame to the next (zero before the first)."""
    idx = np.searchsorted(t_s, grid, side="right") - 1
    out = torque_Nm[np.clip(idx, 0, len(t_s) - 1)].copy()
    out[idx < 0] = 0.0
    return np.ascontiguousarray(out)


def fill_forward(values: np.ndarray, before: float = 0.0) -> np.ndarray:
    """NaN (no frame yet, or a tick without one) replaced by the last finite value; `before` until the first."""
    values = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(values)
    if ok.all():
        return values
    idx = np.where(ok, np.arange(values.size), -1)
    np.maximum.accumulate(idx, out=idx)
    return np.where(idx >= 0, values[np.maximum(idx, 0)], before)


def entry_speed_mps(params: sim.VehicleParams, wheel_speed_radps: np.ndarray) -> float:
    """The entry speed from one sample of the four wheel speeds (mean times the wheel radius)."""
    return float(np.mean(wheel_speed_radps)) * params.wheel.radius_m


def trace_inputs(params: sim.VehicleParams, t_s: np.ndarray, steer_meas_rad: np.ndarray, brake_duty: np.ndarray,
                 wheel_speed_radps: np.ndarray) -> Inputs:
    """A run's inputs as its trace recorded them, from its first row: the measured road-wheel angle (NaN
    held from the last sample), the commanded duties through the car's PWM map, the entry speed from
    the first row's wheel speeds. Rows are ticks of the maneuver (t_s finite), (n,) and (n, 4)."""
    brake_duty = np.asarray(brake_duty, dtype=np.float64)
    return Inputs(np.asarray(t_s, np.float64), fill_forward(steer_meas_rad), np.asarray(t_s, np.float64), brake_duty,
                  params.brake.duty_to_torque_Nm(brake_duty), entry_speed_mps(params, wheel_speed_radps[0]))
