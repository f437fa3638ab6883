"""The emulated car's hand: does to an emulated car (in a thread of this process) what a guided check asks a
person to do, so `rig check --emulate` and the tests run the whole check unattended.

    with harness.emulated_car(params, bus_config) as worker:
        hand = EmulatedHand(worker.car)
        outcome = run_check(Monitor(bus, model_car), hand, settings)

A person moves the whole car (tilts it on its wheels, turns it, spins a lifted wheel): the plant's body roll
on its springs is not that motion. So the hand acts where the car's sensors take the truth: each plant step
the sensors record (firmware_proto.sensors.Sensors.record) sees the stimulus's roll, rates, wheel speeds or
steering angle in place of the plant's, and the car's own sensor models (noise, bias, resolution, latency and
whatever mounting or wiring faults they model) turn them into frames. `end` lets the plant's truth through again.
"""
from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np


class EmulatedHand:
    """An Operator (rig.hil.check) for an emulated car running in this process."""

    def __init__(self, car, skip: frozenset[str] = frozenset(), shake_still: bool = False):
        """`car`: firmware_proto.emulator.EmulatedCar; `skip`: steps to refuse; `shake_still`: the car is rocked
        until the first guided step (a calibration on a moving car: the tests' broken variant)."""
        self.car = car
        self.skip = skip
        self._lock = threading.Lock()
        self._stimulus = None
        self._t0 = time.monotonic()
        self._record = car.sensors.record
        car.sensors.record = self._recorded
        if shake_still:
            self._start(lambda t: {"roll_rate_radps": 1.0 if int(t * 10) % 2 else -1.0})

    def _recorded(self, t_s: float, outputs, steer_angle_rad: float, battery_sag_V: float = 0.0) -> None:
        with self._lock:
            stimulus, t0 = self._stimulus, self._t0
        if stimulus is not None:
            changes = stimulus(time.monotonic() - t0)
            steer_angle_rad = changes.pop("steer_rad", steer_angle_rad)
            outputs = dataclasses.replace(outputs, **changes)
        self._record(t_s, outputs, steer_angle_rad, battery_sag_V)

    def _start(self, stimulus) -> None:
        with self._lock:
            self._stimulus, self._t0 = stimulus, time.monotonic()

    def begin(self, step) -> bool:
        self._start(None)
        if step.name in self.skip:
            return False
        self._start(self._stimulus_of(step.stimulus))
        return True

    def end(self, step) -> None:
        self._start(None)

    def close(self) -> None:
        self._start(None)
        self.car.sensors.record = self._record

    def _stimulus_of(self, name: str):
        """What each step's motion looks like to the sensors, as a function of the time since it began."""
        radius = self.car.params.wheel.radius_m
        if name == "tilt_right":  # 0.8 rad/s up to 0.25 rad (14 deg), held
            return lambda t: {"roll_rad": min(0.25, 0.8 * t), "roll_rate_radps": 0.8 if 0.8 * t < 0.25 else 0.0}
        if name == "turn_left":  # 1.5 rad/s for 1 s: 86 deg
            return lambda t: {"yaw_rate_radps": 1.5 if t < 1.0 else 0.0}
        if name == "roll_forward":  # 0.3 m/s
            return lambda t: {"speed_mps": 0.3, "wheel_speed_radps": np.full(4, 0.3 / radius)}
        if name == "steer_left":
            return lambda t: {"steer_rad": 0.3}
        if name.startswith("spin_"):
            from sim import WHEELS
            index = WHEELS.index(name[len("spin_"):])
            speeds = np.zeros(4)
            speeds[index] = 10.0
            return lambda t: {"wheel_speed_radps": speeds.copy()}
        raise ValueError(f"the emulated hand cannot do step {name!r}")
