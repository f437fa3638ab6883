"""The loop's controller side: one controller step (estimator, law, allocation) per complete IMU sample,
the time step from the IMU_GYRO counter, and the stale-sensor guard that releases the brakes.

`ControlSide.step` runs from the receive side as the sample completes (inside the wait, before the
deadline); `ControlSide.take_tick` tells the tick whether it has a fresh step. A plain-Python controller
(rig.control.interface) is watched by a rig.control.guard.ControllerGuard: its compute time every step,
and a controller that raises, returns anything but four finite torques >= 0, or overruns its budget
`max_consecutive` steps in a row ends the run (ControllerAbort: the loop releases the brakes at once,
disarms and closes the record); torques above the car's limits are clamped and recorded as an event. `StaleGuard` says when
sensor data stale or invalid for `stale_limit_ns` must release the brakes, and when it has recovered.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

from rig.control.controller import RolloverController, Tick
from rig.control.guard import ControllerGuard
from rig.control.interface import ControllerFault
from rollover.errors import RunFailed
from rig.control.estimation import SensorFrame
from rig.hil.loop_rx import ReceiveSide
from rig.hil.scheduler import now_ns


class Freshness(NamedTuple):
    """What one tick knows of the controller: a step since the last tick, on which frame, how old."""

    fresh: bool
    frame: SensorFrame | None
    age_s: float  # the newest IMU frame's arrival to the step's start (nan when not fresh)


class ControllerAbort(RunFailed):
    """A plain-Python controller that faulted on the rig: the run ends, brakes released, car disarmed."""


class ControlSide:
    """Steps the controller on the newest sensor sample (see the module docstring)."""

    def __init__(self, controller: RolloverController, rx: ReceiveSide, imu_period_s: float,
                 guard: ControllerGuard | None = None, on_event: Callable[[int, str, str], None] | None = None):
        self.controller = controller
        self.guard = guard
        self.on_event = on_event
        self.halted = False  # after a fault or once the loop shuts down, the controller is not called again
        self.rx = rx
        self.imu_period_s = imu_period_s
        self.last_step: Tick | None = None
        self.last_step_imu_ns = 0
        self.last_frame: SensorFrame | None = None
        self.steps_this_tick = 0
        self.step_age_s = math.nan
        self._last_gyro_counter: int | None = None
        self._last_gyro_ns = 0

    def step(self, t_ns: int) -> None:
        """One controller step on the newest IMU sample, if the sensor data is valid."""
        rx = self.rx
        if self.halted or not rx.sensors_valid(t_ns):
            return
        frame = rx.sensor_frame()
        if frame is None:
            return
        start = now_ns()
        if self.guard is None:
            self.last_step = self.controller.step(frame, self._sample_dt_s(rx.arrival_ns["IMU_GYRO"]))
        else:
            self.last_step = self._guarded_step(frame, start)
        self.last_step_imu_ns = rx.newest_imu_ns
        self.last_frame = frame
        self.step_age_s = (start - rx.newest_imu_ns) * 1e-9
        self.steps_this_tick += 1
        rx.new_gyro = rx.new_accel = False

    def _guarded_step(self, frame: SensorFrame, start_ns: int) -> Tick:
        """A plain-Python controller's step, its compute time and torques checked (see the module docstring)."""
        try:
            tick = self.controller.step(frame, self._sample_dt_s(self.rx.arrival_ns["IMU_GYRO"]))
            clamped = self.guard.observe(self.controller.last_compute_s, tick.asked_Nm)
        except ControllerFault as exc:
            self.last_step = None  # nothing left to send: zero torque from now until the car is disarmed
            self.halted = True
            if self.on_event is not None:
                self.on_event(start_ns, "controller_fault", str(exc))
            raise ControllerAbort(str(exc)) from exc
        if clamped is not None and self.on_event is not None:
            self.on_event(start_ns, "controller_torque_clamped", clamped)
        return tick

    def _sample_dt_s(self, t_ns: int) -> float:
        """Time since the previous IMU sample the controller used: counter steps x the sample period."""
        counter = self.rx.counter["IMU_GYRO"]
        gap_s = (t_ns - self._last_gyro_ns) * 1e-9
        if self._last_gyro_counter is None or gap_s > 8 * self.imu_period_s:
            steps = 1 if self._last_gyro_counter is None else max(1, round(gap_s / self.imu_period_s))
        else:
            steps = (counter - self._last_gyro_counter) % 16 or 16
        self._last_gyro_counter, self._last_gyro_ns = counter, t_ns
        return steps * self.imu_period_s

    def take_tick(self, wake_ns: int) -> Freshness:
        """At the tick: step on a lone new IMU_GYRO (with the newest accelerometer frame), then report."""
        if self.rx.new_gyro:
            self.step(wake_ns)
        fresh = self.steps_this_tick > 0
        self.steps_this_tick = 0
        return Freshness(fresh, self.last_frame if fresh else None, self.step_age_s if fresh else math.nan)


class StaleGuard:
    """Releases the brakes after stale or invalid sensor data for longer than limit_ns."""

    def __init__(self, limit_ns: int):
        self.limit_ns = limit_ns
        self.since_ns: int | None = None
        self.released = False

    def update(self, t_ns: int, valid: bool, fresh: bool, armed: bool) -> str | None:
        """Track one tick; returns "released" or "recovered" when the state changes (`armed`: the
        controller has stepped at least once, so there is something to release)."""
        if valid and fresh:
            self.since_ns = None
            if self.released:
                self.released = False
                return "recovered"
            return None
        if self.since_ns is None:
            self.since_ns = t_ns
        if not self.released and t_ns - self.since_ns > self.limit_ns and armed:
            self.released = True
            return "released"
        return None
