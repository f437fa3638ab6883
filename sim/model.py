"""The 8-DOF model as a Python object: initial state, one fixed step, outputs (spec 1)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import kernel as K
from .maneuvers import Maneuver
from .params import WHEELS, VehicleParams


@dataclass(frozen=True)
class Inputs:
    """Plant inputs: road-wheel angle (> 0 left) and per-wheel torques (fl, fr, rl, rr)."""
    steer_rad: float = 0.0
    brake_torque_Nm: np.ndarray = field(default_factory=lambda: np.zeros(4))
    drive_torque_Nm: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        tb = np.ascontiguousarray(self.brake_torque_Nm, dtype=np.float64)
        td = np.ascontiguousarray(self.drive_torque_Nm, dtype=np.float64)
        if tb.shape != (4,) or td.shape != (4,):
            raise ValueError("brake_torque_Nm and drive_torque_Nm must have 4 entries (fl, fr, rl, rr)")
        return tb, td


@dataclass(frozen=True)
class Outputs:
    """What the model says about one instant, in SI units and ISO 8855 signs."""
    speed_mps: float
    lateral_velocity_mps: float
    yaw_rate_radps: float
    roll_rad: float
    roll_rate_radps: float
    ax_mps2: float
    ay_mps2: float
    wheel_speed_radps: np.ndarray
    normal_force_N: np.ndarray
    slip_ratio: np.ndarray
    slip_angle_rad: np.ndarray
    ltr: float
    ltr_front: float
    ltr_rear: float
    wheel_lifted: np.ndarray
    x_m: float
    y_m: float
    yaw_rad: float
    roll_accel_radps2: float


# Where each quantity sits in the state vector; the path (x, y, yaw) feeds nothing back.
STATE_INDEX = {"speed_mps": K.U, "lateral_velocity_mps": K.V, "yaw_rate_radps": K.R, "roll_rad": K.PHI,
               "roll_rate_radps": K.PR, **{f"wheel_speed_{w}_radps": K.OM + i for i, w in enumerate(WHEELS)},
               "x_m": K.XE, "y_m": K.YE, "yaw_rad": K.PSI,
               "ax_frame_prev_mps2": K.AXM, "ay_frame_prev_mps2": K.AYM}
DYNAMIC_STATES = np.array([i for name, i in STATE_INDEX.items() if name not in ("x_m", "y_m", "yaw_rad")])


class Model:
    """An 8-DOF vehicle: `step(state, inputs, dt_s)` is a pure function of its arguments."""

    def __init__(self, params: VehicleParams):
        self.params = params
        self.packed = K.pack_params(params)
        self.packed.setflags(write=False)

    def initial_state(self, speed_mps: float) -> np.ndarray:
        """Straight-line rolling at speed_mps, wheels spinning freely, body level."""
        x = np.zeros(K.NX)
        x[K.U] = speed_mps
        x[K.OM:K.OM + 4] = speed_mps / self.params.wheel.radius_m
        return x

    @staticmethod
    def speed_mps(state: np.ndarray) -> float:
        return float(state[K.U])

    @staticmethod
    def roll_rate_radps(state: np.ndarray) -> float:
        return float(state[K.PR])

    def cruise_torque_Nm(self, state: np.ndarray, maneuver: Maneuver) -> np.ndarray:
        """Per-wheel drive torque that holds the maneuver's entry speed (its throttle-on phase)."""
        td = np.zeros(4)
        K.cruise_torque(self.packed, maneuver.pack(), float(state[K.U]), td)
        return td

    def step(self, state: np.ndarray, inputs: Inputs, dt_s: float) -> np.ndarray:
        """The state after dt_s, with equal RK4 sub-steps no longer than the stable step."""
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        tb, td = inputs.arrays()
        out = np.empty(K.NX)
        K.step_substeps(np.ascontiguousarray(state, dtype=np.float64), float(inputs.steer_rad),
                        tb, td, self.packed, float(dt_s), out)
        return out

    def outputs(self, state: np.ndarray, inputs: Inputs | None = None) -> Outputs:
        inputs = inputs or Inputs()
        tb, td = inputs.arrays()
        dx, a = K.outputs_at(np.ascontiguousarray(state, dtype=np.float64),
                             float(inputs.steer_rad), tb, td, self.packed)
        return Outputs(
            speed_mps=state[K.U], lateral_velocity_mps=state[K.V], yaw_rate_radps=state[K.R],
            roll_rad=state[K.PHI], roll_rate_radps=state[K.PR],
            ax_mps2=a[K.A_AXCG], ay_mps2=a[K.A_AYCG],
            wheel_speed_radps=state[K.OM:K.OM + 4].copy(),
            normal_force_N=a[K.A_FZ:K.A_FZ + 4].copy(),
            slip_ratio=a[K.A_SIG:K.A_SIG + 4].copy(),
            slip_angle_rad=np.arctan(a[K.A_TANA:K.A_TANA + 4]),
            ltr=a[K.A_LTR], ltr_front=a[K.A_LTRF], ltr_rear=a[K.A_LTRR],
            wheel_lifted=a[K.A_LIFT:K.A_LIFT + 4] > 0,
            x_m=state[K.XE], y_m=state[K.YE], yaw_rad=state[K.PSI],
            roll_accel_radps2=dx[K.PR],
        )
