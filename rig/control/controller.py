"""The rollover controller: estimator -> law -> allocation, one `step` per tick of its own rate.

The same compiled step (`controller_step`) runs around the simulation, inside the CAN loop, over logged
sensor data and, lane by lane, in the batched SIL (rig.studies.sil_batch): the scalar object is a batch of one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit

from rig.control.allocation import NO_BRAKING, BrakeAllocator, BrakeCommand, BrakeRequest, allocate
from rig.control.config import ControllerConfig
from rig.control.laws import law_update, make_law
from rig.control.estimation import (EO_LTR, EO_RATE, EO_ROLL, EO_SLIP, Estimate, Estimator, ImuBias, SensorFrame,
                            estimate_from, estimator_update)


@dataclass(frozen=True)
class Tick:
    """What one controller step saw and decided."""

    estimate: Estimate
    request: BrakeRequest
    command: BrakeCommand


@njit(cache=True)
def controller_step(E, ES, L, LS, A, table, gyro, accel, wheel, dt, est_out, torque_out, duty_out):
    """One step of one lane: estimate (est_out), law, allocation (torque_out, duty_out); returns the request."""
    estimator_update(E, ES, gyro, accel, wheel, dt, est_out)
    torque, side = law_update(L, LS, table, est_out[EO_ROLL], est_out[EO_RATE], est_out[EO_LTR], dt)
    allocate(A, torque, side, est_out[EO_SLIP:EO_SLIP + 4], torque_out, duty_out)
    return torque, side


class RolloverController:
    """One car, one law: `step(frame, dt_s) -> Tick`."""

    def __init__(self, params, law: str, config: ControllerConfig, bias: ImuBias = ImuBias()) -> None:
        self.params = params
        self.config = config
        self.estimator = Estimator(params, config.estimator, bias)
        self.law = make_law(law, config, params)
        self.allocator = BrakeAllocator(params.brake, config.allocation)
        self._est = np.zeros_like(self.estimator._out)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load (or compile) the step before a real-time loop needs it: one step on copies of the state."""
        est, law = self.estimator, self.law
        frame = SensorFrame(np.zeros(3), np.array([0.0, 0.0, 9.81]), np.zeros(4))
        controller_step(est.packed.copy(), est.state.copy(), law.packed.copy(), law.memory.copy(),
                        self.allocator.packed, law.table, frame.gyro_radps, frame.accel_mps2, frame.wheel_speed_radps,
                        1e-3, np.zeros_like(self._est), np.zeros(4), np.zeros(4))

    @property
    def period_s(self) -> float:
        return 1.0 / self.config.rate_hz

    def reset(self, bias: ImuBias | None = None) -> None:
        """Start a new run (optionally with a fresh IMU calibration)."""
        self.estimator.reset(bias)
        self.law.reset()

    def step(self, frame: SensorFrame, dt_s: float) -> Tick:
        """Estimate from the frame, ask the law, allocate to wheels and duties."""
        est, law, torque, duty = self.estimator, self.law, np.zeros(4), np.zeros(4)
        request_Nm, side = controller_step(est.packed, est.state, law.packed, law.memory, self.allocator.packed,
                                           law.table, frame.gyro_radps, frame.accel_mps2, frame.wheel_speed_radps,
                                           dt_s, self._est, torque, duty)
        request = BrakeRequest(request_Nm, side) if side else NO_BRAKING
        return Tick(estimate_from(self._est), request, BrakeCommand(torque_Nm=torque, duty=duty))
