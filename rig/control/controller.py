"""The rollover controller: estimator -> law -> allocation, one `step` per tick of its own rate.

The same object runs around the simulation, inside the CAN loop and over logged sensor data.
"""
from __future__ import annotations

from dataclasses import dataclass

from rig.control.allocation import BrakeAllocator, BrakeCommand, BrakeRequest
from rig.control.config import ControllerConfig
from rig.control.laws import make_law
from rig.estimation import Estimate, Estimator, ImuBias, SensorFrame


@dataclass(frozen=True)
class Tick:
    """What one controller step saw and decided."""

    estimate: Estimate
    request: BrakeRequest
    command: BrakeCommand


class RolloverController:
    """One car, one law: `step(frame, dt_s) -> Tick`."""

    def __init__(self, params, law: str, config: ControllerConfig, bias: ImuBias = ImuBias()) -> None:
        self.params = params
        self.config = config
        self.estimator = Estimator(params, config.estimator, bias)
        self.law = make_law(law, config, params)
        self.allocator = BrakeAllocator(params.brake, config.allocation)

    @property
    def period_s(self) -> float:
        return 1.0 / self.config.rate_hz

    def reset(self, bias: ImuBias | None = None) -> None:
        """Start a new run (optionally with a fresh IMU calibration)."""
        self.estimator.reset(bias)
        self.law.reset()

    def step(self, frame: SensorFrame, dt_s: float) -> Tick:
        """Estimate from the frame, ask the law, allocate to wheels and duties."""
        estimate = self.estimator.update(frame, dt_s)
        request = self.law.update(estimate, dt_s)
        return Tick(estimate, request, self.allocator.command(request, estimate.slip_ratio))
