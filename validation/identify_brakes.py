"""The brake actuator's pure delay and map gain as fittable quantities: the model's inputs for a trial car.

The model's brake actuator (sim.BrakeActuator) delays the command by a whole number of integration steps
(a ring of round(delay_s / dt_s) entries): as a function of the delay the simulated series move in
steps of dt_s (0.32 ms on scale10), and a finite-difference Jacobian sees zero or a jump. A fit therefore
runs the actuator without its ring and shifts the commanded torque instead: each grid point gets the mean
of the commanded (held) torque over the step it drives, delay_s earlier: the command as the continuous-time
actuator sees it (a mix of two commands in the step in which one changes), continuous in the delay.
The gain (the map's scale factor) enters through the trial car's own PWM map: the commanded duties
(BRAKE_CMD) are turned into torques by the trial car, not by the nominal one the run was measured with.

Both rules are the one place a fit (validation.identify) and the experiment design (validation.design)
turn a trial car and a run's inputs into the model's input series.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

import sim

from .inputs import Inputs, grid_between


def held_integral(t_s: np.ndarray, values: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """The integral from -inf to each of at_s of the signal held from each t_s[k] at values[k] (0 before the
    first): exact, piecewise linear between the breakpoints. values (n,) or (n, m); returns (len(at_s), m)."""
    t = np.asarray(t_s, float)
    v = np.asarray(values, float).reshape(t.size, -1)
    span = max(float(np.max(at_s)) - float(t[-1]), 0.0) + 1.0
    knots = np.concatenate([t, [t[-1] + span]])
    cum = np.vstack([np.zeros((1, v.shape[1])), np.cumsum(v * np.diff(knots)[:, None], axis=0)])
    return np.stack([np.interp(at_s, knots, cum[:, j], left=0.0) for j in range(v.shape[1])], axis=1)


def shifted_torque(grid: np.ndarray, t_s: np.ndarray, torque_Nm: np.ndarray, delay_s: float,
                   dt_s: float) -> np.ndarray:
    """The held command delayed by delay_s on `grid`: at each point g the mean over [g - delay, g - delay + dt],
    what the delayed command is over the model's step from g to g + dt (continuous in delay_s; see the module
    docstring). (len(grid), 4)."""
    hi = held_integral(t_s, torque_Nm, grid - delay_s + dt_s)
    lo = held_integral(t_s, torque_Nm, grid - delay_s)
    return np.ascontiguousarray((hi - lo) / dt_s)


def brake_inputs(params: sim.VehicleParams, inputs: Inputs, t_start_s: float, t_end_s: float,
                 gain: bool, delay: bool) -> tuple[sim.VehicleParams, Inputs]:
    """The car and inputs a re-simulation runs with when the brake map's gain and/or the delay are fitted:
    the torques from the duties through `params`' map (gain); the delay moved from the actuator's ring
    into a continuous shift of the command on the model's grid (delay)."""
    torque = params.brake.duty_to_torque_Nm(inputs.brake_duty) if gain or delay else inputs.brake_torque_cmd_Nm
    if not delay:
        return params, replace(inputs, brake_torque_cmd_Nm=torque)
    dt = params.integration.max_step_s
    grid = grid_between(t_start_s, t_end_s, dt)
    shifted = shifted_torque(grid, inputs.brake_t_s, torque, params.brake.delay_s, dt)
    model = replace(params, brake=replace(params.brake, delay_s=0.0))
    return model, replace(inputs, brake_t_s=grid, brake_duty=np.zeros((grid.size, 4)), brake_torque_cmd_Nm=shifted)
