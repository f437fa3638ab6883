"""The threshold PID on |LTR| of pid_ltr.py in the compiled form: one numba function, run inside the batched SIL.

The same rule as examples/controllers/pid_ltr.py (and the built-in `pid-ltr`, rig.control.pid): the error is
|LTR| above a threshold, the derivative acts on the filtered measurement, the integral stops while the
output is saturated and bleeds away below the threshold, and restarts when the outer side changes. Written
as rig.control.interface.CompiledController: `pid_update` is the law, `packed_params` and `initial_state`
its constants and memory. `rig sil` and `rig run` call pid_update through the mixin's update(); the batched
SIL (Monte Carlo, campaigns) runs it inside its compiled kernel. It gives the built-in pid-ltr's peaks
(tests/rig/control/test_compiled_controller.py).

    rig sil --car scale10 --controller examples/controllers/pid_ltr_compiled.py:PidLtrCompiled

Settings: those of pid_ltr.py (kp, ki, kd, threshold, derivative_filter_n, integral_bleed_tau_s, rear_share).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from rig.control.interface import CE_LTR, CompiledController, setting, settings



@dataclass(frozen=True)
class PidLtrSettings:   # those of pid_ltr.py
    kp: float | None = setting(None, 0.0, 1e9, "N·m", "per unit LTR")
    ki: float | None = setting(None, 0.0, 1e9, "N·m/s", "per unit LTR")
    kd: float | None = setting(None, 0.0, 1e9, "N·m s", "per unit LTR")
    threshold: float = setting(0.5, 0.0, 1.0, "", "the |LTR| at which braking starts")
    derivative_filter_n: float = setting(10.0, 1.0, 100.0, "", "the derivative filter's N")
    integral_bleed_tau_s: float | None = setting(None, 1e-4, 10.0, "s", "how fast the integral bleeds away")
    rear_share: float = setting(0.5, 0.0, 1.0, "", "outer-rear share of the outer-front torque")


# the shipped SUV gains (rig/control/defaults.toml), moved to other cars by similitude
_SUV = {"kp": 2.0e4, "ki": 2.0e4, "kd": 300.0, "integral_bleed_tau_s": 0.1}

# params columns
KP, KI, KD, THRESHOLD, TAU_D, BLEED_S, REAR_SHARE, T_MAX = range(8)
# state columns
INTEGRAL, RATE, LAST, SIDE = range(4)


@njit(cache=True)
def pid_update(params, state, est, dt_s, torque_out):
    x = est[CE_LTR]
    side = 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0
    if side != state[SIDE]:                      # the integral belongs to one side
        state[INTEGRAL], state[RATE], state[LAST], state[SIDE] = 0.0, 0.0, math.nan, side
    y = abs(x)
    last = state[LAST]
    if last == last:
        state[RATE] += ((y - last) / dt_s - state[RATE]) * dt_s / (params[TAU_D] + dt_s)
    state[LAST] = y
    error = y - params[THRESHOLD]
    t_max = params[T_MAX]
    if error <= 0.0:
        state[INTEGRAL] *= math.exp(-dt_s / params[BLEED_S])
        torque = min(max(state[INTEGRAL], 0.0), t_max)
    else:
        p, d, step = params[KP] * error, params[KD] * state[RATE], params[KI] * error * dt_s
        if p + state[INTEGRAL] + step + d < t_max:
            state[INTEGRAL] = min(state[INTEGRAL] + step, t_max)
        torque = min(max(p + state[INTEGRAL] + d, 0.0), t_max)
    if not torque > 0.0 or side == 0.0:
        return
    rear = params[REAR_SHARE] * torque
    if side > 0.0:
        torque_out[1], torque_out[3] = torque, rear
    else:
        torque_out[0], torque_out[2] = torque, rear


class PidLtrCompiled(CompiledController):
    name = "pid-ltr-compiled"
    compiled_update = pid_update

    def __init__(self, params, config) -> None:
        s = settings(PidLtrSettings, config, "pid-ltr-compiled settings")
        length, mass = (1.0, 1.0) if params.name == "suv" else (params.scale.length_ratio, params.scale.mass_ratio)
        torque, time = mass * length, math.sqrt(length)
        kp = s.kp if s.kp is not None else _SUV["kp"] * torque
        ki = s.ki if s.ki is not None else _SUV["ki"] * torque / time
        kd = s.kd if s.kd is not None else _SUV["kd"] * torque * time
        bleed_s = s.integral_bleed_tau_s if s.integral_bleed_tau_s is not None else _SUV["integral_bleed_tau_s"] * time
        tau_d = (kd / kp) / s.derivative_filter_n if kd > 0.0 else 0.0
        self._params = np.array([kp, ki, kd, s.threshold, tau_d, bleed_s, s.rear_share,
                                 float(params.brake.torque_max_front_Nm)])

    def packed_params(self) -> np.ndarray:
        return self._params

    def initial_state(self) -> np.ndarray:
        return np.array([0.0, 0.0, math.nan, 0.0])
