"""Froude similitude (spec 8): scale a car and its maneuvers, and compare Pi groups.

Each numeric parameter field carries its (L, M, T) dimension; under Froude scaling with
length ratio lambda_L and mass ratio lambda_m the time ratio is sqrt(lambda_L), so a field
scales by lambda_L**a * lambda_m**b * lambda_L**(c/2).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace
from typing import Any

from .maneuvers import Maneuver
from .params import G_MPS2, ScaleParams, VehicleParams


def factor(dim: tuple[float, float, float], length_ratio: float, mass_ratio: float) -> float:
    a, b, c = dim
    return length_ratio ** a * mass_ratio ** b * math.sqrt(length_ratio) ** c  # type: ignore[no-any-return]  # float ** float is Any in typeshed


def _scale_section(section: Any, length_ratio: float, mass_ratio: float) -> Any:
    changes: dict[str, float] = {}
    for f in dataclasses.fields(section):
        dim = f.metadata.get("dim")
        if dim is not None and any(dim):
            changes[f.name] = getattr(section, f.name) * factor(dim, length_ratio, mass_ratio)
    return replace(section, **changes)


def scale_params(params: VehicleParams, length_ratio: float, mass_ratio: float,
                 name: str | None = None) -> VehicleParams:
    """The Froude-similar car at lambda_L = length_ratio, lambda_m = mass_ratio."""
    if not (length_ratio > 0 and mass_ratio > 0):
        raise ValueError("length_ratio and mass_ratio must be positive")
    sections = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, ScaleParams):
            sections[f.name] = _scale_section(value, length_ratio, mass_ratio)
    s = params.scale
    scale = ScaleParams(reference=s.reference if s.reference != "self" else params.name,
                        length_ratio=s.length_ratio * length_ratio, mass_ratio=s.mass_ratio * mass_ratio)
    return replace(params, name=name or f"{params.name}-x{length_ratio:g}", scale=scale,
                   description=f"Froude-scaled {params.name} (lambda_L={length_ratio:g}, "
                               f"lambda_m={mass_ratio:.6g})", **sections)


def scale_maneuver(maneuver: Maneuver, length_ratio: float) -> Maneuver:
    """The same maneuver on a car lambda_L times the size: times x sqrt, rates / sqrt, angles kept."""
    ts = math.sqrt(length_ratio)
    return replace(maneuver, speed_mps=maneuver.speed_mps * ts, duration_s=maneuver.duration_s * ts,
                   start_s=maneuver.start_s * ts, rate_radps=maneuver.rate_radps / ts,
                   trigger_roll_rate_radps=maneuver.trigger_roll_rate_radps / ts,
                   dwell_s=maneuver.dwell_s * ts, hold_s=maneuver.hold_s * ts,
                   return_s=maneuver.return_s * ts, cruise_gain_per_s=maneuver.cruise_gain_per_s / ts,
                   steer_table=tuple((t * ts, a) for t, a in maneuver.steer_table),
                   brake_program=tuple((on * ts, off * ts, d) for on, off, d in maneuver.brake_program))


def full_scale_speed_mps(params: VehicleParams, speed_mps: float) -> float:
    """The full-size target's speed equivalent to speed_mps on this car."""
    return speed_mps / params.scale.time_ratio


def car_speed_mps(params: VehicleParams, full_scale_speed_mps_: float) -> float:
    """This car's speed equivalent to a full-size target speed."""
    return full_scale_speed_mps_ * params.scale.time_ratio


def pi_groups(p: VehicleParams) -> dict[str, float]:
    """Dimensionless groups of the 8-DOF model (spec 8.2), referenced to L, m, g."""
    g, m = p.geometry, p.mass.total_kg
    L = g.wheelbase_m
    t = p.tire
    return {
        "lf/L": g.lf_m / L,
        "t/L": g.track_mean_m / L,
        "h_cg/L": g.cg_height_m / L,
        "h/L": g.sprung_cg_above_roll_axis_m / L,
        "h_R/L": g.roll_axis_height_m / L,
        "R_w/L": p.wheel.radius_m / L,
        "m_s/m": p.mass.sprung_kg / m,
        "I_z/(m L^2)": p.inertia.yaw_kgm2 / (m * L * L),
        "I_xs/(m_s L^2)": p.inertia.roll_sprung_kgm2 / (p.mass.sprung_kg * L * L),
        "I_w/(m R_w^2)": p.wheel.inertia_kgm2 / (m * p.wheel.radius_m ** 2),
        "K_phi/(m g L)": p.suspension.roll_stiffness_Nm_per_rad / (m * G_MPS2 * L),
        "C_phi/(m L sqrt(g L))": p.suspension.roll_damping_Nms_per_rad / (m * L * math.sqrt(G_MPS2 * L)),
        "C_alpha_f/(m g)": t.cornering_stiffness_front_N_per_rad / (m * G_MPS2),
        "C_alpha_r/(m g)": t.cornering_stiffness_rear_N_per_rad / (m * G_MPS2),
        "C_x_f/(m g)": t.longitudinal_stiffness_front_N / (m * G_MPS2),
        "C_x_r/(m g)": t.longitudinal_stiffness_rear_N / (m * G_MPS2),
        "mu": t.mu,
        "T_b_max/(m g R_w)": p.brake.torque_max_front_Nm / (m * G_MPS2 * p.wheel.radius_m),
        "tau_b sqrt(g/L)": p.brake.time_constant_s * math.sqrt(G_MPS2 / L),
        "SSF": p.ssf,
    }


@dataclass(frozen=True)
class PiComparison:
    group: str
    car: float
    target: float
    matches: bool

    @property
    def ratio(self) -> float:
        return self.car / self.target if self.target else math.inf if self.car else 1.0


def compare_pi_groups(car: VehicleParams, target: VehicleParams, rel_tol: float = 0.05,
                      abs_tol: float = 1e-3) -> list[PiComparison]:
    """Each Pi group of car against target; `matches` within rel_tol (or abs_tol near zero)."""
    a, b = pi_groups(car), pi_groups(target)
    return [PiComparison(k, a[k], b[k], math.isclose(a[k], b[k], rel_tol=rel_tol, abs_tol=abs_tol))
            for k in a]


def mismatched_groups(car: VehicleParams, target: VehicleParams, rel_tol: float = 0.05) -> list[str]:
    return [c.group for c in compare_pi_groups(car, target, rel_tol) if not c.matches]


def froude_number(speed_mps: float, params: VehicleParams) -> float:
    return speed_mps ** 2 / (G_MPS2 * params.geometry.wheelbase_m)
