"""The rollover laws: none, PID on LTR, PID on roll angle, Mamdani fuzzy on roll and roll rate.

Each law has `update(estimate, dt_s) -> BrakeRequest` (torque for the outer-front wheel and the outer side)
and `reset()`. In ISO signs LTR > 0 or roll > 0 means the right side is outer (spec 7.3).
"""
from __future__ import annotations

import dataclasses
import math

from rig.control.allocation import NO_BRAKING, BrakeRequest
from rig.control.config import ControllerConfig, FuzzyConfig
from rig.control.fuzzy import FuzzySurface
from rig.control.pid import Pid, PidGains
from rig.estimation import Estimate

LAW_NAMES = ("none", "pid-ltr", "pid-roll", "fuzzy")


def _side(x: float) -> int:
    return 1 if x > 0.0 else -1 if x < 0.0 else 0


class NoControl:
    """The open-loop reference: never brakes."""

    name = "none"

    def update(self, estimate: Estimate, dt_s: float) -> BrakeRequest:
        return NO_BRAKING

    def reset(self) -> None:
        pass


class PidLaw:
    """Threshold PID on |LTR| or |roll|; the integral belongs to one side and restarts when the side changes."""

    def __init__(self, name: str, signal: str, gains: PidGains) -> None:
        self.name, self.signal = name, signal
        self.pid = Pid(gains)
        self._side = 0

    def update(self, estimate: Estimate, dt_s: float) -> BrakeRequest:
        x = getattr(estimate, self.signal)
        side = _side(x)
        if side != self._side:
            self.pid.reset()
            self._side = side
        torque = self.pid.update(abs(x), dt_s)
        return BrakeRequest(torque, side) if torque > 0.0 else NO_BRAKING

    def reset(self) -> None:
        self.pid.reset()
        self._side = 0


class FuzzyLaw:
    """Mamdani law of spec 7.4 read from its precomputed surface: T = max(u, 0) T_max on the outer side."""

    name = "fuzzy"

    def __init__(self, config: FuzzyConfig, torque_max_Nm: float) -> None:
        self.config = config
        self.torque_max_Nm = torque_max_Nm
        self.surface = FuzzySurface(config.surface_points)

    def inputs(self, estimate: Estimate) -> tuple[float, float]:
        """Normalised (e, ė): roll beyond the reference, and roll rate away from upright."""
        c = self.config
        roll = estimate.roll_rad
        return ((abs(roll) - c.roll_ref_rad) / c.roll_norm_rad,
                math.copysign(1.0, roll) * estimate.roll_rate_radps / c.roll_rate_norm_radps)

    def update(self, estimate: Estimate, dt_s: float) -> BrakeRequest:
        u = self.surface(*self.inputs(estimate))
        side = _side(estimate.roll_rad)
        return BrakeRequest(u * self.torque_max_Nm, side) if u > 0.0 and side else NO_BRAKING

    def reset(self) -> None:
        pass


def make_law(name: str, config: ControllerConfig, params):
    """The named law with `config` (already at the car's scale) and the car's front torque limit."""
    limit = float(params.brake.torque_max_front_Nm)
    if name == "none":
        return NoControl()
    if name == "pid-ltr":
        return PidLaw(name, "ltr", dataclasses.replace(config.pid_ltr, output_max=limit))
    if name == "pid-roll":
        return PidLaw(name, "roll_rad", dataclasses.replace(config.pid_roll, output_max=limit))
    if name == "fuzzy":
        return FuzzyLaw(config.fuzzy, limit)
    raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(LAW_NAMES)}")
