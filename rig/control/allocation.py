"""Brake allocation: a law's torque request on one side to per-wheel torques and the car's PWM duties.

The request goes to the outer-front wheel, with an optional share k_r on the outer rear (spec 7.1, 7.3);
inner wheels are never braked. Each wheel is capped at its own torque limit and derated by a slip limiter
on the slip estimated from wheel speeds, so a wheel never locks (spec 7.2). Torques become PWM duties
through the car's calibration map (params.brake.torque_to_duty, a property of the car).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# WHEELS order (fl, fr, rl, rr): share of the request per wheel when the right (side > 0) or left side is outer.
_FRONT = np.array([1.0, 1.0, 0.0, 0.0])
_RIGHT = np.array([0.0, 1.0, 0.0, 1.0])


@dataclass(frozen=True)
class BrakeRequest:
    """A law's output: torque for the outer-front wheel (N·m, >= 0) and the outer side (+1 right, -1 left, 0 none)."""

    torque_Nm: float = 0.0
    side: int = 0


NO_BRAKING = BrakeRequest()


@dataclass(frozen=True)
class AllocationConfig:
    """Outer-rear share k_r and the slip limiter's band: full torque above -slip_soft, none below -slip_hard."""

    rear_share: float = 0.5
    slip_soft: float = 0.10
    slip_hard: float = 0.20

    def __post_init__(self) -> None:
        if not 0.0 <= self.rear_share <= 1.0:
            raise ValueError(f"allocation rear_share must be in [0, 1], got {self.rear_share!r}")
        if not 0.0 < self.slip_soft < self.slip_hard < 1.0:
            raise ValueError(
                f"allocation needs 0 < slip_soft < slip_hard < 1, got {self.slip_soft!r}, {self.slip_hard!r}")


@dataclass(frozen=True)
class BrakeCommand:
    """Per-wheel torque command (N·m) and the PWM duty that asks the car for it, in WHEELS order."""

    torque_Nm: np.ndarray
    duty: np.ndarray


class BrakeAllocator:
    """Maps a BrakeRequest and estimated slip ratios to a BrakeCommand for one car."""

    def __init__(self, brake_params, config: AllocationConfig = AllocationConfig()) -> None:
        self.brake = brake_params
        self.config = config
        self.torque_max_Nm = np.asarray(brake_params.torque_max_Nm, dtype=float)
        rear = np.where(_FRONT > 0.0, 1.0, config.rear_share)
        self._share = {1: rear * _RIGHT, -1: rear * (1.0 - _RIGHT)}

    def slip_factor(self, slip_ratio: np.ndarray) -> np.ndarray:
        """Per-wheel derating in [0, 1]: 1 while braking slip is under slip_soft, 0 past slip_hard."""
        c = self.config
        return np.clip((np.asarray(slip_ratio, dtype=float) + c.slip_hard) / (c.slip_hard - c.slip_soft), 0.0, 1.0)

    def torques(self, request: BrakeRequest, slip_ratio: np.ndarray) -> np.ndarray:
        """Per-wheel torque (N·m): outer wheels only, capped per wheel, derated by the slip limiter."""
        if request.side == 0 or not request.torque_Nm > 0.0:
            return np.zeros(4)
        if not math.isfinite(request.torque_Nm):
            raise ValueError(f"brake request torque must be finite, got {request.torque_Nm!r}")
        wanted = np.minimum(request.torque_Nm * self._share[1 if request.side > 0 else -1], self.torque_max_Nm)
        return wanted * self.slip_factor(slip_ratio)

    def command(self, request: BrakeRequest, slip_ratio: np.ndarray) -> BrakeCommand:
        """Torques and the duties that ask the car for them."""
        torque = self.torques(request, slip_ratio)
        return BrakeCommand(torque_Nm=torque, duty=np.asarray(self.brake.torque_to_duty(torque), dtype=float))
