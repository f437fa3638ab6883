"""Brake allocation: a law's torque request on one side to per-wheel torques and the car's PWM duties.

The request goes to the outer-front wheel, with an optional share k_r on the outer rear (spec 7.1, 7.3);
inner wheels are never braked. Each wheel is capped at its own torque limit and derated by a slip limiter
on the slip estimated from wheel speeds, so a wheel never locks (spec 7.2). Torques become PWM duties
through the car's calibration map (params.brake.torque_to_duty, a property of the car). The two halves are
separate kernels: `distribute` (a built-in law's one-sided request to four wheel torques) and
`limit_wheels` (limits, slip limiter, PWM map), which also takes the four torques a controller written
against rig.control.interface asks for.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit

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


# ---- packed layout of the compiled allocation (one lane: a row of the batch) -----------------------
AP_REAR, AP_SOFT, AP_HARD = range(3)
AP_TMAX = 3                     # 4 entries, WHEELS order
AP_NPWM = 7                     # points of the car's PWM map
AP_START = 8                    # 4 entries, WHEELS order: the end of each wheel's deadband
AP_DUTY = 12                    # MAX_PWM_POINTS entries, shared by the wheels
MAX_PWM_POINTS = 32
AP_FRAC = AP_DUTY + MAX_PWM_POINTS  # 4 x MAX_PWM_POINTS: wheel i's torque fractions from AP_FRAC + i x MAX_PWM_POINTS
NAP = AP_FRAC + 4 * MAX_PWM_POINTS


def pack_allocation(brake_params, config: AllocationConfig) -> np.ndarray:
    """Allocation settings, per-wheel limits and the car's PWM calibration map in the compiled layout."""
    duty = np.asarray(brake_params.pwm_duty_points, dtype=float)
    out = np.zeros(NAP)
    out[[AP_REAR, AP_SOFT, AP_HARD]] = config.rear_share, config.slip_soft, config.slip_hard
    out[AP_TMAX:AP_TMAX + 4] = brake_params.torque_max_Nm
    out[AP_NPWM] = duty.size
    out[AP_DUTY:AP_DUTY + duty.size] = duty
    for i, points in enumerate(brake_params.wheel_fraction_points()):  # each wheel's own map, or the common one
        frac = np.asarray(points, dtype=float)
        if not 2 <= duty.size <= MAX_PWM_POINTS or duty.size != frac.size:
            raise ValueError(f"brake PWM map has {duty.size} duty and {frac.size} torque points; "
                             f"expected equal counts of 2..{MAX_PWM_POINTS}")
        out[AP_START + i] = int(np.flatnonzero(frac <= 0.0)[-1])   # the smallest duty that gives torque starts here
        base = AP_FRAC + i * MAX_PWM_POINTS
        out[base:base + frac.size] = frac
    return out


@njit(cache=True)
def distribute(A, torque_Nm, side, out_wheel):
    """A law's request on one side as four wheel torques (WHEELS order), before any limit: outer front the
    request, outer rear k_r of it, inner wheels none (the one distribution rule)."""
    for i in range(4):
        out_wheel[i] = 0.0
    if side == 0 or not torque_Nm > 0.0:
        return
    right = side > 0
    for i in range(4):
        if (i % 2 == 1) != right:
            continue                                   # inner wheel
        out_wheel[i] = torque_Nm * (1.0 if i < 2 else A[AP_REAR])


@njit(cache=True)
def limit_wheels(A, wheel_Nm, slip, out_torque, out_duty):
    """Four asked wheel torques to what the car may apply, and the PWM duties that ask for it (the one
    safety rule, for the built-in laws and for a controller written against rig.control.interface alike).

    Each wheel is capped at its own torque limit and derated by the slip limiter: 1 while braking slip is
    under slip_soft, 0 past slip_hard. Duty: the smallest that gives the torque through the wheel's PWM map
    (0 for none). A torque that is not > 0 (zero, negative, NaN) gives none.
    """
    n = int(A[AP_NPWM])
    band = A[AP_HARD] - A[AP_SOFT]
    for i in range(4):
        out_torque[i] = 0.0
        out_duty[i] = 0.0
        if not wheel_Nm[i] > 0.0:
            continue
        start, base = int(A[AP_START + i]), AP_FRAC + i * MAX_PWM_POINTS  # each wheel's own PWM map
        frac_pts = A[base + start:base + n]
        duty_pts = A[AP_DUTY + start:AP_DUTY + n]
        tmax = A[AP_TMAX + i]
        factor = min(max((slip[i] + A[AP_HARD]) / band, 0.0), 1.0)
        t = min(wheel_Nm[i], tmax) * factor
        out_torque[i] = t
        frac = min(max(t / tmax, 0.0), 1.0)
        out_duty[i] = np.interp(frac, frac_pts, duty_pts) if frac > 0.0 else 0.0


@njit(cache=True)
def allocate(A, torque_Nm, side, slip, out_torque, out_duty):
    """Per-wheel torques and PWM duties for a request on one side (the one allocation rule).

    Outer wheels only (front: the request, rear: k_r of it; `distribute`), each capped at its own limit
    and derated by the slip limiter (`limit_wheels`).
    """
    wheel = np.empty(4)
    distribute(A, torque_Nm, side, wheel)
    limit_wheels(A, wheel, slip, out_torque, out_duty)


class BrakeAllocator:
    """Maps a BrakeRequest and estimated slip ratios to a BrakeCommand for one car."""

    def __init__(self, brake_params, config: AllocationConfig = AllocationConfig()) -> None:
        self.brake = brake_params
        self.config = config
        self.torque_max_Nm = np.asarray(brake_params.torque_max_Nm, dtype=float)
        self.packed = pack_allocation(brake_params, config)

    def slip_factor(self, slip_ratio: np.ndarray) -> np.ndarray:
        """Per-wheel derating in [0, 1]: 1 while braking slip is under slip_soft, 0 past slip_hard."""
        c = self.config
        return np.clip((np.asarray(slip_ratio, dtype=float) + c.slip_hard) / (c.slip_hard - c.slip_soft), 0.0, 1.0)

    def command(self, request: BrakeRequest, slip_ratio: np.ndarray) -> BrakeCommand:
        """Torques and the duties that ask the car for them."""
        if request.side != 0 and request.torque_Nm > 0.0 and not math.isfinite(request.torque_Nm):
            raise ValueError(f"brake request torque must be finite, got {request.torque_Nm!r}")
        torque, duty = np.zeros(4), np.zeros(4)
        allocate(self.packed, float(request.torque_Nm), int(request.side),
                 np.ascontiguousarray(slip_ratio, dtype=float), torque, duty)
        return BrakeCommand(torque_Nm=torque, duty=duty)

    def torques(self, request: BrakeRequest, slip_ratio: np.ndarray) -> np.ndarray:
        """Per-wheel torque (N·m): outer wheels only, capped per wheel, derated by the slip limiter."""
        return self.command(request, slip_ratio).torque_Nm
