"""A sliding-mode brake law on the load transfer ratio.

Sliding surface on the side the car loads (s_side = sign(LTR)):
    sigma = |LTR| - ltr_ref + lambda * d|LTR|/dt
with d|LTR|/dt from the estimate's LTR through a first-order filter (time constant `rate_filter_tau_s`).
sigma > 0 means the car is heading past ltr_ref faster than the surface allows; the law drives sigma
back to zero with the outer-side torque T = T_max * sat(sigma / boundary), a boundary layer of width
`boundary` instead of the discontinuous switch (no chattering on a brake that takes 20 ms to respond).
Times are at the SUV's scale and Froude-scaled to the car (x sqrt(lambda_L)).

    rig sil --controller examples/controllers/sliding_mode.py:SlidingModeLtr --compare
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rig.control.interface import ControllerEstimate, setting, settings


@dataclass(frozen=True)
class SlidingModeSettings:
    ltr_ref: float = setting(0.55, 0.0, 1.0, "", "the |LTR| the surface holds the car to")
    lambda_s: float = setting(0.08, 0.0, 1.0, "s", "weight of the LTR rate on the surface (SUV scale)")
    boundary: float = setting(0.15, 1e-3, 1.0, "", "boundary layer width in sigma")
    rate_filter_tau_s: float = setting(0.02, 1e-4, 1.0, "s", "LTR-rate filter (SUV scale)")
    rear_share: float = setting(0.5, 0.0, 1.0, "", "outer-rear share of the outer-front torque")


class SlidingModeLtr:
    name = "sliding-mode"

    def __init__(self, params, config) -> None:
        s = self.settings = settings(SlidingModeSettings, config, "sliding-mode settings")
        time = 1.0 if params.name == "suv" else math.sqrt(params.scale.length_ratio)
        self.lam, self.tau = s.lambda_s * time, s.rate_filter_tau_s * time
        self.t_max = float(params.brake.torque_max_front_Nm)
        self.reset()

    def reset(self) -> None:
        self.last, self.rate = math.nan, 0.0

    def update(self, est: ControllerEstimate, dt_s: float):
        y = abs(est.ltr)
        if self.last == self.last:
            self.rate += ((y - self.last) / dt_s - self.rate) * dt_s / (self.tau + dt_s)
        self.last = y
        sigma = y - self.settings.ltr_ref + self.lam * self.rate
        if not sigma > 0.0 or est.ltr == 0.0:
            return (0.0, 0.0, 0.0, 0.0)
        t = self.t_max * min(sigma / self.settings.boundary, 1.0)
        rear = self.settings.rear_share * t
        return (0.0, t, 0.0, rear) if est.ltr > 0.0 else (t, 0.0, rear, 0.0)
