"""Rollover indices (spec 5): LTR from normal forces, the a_y/roll LTR estimate, SSF."""
from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from .params import G_MPS2, VehicleParams


def ltr_from_normal_forces(fz_N: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(overall, front, rear) LTR from per-wheel loads (..., 4) in fl, fr, rl, rr order; > 0: right loaded."""
    fz = np.asarray(fz_N, float)
    fl, fr, rl, rr = fz[..., 0], fz[..., 1], fz[..., 2], fz[..., 3]
    overall = (fr + rr - fl - rl) / (fl + fr + rl + rr)
    return overall, (fr - fl) / (fr + fl), (rr - rl) / (rr + rl)


def ltr_estimate(params: VehicleParams, ay_mps2: npt.ArrayLike, roll_rad: npt.ArrayLike) -> Any:
    """Spec 5.2 LTR estimate from lateral acceleration and roll, with the unsprung term."""
    g = params.geometry
    m, ms = params.mass.total_kg, params.mass.sprung_kg
    h, h_r = g.sprung_cg_above_roll_axis_m, g.roll_axis_height_m
    mu = params.mass.unsprung_front_kg * g.unsprung_cg_height_front_m \
        + params.mass.unsprung_rear_kg * g.unsprung_cg_height_rear_m
    ay = np.asarray(ay_mps2, float)
    roll = np.asarray(roll_rad, float)
    lw = g.track_mean_m
    return 2.0 / (m * lw) * (ms * ((h_r + h * np.cos(roll)) * ay / G_MPS2 + h * np.sin(roll)) + mu * ay / G_MPS2)


def static_stability_factor(params: VehicleParams) -> float:
    return params.ssf
