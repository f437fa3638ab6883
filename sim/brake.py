"""Per-wheel brake actuator: transport delay, first-order lag, rate limit, saturation (spec 7.2)."""
from __future__ import annotations

import numpy as np
import numpy.typing as npt

from . import kernel as K
from .params import BrakeParams


class BrakeActuator:
    """The torque each wheel's brake delivers, stepped at a fixed dt_s."""

    def __init__(self, params: BrakeParams, dt_s: float):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.params = params
        self.dt_s = float(dt_s)
        self._tmax = params.torque_max_Nm
        self._ring = np.zeros((int(round(params.delay_s / dt_s)), 4))
        self._pos = np.zeros(1, np.int64)
        self._torque = np.zeros(4)

    @property
    def torque_Nm(self) -> np.ndarray:
        return self._torque.copy()

    def reset(self) -> None:
        self._ring[:] = 0.0
        self._pos[:] = 0
        self._torque[:] = 0.0

    def step(self, command_Nm: npt.ArrayLike) -> np.ndarray:
        """Advance one dt_s with the commanded torques; returns the delivered torques."""
        cmd = np.ascontiguousarray(command_Nm, dtype=np.float64)
        if cmd.shape != (4,):
            raise ValueError("command_Nm must have 4 entries (fl, fr, rl, rr)")
        p = self.params
        K.brake_step(self._torque, self._ring, self._pos, cmd, self._tmax,
                     p.time_constant_s, p.rate_limit_Nm_per_s, self.dt_s)
        return self._torque.copy()
