"""The rollover laws: none, PID on LTR, PID on roll angle, Mamdani fuzzy on roll and roll rate.

Each law has `update(estimate, dt_s) -> BrakeRequest` (torque for the outer-front wheel and the outer side)
and `reset()`; all of them run one compiled `law_update`, which the batched SIL calls lane by lane.
In ISO signs LTR > 0 or roll > 0 means the right side is outer (spec 7.3).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit

from rig.control.allocation import NO_BRAKING, BrakeRequest
from rig.control.config import ControllerConfig, FuzzyConfig
from rig.control.fuzzy import FuzzySurface, surface_lookup
from rig.control.pid import NPG, NPS, PS_INTEGRAL, PS_LAST, PS_RATE, PidGains, pack_gains, pid_update
from rig.control.pid import initial_state as pid_initial_state
from rig.control.estimation import Estimate

LAW_NAMES = ("none", "pid-ltr", "pid-roll", "fuzzy")


# ---- packed layouts of the compiled laws (one lane: a row of the batch) ---------------------------
LAW_CODES = {name: code for code, name in enumerate(LAW_NAMES)}
LP_CODE = 0
LP_PID = 1                      # NPG entries: the PID gains of the PID laws
LP_ROLL_REF, LP_ROLL_NORM, LP_RATE_NORM, LP_TMAX = range(LP_PID + NPG, LP_PID + NPG + 4)
NLP = LP_TMAX + 1
LS_PID = 0                      # NPS entries: the PID's state
LS_SIDE = LS_PID + NPS          # the side the integral belongs to
NLS = LS_SIDE + 1
_NO_TABLE = np.zeros((2, 2))
_NO_TABLE.setflags(write=False)


def _unit_side(x):
    return 1 if x > 0.0 else -1 if x < 0.0 else 0


_side = njit(cache=True)(_unit_side)


@njit(cache=True)
def law_update(L, S, table, roll, roll_rate, ltr, dt):
    """(torque for the outer-front wheel, outer side) from one estimate: the one implementation of each law.

    PID on |LTR| or |roll|: the integral belongs to one side and restarts when the side changes. Fuzzy:
    T = max(u, 0) T_max on the outer side, u read from the Mamdani surface at (e, ė).
    """
    code = int(L[LP_CODE])
    if code == 1 or code == 2:
        x = ltr if code == 1 else roll
        side = _side(x)
        if side != S[LS_SIDE]:
            S[LS_PID + PS_INTEGRAL] = 0.0
            S[LS_PID + PS_RATE] = 0.0
            S[LS_PID + PS_LAST] = math.nan
            S[LS_SIDE] = side
        torque = pid_update(L[LP_PID:LP_PID + NPG], S[LS_PID:LS_PID + NPS], abs(x), dt)
        if torque > 0.0:
            return torque, side
        return 0.0, 0
    if code == 3:
        e = (abs(roll) - L[LP_ROLL_REF]) / L[LP_ROLL_NORM]
        edot = math.copysign(1.0, roll) * roll_rate / L[LP_RATE_NORM]
        u = surface_lookup(table, e, edot)
        side = _side(roll)
        if u > 0.0 and side != 0:
            return u * L[LP_TMAX], side
    return 0.0, 0


def initial_law_state() -> np.ndarray:
    s = np.zeros(NLS)
    s[LS_PID:LS_PID + NPS] = pid_initial_state()
    return s


class _Law:
    """A law of one car: its packed parameters, its state and (fuzzy) its surface table."""

    name = ""
    table = _NO_TABLE

    def __init__(self, packed: np.ndarray) -> None:
        self.packed = packed
        self.memory = initial_law_state()

    def update(self, estimate: Estimate, dt_s: float) -> BrakeRequest:
        torque, side = law_update(self.packed, self.memory, self.table, estimate.roll_rad,
                                  estimate.roll_rate_radps, estimate.ltr, dt_s)
        return BrakeRequest(torque, side) if side else NO_BRAKING

    def reset(self) -> None:
        self.memory[:] = initial_law_state()


class NoControl(_Law):
    """The open-loop reference: never brakes."""

    name = "none"

    def __init__(self) -> None:
        packed = np.zeros(NLP)
        packed[LP_CODE] = LAW_CODES["none"]
        super().__init__(packed)


class PidLaw(_Law):
    """Threshold PID on |LTR| or |roll|; the integral belongs to one side and restarts when the side changes."""

    def __init__(self, name: str, signal: str, gains: PidGains) -> None:
        if (name, signal) not in (("pid-ltr", "ltr"), ("pid-roll", "roll_rad")):
            raise ValueError(f"PID law {name!r} on {signal!r}; expected pid-ltr on ltr or pid-roll on roll_rad")
        packed = np.zeros(NLP)
        packed[LP_CODE] = LAW_CODES[name]
        packed[LP_PID:LP_PID + NPG] = pack_gains(gains)
        super().__init__(packed)
        self.name, self.signal, self.gains = name, signal, gains


class FuzzyLaw(_Law):
    """Mamdani law of spec 7.4 read from its precomputed surface: T = max(u, 0) T_max on the outer side."""

    name = "fuzzy"

    def __init__(self, config: FuzzyConfig, torque_max_Nm: float) -> None:
        packed = np.zeros(NLP)
        packed[LP_CODE] = LAW_CODES["fuzzy"]
        packed[[LP_ROLL_REF, LP_ROLL_NORM, LP_RATE_NORM, LP_TMAX]] = (
            config.roll_ref_rad, config.roll_norm_rad, config.roll_rate_norm_radps, torque_max_Nm)
        super().__init__(packed)
        self.config = config
        self.torque_max_Nm = torque_max_Nm
        self.surface = FuzzySurface(config.surface_points)
        self.table = self.surface.table

    def inputs(self, estimate: Estimate) -> tuple[float, float]:
        """Normalised (e, ė): roll beyond the reference, and roll rate away from upright."""
        c = self.config
        roll = estimate.roll_rad
        return ((abs(roll) - c.roll_ref_rad) / c.roll_norm_rad,
                math.copysign(1.0, roll) * estimate.roll_rate_radps / c.roll_rate_norm_radps)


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
