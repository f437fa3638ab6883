"""Re-simulation of a measured run on the 8-DOF model, with the measured inputs.

The road-wheel angle is the measured one (STEER_MEAS), interpolated linearly; the brake torques
are the commanded duties (BRAKE_CMD, held between frames) through the car's PWM map, then through
the model's brake actuator (lag, rate limit, saturation, delay); the entry speed comes from the
wheel speeds. The throttle is not modelled (the car coasts after the first steer, as the NHTSA
maneuvers prescribe). Against a full-size reference the model's parameters are the reference
car's, Froude-scaled down to this car (sim.scale_params with the car's [scale] block), so the
comparison stays on the car's time axis.

The same rules drive the rig's live twin (rig.hil.twin): `trace_inputs` reads a run's inputs from its
trace.arrow columns (steer_meas_rad, brake_duty_*, wheel speeds) instead of its frames, and the twin
advances the same grid (`grid_between`), the same input shaping (`steer_on`, `brake_torque_on`) and
the same model run (sim.InputRun, which sim.simulate_inputs is) piece by piece as batches arrive;
tests/rig/hil/test_twin.py checks that the twin's series in run.rrd equal `resimulate_inputs` of the trace.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import sim

from .inputs import (Inputs, brake_torque_on, entry_speed_mps, fill_forward, grid_between, steer_on,  # noqa: F401
                     trace_inputs)
from .measured import CHANNELS, Measured

REFERENCES = ("car", "full-scale")


@dataclass(frozen=True)
class Simulated:
    """The re-simulation and its channels, as functions of time one can sample on any grid."""

    params: sim.VehicleParams
    reference: str
    result: sim.Result
    t_s: np.ndarray
    series: dict[str, np.ndarray]  # channel -> values on t_s

    def sample(self, channel: str, t_s: np.ndarray, offset_s: float = 0.0) -> np.ndarray:
        """The channel at times t_s, the simulation moved later by offset_s (held at its ends)."""
        return np.interp(np.asarray(t_s) - offset_s, self.t_s, self.series[channel])


def model_params(car: sim.VehicleParams, reference: str = "car") -> sim.VehicleParams:
    """The parameters the model runs with: the car's own, or its full-size reference scaled to it."""
    if reference == "car":
        return car
    if reference != "full-scale":
        raise ValueError(f"reference {reference!r}; expected one of {', '.join(REFERENCES)}")
    s = car.scale
    if s.reference == "self" or s.length_ratio == 1.0:
        raise ValueError(f"car {car.name} names no full-size reference in its [scale] block "
                         f"(reference = {s.reference!r}, length_ratio = {s.length_ratio})")
    full = sim.load_car(s.reference)
    scaled = sim.scale_params(full, s.length_ratio, s.mass_ratio, name=f"{full.name}-scaled-to-{car.name}")
    return scaled


def input_grid(measured: Measured, dt_s: float) -> np.ndarray:
    """The uniform grid the model is driven on, over the analysis window."""
    return grid_between(measured.t_start_s, measured.t_end_s, dt_s)


def resimulate_inputs(model: sim.VehicleParams, inputs: Inputs, t_start_s: float, t_end_s: float,
                      reference: str = "car") -> Simulated:
    """Run the model on `inputs` over t_start_s..t_end_s (the grid at the model's step)."""
    dt = model.integration.max_step_s
    grid = grid_between(t_start_s, t_end_s, dt)
    steer = steer_on(grid, inputs.steer_t_s, inputs.steer_rad)
    brake = brake_torque_on(grid, inputs.brake_t_s, inputs.brake_torque_cmd_Nm)
    res = sim.simulate_inputs(model, grid, steer, inputs.speed0_mps, brake_torque_Nm=brake, through_actuator=True,
                              dt_s=dt)
    series = {name: res[name] for name in CHANNELS if name != "ltr_est"}
    series["ltr_est"] = sim.ltr_estimate(model, res["ay_mps2"], res["roll_rad"])
    return Simulated(model, reference, res, res.t_s, series)


def resimulate(car: sim.VehicleParams, measured: Measured, reference: str = "car",
               params: sim.VehicleParams | None = None) -> Simulated:
    """Run the model with the measured inputs; `params` overrides the model parameters (identification)."""
    model = params if params is not None else model_params(car, reference)
    return resimulate_inputs(model, measured.inputs, measured.t_start_s, measured.t_end_s, reference)
