"""A threshold PID on |LTR| in plain Python, written against rig.control.interface.

The built-in `pid-ltr` law's rule (rig.control.pid, spec 7.3) spelled out in plain Python, as a researcher
would write it: the error is |LTR| above a threshold, the derivative acts on the filtered measurement, the
integral stops while the output is saturated and bleeds away below the threshold, and restarts when the
outer side changes. The outer front wheel gets the torque, the outer rear `rear_share` of it. With the
shipped gains it brakes like the compiled law (bench/bench_user_controller.py times the two).

    rig sil --car scale10 --controller examples/controllers/pid_ltr.py:PidLtr
    rig tune --car scale10 --controller examples/controllers/pid_ltr.py:PidLtr   # ZN gains as its settings

Settings (a TOML table; gains at the car's own scale, N·m per unit LTR):
kp, ki, kd, threshold, derivative_filter_n, integral_bleed_tau_s, rear_share. Without a table the gains
are the shipped SUV gains moved to the car by Froude similitude (torque x lambda_m lambda_L, time x
sqrt(lambda_L)).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rig.control.interface import ControllerEstimate, setting, settings


@dataclass(frozen=True)
class PidLtrSettings:
    kp: float | None = setting(None, 0.0, 1e9, "N·m", "per unit LTR")
    ki: float | None = setting(None, 0.0, 1e9, "N·m/s", "per unit LTR")
    kd: float | None = setting(None, 0.0, 1e9, "N·m s", "per unit LTR")
    threshold: float = setting(0.5, 0.0, 1.0, "", "the |LTR| at which braking starts")
    derivative_filter_n: float = setting(10.0, 1.0, 100.0, "", "the derivative filter's N")
    integral_bleed_tau_s: float | None = setting(None, 1e-4, 10.0, "s", "how fast the integral bleeds away")
    rear_share: float = setting(0.5, 0.0, 1.0, "", "outer-rear share of the outer-front torque")


# the shipped SUV gains (rig/control/defaults.toml), moved to other cars by similitude
_SUV = {"kp": 2.0e4, "ki": 2.0e4, "kd": 300.0, "integral_bleed_tau_s": 0.1}


class PidLtr:
    name = "py-pid-ltr"
    tunable_loop = "ltr"    # `rig tune --controller ...:PidLtr` writes kp, ki, kd for this loop (its settings)

    def __init__(self, params, config) -> None:
        s = settings(PidLtrSettings, config, "py-pid-ltr settings")
        length, mass = (1.0, 1.0) if params.name == "suv" else (params.scale.length_ratio, params.scale.mass_ratio)
        torque, time = mass * length, math.sqrt(length)
        self.kp = s.kp if s.kp is not None else _SUV["kp"] * torque
        self.ki = s.ki if s.ki is not None else _SUV["ki"] * torque / time
        self.kd = s.kd if s.kd is not None else _SUV["kd"] * torque * time
        self.bleed_s = s.integral_bleed_tau_s if s.integral_bleed_tau_s is not None else _SUV["integral_bleed_tau_s"] * time
        self.threshold = s.threshold
        self.tau_d = (self.kd / self.kp) / s.derivative_filter_n if self.kd > 0.0 else 0.0
        self.rear_share = s.rear_share
        self.t_max = float(params.brake.torque_max_front_Nm)
        self.reset()

    def reset(self) -> None:
        self.integral, self.rate, self.last, self.side = 0.0, 0.0, math.nan, 0

    def update(self, est: ControllerEstimate, dt_s: float):
        x = est.ltr
        side = 1 if x > 0.0 else -1 if x < 0.0 else 0
        if side != self.side:                       # the integral belongs to one side
            self.integral, self.rate, self.last, self.side = 0.0, 0.0, math.nan, side
        y = abs(x)
        if self.last == self.last:
            self.rate += ((y - self.last) / dt_s - self.rate) * dt_s / (self.tau_d + dt_s)
        self.last = y
        error = y - self.threshold
        if error <= 0.0:
            self.integral *= math.exp(-dt_s / self.bleed_s)
            torque = min(max(self.integral, 0.0), self.t_max)
        else:
            p, d, step = self.kp * error, self.kd * self.rate, self.ki * error * dt_s
            if p + self.integral + step + d < self.t_max:
                self.integral = min(self.integral + step, self.t_max)
            torque = min(max(p + self.integral + d, 0.0), self.t_max)
        if not torque > 0.0 or side == 0:
            return (0.0, 0.0, 0.0, 0.0)
        rear = self.rear_share * torque
        return (0.0, torque, 0.0, rear) if side > 0 else (torque, 0.0, rear, 0.0)
