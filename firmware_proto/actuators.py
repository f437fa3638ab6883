"""The car's actuators: brake PWM to wheel torque, steering servo, ESC drive torque.

Brakes: the duty goes through the car's calibration map (params.brake.pwm_duty_points ->
pwm_torque_fraction_points of each axle's maximum; a flat start is the deadband), then through
sim.BrakeActuator (transport delay, first-order lag, rate limit, saturation). Steering: the servo
saturates at the car's maximum road-wheel angle and slews at its rate limit. Drive: throttle -1..1
times a per-wheel torque that would accelerate the car at `max_accel_mps2` on all four wheels.
"""
from __future__ import annotations

import numpy as np

import sim
from sim.params import BrakeParams, SteeringParams


class Brakes:
    """Four friction brakes driven by PWM duty, stepped at a fixed dt_s."""

    def __init__(self, params: BrakeParams, dt_s: float):
        self.params = params
        self.actuator = sim.BrakeActuator(params, dt_s)

    def torque_command_Nm(self, duty) -> np.ndarray:
        """Torque the calibration map gives for each wheel's duty (before the actuator dynamics)."""
        return self.params.duty_to_torque_Nm(np.asarray(duty, dtype=float))

    def step(self, duty) -> np.ndarray:
        """Advance one dt_s with the given duties; returns the delivered torque per wheel."""
        return self.actuator.step(self.torque_command_Nm(duty))

    @property
    def torque_Nm(self) -> np.ndarray:
        """Delivered torque per wheel now."""
        return self.actuator.torque_Nm

    def reset(self) -> None:
        """Release everything at once (a fresh actuator)."""
        self.actuator.reset()


class SteeringServo:
    """A position servo on the road-wheel angle, with saturation and a slew-rate limit."""

    def __init__(self, params: SteeringParams, dt_s: float, angle_rad: float = 0.0):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.params = params
        self.dt_s = float(dt_s)
        self.angle_rad = float(angle_rad)

    def step(self, command_rad: float) -> float:
        """Move toward the saturated command by at most one rate-limited step; returns the angle."""
        limit = self.params.max_road_wheel_rad
        target = min(max(float(command_rad), -limit), limit)
        max_step = self.params.max_rate_radps * self.dt_s
        self.angle_rad += min(max(target - self.angle_rad, -max_step), max_step)
        return self.angle_rad


class Drive:
    """ESC and motor as a torque source split equally over the four wheels (a 4WD 1/10 car)."""

    def __init__(self, params: sim.VehicleParams, max_accel_mps2: float):
        if not max_accel_mps2 >= 0:
            raise ValueError(f"max_accel_mps2 must be >= 0, got {max_accel_mps2}")
        self.torque_max_per_wheel_Nm = params.mass.total_kg * max_accel_mps2 * params.wheel.radius_m / 4.0

    def torque_Nm(self, throttle: float) -> np.ndarray:
        """Drive torque per wheel for a throttle in -1..1 (clamped)."""
        return np.full(4, min(max(float(throttle), -1.0), 1.0) * self.torque_max_per_wheel_Nm)


def servo_map_settings(params: SteeringParams) -> dict[str, tuple[float, ...]]:
    """The firmware's servo map (FirmwareConfig.servo_angle_points_rad / servo_command_points) from the car file's
    [steering] calibration: its points turned round (angle -> command), or, without a calibration, the linear map
    to the lock (+-max_road_wheel_rad <-> +-1). A calibration the firmware cannot hold (more than MAP_POINTS
    points, or two points at the same angle) is refused in one line."""
    from firmware_proto.firmware import MAP_POINTS
    from rollover.settings import require
    if not params.servo_command_points:
        lock = params.max_road_wheel_rad
        return {"servo_angle_points_rad": (-lock, 0.0, lock), "servo_command_points": (-1.0, 0.0, 1.0)}
    angles = tuple(float(a) for a in params.servo_road_wheel_angle_points_rad)
    require(len(angles) <= MAP_POINTS and all(b - a >= 0.001 for a, b in zip(angles, angles[1:])),
            "steering.servo_road_wheel_angle_points_rad",
            f"at most {MAP_POINTS} angles increasing by at least 1 mrad (the firmware's servo map)", angles)
    return {"servo_angle_points_rad": angles,
            "servo_command_points": tuple(float(c) for c in params.servo_command_points)}
