"""The rig's watch on a plain-Python controller: its compute time per step, overruns, clamped torques.

On the car (`rig run`) a controller written against rig.control.interface runs inside the fixed-rate
loop, so its `update` shares the tick's time. RolloverController measures each call
(`last_compute_s`); ControllerGuard keeps every measurement, counts overruns of the limit (by default a
quarter of the loop period: the tick's own work, the receive side and the frames out take the rest) and
says when `max_consecutive` of them in a row must end the run. It also says when the controller starts
asking for more torque than a wheel can give (the torques are clamped to the limits anyway; the rig
records the episode as a safety event once, not every tick).
"""
from __future__ import annotations

import math

import numpy as np

from rig.control.interface import ControllerFault


class ControllerOverrun(ControllerFault):
    """A plain-Python controller that overran its compute budget too many steps in a row."""


class ControllerGuard:
    """Compute time and clamping of one controller over a run."""

    def __init__(self, name: str, limit_s: float, max_consecutive: int, torque_max_Nm, capacity: int = 1 << 16):
        if not (math.isfinite(limit_s) and limit_s > 0.0):
            raise ValueError(f"controller compute limit must be > 0 s, got {limit_s!r}")
        self.name = name
        self.limit_s = float(limit_s)
        self.max_consecutive = int(max_consecutive)
        self.torque_max_Nm = np.asarray(torque_max_Nm, dtype=float)
        self._times = np.empty(capacity)
        self._chunks: list[np.ndarray] = []
        self._n = 0
        self.overruns = 0
        self.consecutive = 0
        self.longest = 0
        self.clamping = False
        self.clamp_episodes = 0

    def observe(self, compute_s: float, asked_Nm: np.ndarray | None) -> str | None:
        """Record one step; raises ControllerOverrun after max_consecutive overruns in a row. Returns a
        safety-event detail when the controller starts asking above a wheel's limit, else None."""
        if self._n == self._times.size:
            self._chunks.append(self._times)
            self._times = np.empty(self._times.size)
            self._n = 0
        self._times[self._n] = compute_s
        self._n += 1
        if compute_s > self.limit_s:
            self.overruns += 1
            self.consecutive += 1
            self.longest = max(self.longest, self.consecutive)
            if self.max_consecutive and self.consecutive >= self.max_consecutive:
                raise ControllerOverrun(
                    f"controller {self.name} overran its compute budget {self.consecutive} steps in a row (last "
                    f"{compute_s * 1e3:.3f} ms; expected at most {self.limit_s * 1e3:.3f} ms a step)")
        else:
            self.consecutive = 0
        if asked_Nm is None:
            return None
        over = asked_Nm > self.torque_max_Nm
        if over.any():
            if not self.clamping:
                self.clamping = True
                self.clamp_episodes += 1
                worst = int(np.argmax(asked_Nm - self.torque_max_Nm))
                return (f"controller {self.name} asked {asked_Nm[worst]:.4g} N·m on wheel {('fl', 'fr', 'rl', 'rr')[worst]}, "
                        f"above its limit {self.torque_max_Nm[worst]:.4g} N·m: clamped to the limit")
        else:
            self.clamping = False
        return None

    @property
    def times_s(self) -> np.ndarray:
        return np.concatenate([*self._chunks, self._times[:self._n]])

    def summary(self) -> dict:
        """The limit, overruns and clamp episodes (the run's timing adds the distribution of times_s)."""
        return {"controller": self.name, "steps": int(self.times_s.size), "limit_s": self.limit_s,
                "overruns": self.overruns, "longest_overrun_run": self.longest,
                "max_consecutive_overruns": self.max_consecutive, "clamp_episodes": self.clamp_episodes}
