"""The built-in laws (none, pid-ltr, pid-roll, fuzzy) as implementations of rig.control.interface.

Each adapter runs its law's one compiled kernel (rig.control.laws.law_update) on the ControllerEstimate
and spreads the one-sided request over the wheels with the allocation's distribution rule
(rig.control.allocation.distribute: outer front, k_r on the outer rear). Run by name, a built-in law
takes the compiled path instead (rig.control.controller.controller_step, the batched SIL); run as a
class (`--controller rig.control.builtin:PidLtr`) it takes the path of any plain-Python controller.
tests/rig/control/test_user_controller.py checks that the two give the same peaks.

Settings: the rig's controller file as a mapping (the layout of rig/control/defaults.toml, designed on
its reference car and moved to the car by similitude), a ControllerConfig, or None (or an empty table) for the shipped file.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from rig.control.allocation import distribute, pack_allocation
from rig.control.config import ControllerConfig, config_from_dict, load_config
from rig.control.laws import make_law
from rig.control.interface import ControllerEstimate


def builtin_config(settings: Mapping | ControllerConfig | None, source: str = "controller settings"):
    """The rig's controller settings from a mapping (a parsed controller file), an object or None (shipped)."""
    if not settings:
        return load_config()
    if isinstance(settings, ControllerConfig):
        return settings
    return config_from_dict(dict(settings), source)


class _Builtin:
    law_name = ""

    def __init__(self, params, config: Mapping | ControllerConfig | None = None) -> None:
        self.config = builtin_config(config).for_car(params)
        self.law = make_law(self.law_name, self.config, params)
        self._alloc = pack_allocation(params.brake, self.config.allocation)
        self._wheels = np.zeros(4)

    def reset(self) -> None:
        self.law.reset()

    def update(self, estimate: ControllerEstimate, dt_s: float) -> np.ndarray:
        request = self.law.update(estimate, dt_s)
        distribute(self._alloc, request.torque_Nm, request.side, self._wheels)
        return self._wheels


class NoControl(_Builtin):
    """The open-loop reference: never brakes."""

    law_name = "none"


class PidLtr(_Builtin):
    """Threshold PID on |LTR| (rig.control.pid), on the outer side."""

    law_name = "pid-ltr"


class PidRoll(_Builtin):
    """Threshold PID on |roll|, on the outer side."""

    law_name = "pid-roll"


class Fuzzy(_Builtin):
    """The Mamdani law of spec 7.4 read from its surface, on the outer side."""

    law_name = "fuzzy"


BUILTINS = {cls.law_name: cls for cls in (NoControl, PidLtr, PidRoll, Fuzzy)}
