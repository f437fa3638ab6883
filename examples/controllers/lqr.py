"""An LQR brake law on the model's own linearised roll/yaw dynamics.

The design, done once per car when the class is built (about a second on the SUV):
  1. the car settled in a steady turn at `design_ay_g` (0.5 g) at `design_speed_kph` (full-scale
     equivalent), as `rig tune` does (rig.control.tuning.steady_cornering);
  2. the discrete linearisation `rig tune` uses (rig.control.tuning.linearise, central differences of
     the model's step, the outer-side brake torque as input with k_r on the outer rear), turned into
     continuous time, A_c = (A_d - I)/dt, B_c = B_d/dt, and cut to the roll/yaw states
     x = (v, r, phi, p): lateral velocity, yaw rate, roll angle, roll rate;
  3. K = R^-1 B^T P from scipy.linalg.solve_continuous_are(A, B, Q, R) with Q = diag(q_v, q_r, q_phi, q_p)
     (each weight over the square of the state's size in the design turn) and R = r_torque/T_max^2.

On the car: the state mirrored to the side the car rolls to (s = sign(roll), so a right and a left turn
look alike), its deviation from the design turn dx = s x - x_0, and the outer-side torque
T = clip(-K dx, 0, T_max) while the car rolls past the design turn's roll (s phi > phi_0), none otherwise:
the brake can only push one way, and below the design turn there is nothing to prevent. The estimator gives r, phi and p; v is not measured and its term is left out
(`use_lateral_velocity` false), which keeps the law an output feedback on what the car reports.

    rig sil --controller examples/controllers/lqr.py:LqrRollYaw --compare
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are

import sim
from rig.control.interface import ControllerEstimate, setting, settings

STATES = ("lateral_velocity_mps", "yaw_rate_radps", "roll_rad", "roll_rate_radps")


@dataclass(frozen=True)
class LqrSettings:
    design_ay_g: float = setting(0.5, 0.1, 0.9, "g", "lateral acceleration of the design turn")
    design_speed_kph: float = setting(50.0, 10.0, 150.0, "km/h", "full-scale-equivalent speed of the design turn")
    q_v: float = setting(0.0, 0.0, 1e6, "", "weight on lateral velocity")
    q_r: float = setting(1.0, 0.0, 1e6, "", "weight on yaw rate")
    q_phi: float = setting(50.0, 0.0, 1e6, "", "weight on roll angle")
    q_p: float = setting(5.0, 0.0, 1e6, "", "weight on roll rate")
    r_torque: float = setting(3.0, 1e-6, 1e6, "", "weight on brake torque (over T_max squared)")
    rear_share: float = setting(0.5, 0.0, 1.0, "", "outer-rear share of the outer-front torque")


_DESIGNS: dict = {}


def design(params, s: LqrSettings) -> tuple[np.ndarray, np.ndarray, float]:
    """(K, x_0, T_max) for the car: the LQR gain on (v, r, phi, p), the design turn's state, the torque limit."""
    key = (repr(params), s)
    if key not in _DESIGNS:
        from rig.control.tuning import linearise, steady_cornering
        speed = sim.car_speed_mps(params, s.design_speed_kph / 3.6)
        point = steady_cornering(params, speed, s.design_ay_g * sim.G_MPS2, iterations=2)
        loop = linearise(params, point, "roll", s.rear_share, 0.0)
        n, dt = len(sim.DYNAMIC_STATES), loop.dt_s
        rows = [list(sim.DYNAMIC_STATES).index(sim.STATE_INDEX[name]) for name in STATES]
        a = (loop.A[:n, :n] - np.eye(n)) / dt
        b = loop.A[:n, n] / dt                       # the plant's input column (actuator torque)
        A, B = a[np.ix_(rows, rows)], b[rows].reshape(-1, 1)
        x0 = point.state[[sim.STATE_INDEX[name] for name in STATES]]
        size = np.maximum(np.abs(x0), 1e-3)
        Q = np.diag(np.array([s.q_v, s.q_r, s.q_phi, s.q_p]) / size ** 2)
        t_max = float(params.brake.torque_max_front_Nm)
        R = np.array([[s.r_torque / t_max ** 2]])
        P = solve_continuous_are(A, B, Q, R)
        K = (np.linalg.solve(R, B.T @ P)).ravel()
        _DESIGNS[key] = (K, x0 * math.copysign(1.0, x0[2]), t_max)
    return _DESIGNS[key]


class LqrRollYaw:
    name = "lqr"

    def __init__(self, params, config) -> None:
        self.settings = settings(LqrSettings, config, "lqr settings")
        K, x0, self.t_max = design(params, self.settings)
        self.k_r, self.k_phi, self.k_p = K[1], K[2], K[3]
        self.r0, self.phi0, self.p0 = x0[1], x0[2], x0[3]
        self.rear_share = self.settings.rear_share

    def reset(self) -> None:
        pass

    def update(self, est: ControllerEstimate, dt_s: float):
        side = 1.0 if est.roll_rad > 0.0 else -1.0 if est.roll_rad < 0.0 else 0.0
        if side * est.roll_rad <= self.phi0:          # not past the design turn's roll: no braking
            return (0.0, 0.0, 0.0, 0.0)
        u = -(self.k_r * (side * est.yaw_rate_radps - self.r0) + self.k_phi * (side * est.roll_rad - self.phi0)
              + self.k_p * (side * est.roll_rate_radps - self.p0))
        t = min(max(u, 0.0), self.t_max)
        rear = self.rear_share * t
        return (0.0, t, 0.0, rear) if side > 0.0 else (t, 0.0, rear, 0.0)
