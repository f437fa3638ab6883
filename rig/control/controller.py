"""The rollover controller: estimator -> law -> allocation, one `step` per tick of its own rate.

The same compiled step (`controller_step`) runs around the simulation, inside the CAN loop, over logged
sensor data and, lane by lane, in the batched SIL (rig.studies.sil_batch): the scalar object is a batch of one.
A controller written in plain Python against rig.control.interface takes the law's place: the same
compiled estimator, then its `update`, then the safety half of allocation (limits, slip limiter, PWM map:
rig.control.allocation.limit_wheels) on the four torques it asks for.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit

from rig.control.allocation import NO_BRAKING, BrakeAllocator, BrakeCommand, BrakeRequest, allocate, limit_wheels
from rig.control.config import ControllerConfig
from rig.control.interface import check_torques, estimate_of
from rig.control.laws import law_update, make_law
from rig.control.estimation import (EO_LTR, EO_RATE, EO_ROLL, EO_SLIP, Estimate, Estimator, ImuBias, SensorFrame,
                            estimate_from, estimator_update)


@dataclass(frozen=True)
class Tick:
    """What one controller step saw and decided."""

    estimate: Estimate
    request: BrakeRequest
    command: BrakeCommand
    asked_Nm: np.ndarray | None = None   # a plain-Python controller's four torques, before the limits


def request_of(asked_Nm: np.ndarray) -> BrakeRequest:
    """A one-number summary of four asked torques: the largest, on the side asking more (for the records)."""
    top = float(asked_Nm.max())
    if not top > 0.0:
        return NO_BRAKING
    return BrakeRequest(top, 1 if asked_Nm[1] + asked_Nm[3] >= asked_Nm[0] + asked_Nm[2] else -1)


@njit(cache=True)
def controller_step(E, ES, L, LS, A, table, gyro, accel, wheel, dt, est_out, torque_out, duty_out):
    """One step of one lane: estimate (est_out), law, allocation (torque_out, duty_out); returns the request."""
    estimator_update(E, ES, gyro, accel, wheel, dt, est_out)
    torque, side = law_update(L, LS, table, est_out[EO_ROLL], est_out[EO_RATE], est_out[EO_LTR], dt)
    allocate(A, torque, side, est_out[EO_SLIP:EO_SLIP + 4], torque_out, duty_out)
    return torque, side


class RolloverController:
    """One car, one law: `step(frame, dt_s) -> Tick`.

    law: a built-in law's name (the compiled step), or a controller object of rig.control.interface
    (`name` says what records call it; `user` is the object)."""

    def __init__(self, params, law, config: ControllerConfig, bias: ImuBias = ImuBias(),
                 name: str | None = None) -> None:
        self.params = params
        self.config = config
        self.estimator = Estimator(params, config.estimator, bias)
        self.user = None if isinstance(law, str) else law
        self.law = make_law(law, config, params) if self.user is None else None
        self.name = law if self.user is None else (name or getattr(law, "name", type(law).__name__))
        self.allocator = BrakeAllocator(params.brake, config.allocation)
        self._est = np.zeros_like(self.estimator._out)
        self.last_compute_s = 0.0
        self._warm_up()

    def _warm_up(self) -> None:
        """Load (or compile) the step before a real-time loop needs it: one step on copies of the state."""
        est, law = self.estimator, self.law
        frame = SensorFrame(np.zeros(3), np.array([0.0, 0.0, 9.81]), np.zeros(4))
        if law is None:
            limit_wheels(self.allocator.packed, np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4))
            estimator_update(est.packed.copy(), est.state.copy(), frame.gyro_radps, frame.accel_mps2,
                             frame.wheel_speed_radps, 1e-3, np.zeros_like(self._est))
            return
        controller_step(est.packed.copy(), est.state.copy(), law.packed.copy(), law.memory.copy(),
                        self.allocator.packed, law.table, frame.gyro_radps, frame.accel_mps2, frame.wheel_speed_radps,
                        1e-3, np.zeros_like(self._est), np.zeros(4), np.zeros(4))

    @property
    def period_s(self) -> float:
        return 1.0 / self.config.rate_hz

    def reset(self, bias: ImuBias | None = None) -> None:
        """Start a new run (optionally with a fresh IMU calibration)."""
        self.estimator.reset(bias)
        (self.law or self.user).reset()

    def step(self, frame: SensorFrame, dt_s: float) -> Tick:
        """Estimate from the frame, ask the law, allocate to wheels and duties.

        A plain-Python controller's exception or bad result is a ControllerFault naming it."""
        if self.user is not None:
            return self._user_step(frame, dt_s)
        est, law, torque, duty = self.estimator, self.law, np.zeros(4), np.zeros(4)
        request_Nm, side = controller_step(est.packed, est.state, law.packed, law.memory, self.allocator.packed,
                                           law.table, frame.gyro_radps, frame.accel_mps2, frame.wheel_speed_radps,
                                           dt_s, self._est, torque, duty)
        request = BrakeRequest(request_Nm, side) if side else NO_BRAKING
        return Tick(estimate_from(self._est), request, BrakeCommand(torque_Nm=torque, duty=duty))

    def _user_step(self, frame: SensorFrame, dt_s: float) -> Tick:
        row = self.estimator.step(frame, dt_s)
        asked = self.ask(estimate_of(row, frame.gyro_radps, frame.accel_mps2, frame.wheel_speed_radps), dt_s)
        torque, duty = np.zeros(4), np.zeros(4)
        limit_wheels(self.allocator.packed, asked, row[EO_SLIP:EO_SLIP + 4], torque, duty)
        return Tick(estimate_from(row), request_of(asked), BrakeCommand(torque_Nm=torque, duty=duty), asked)

    def ask(self, estimate, dt_s: float) -> np.ndarray:
        """The plain-Python controller's four torques for this estimate (a new array), checked; the call's
        wall time in last_compute_s."""
        start = time.perf_counter_ns()
        try:
            value = self.user.update(estimate, dt_s)
            self.last_compute_s = (time.perf_counter_ns() - start) * 1e-9
        except Exception as exc:
            from rig.control.interface import ControllerFault
            text = "; ".join(p.strip() for p in str(exc).splitlines() if p.strip())
            raise ControllerFault(f"controller {self.name} raised {type(exc).__name__}: {text or '(no message)'} "
                                  f"in update at roll {estimate.roll_rad:.4g} rad, LTR {estimate.ltr:.4g}"
                                  ) from exc
        return check_torques(self.name, value, np.empty(4))
