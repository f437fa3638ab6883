"""PID in parallel form for threshold-activated rollover laws: dt passed in every call, no wall clock.

u = K_p e + K_i ∫e dt + K_d dy_f/dt, with e = max(y - y_th, 0) (spec 7.3). The derivative acts on the
measurement y through a first-order filter (time constant (K_d/K_p)/N), so crossing the threshold gives no
kick and the filter is already settled when the law activates. Anti-windup: the integral stops while the
output is saturated in the direction the error pushes it, and bleeds away while the law is inactive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class PidGains:
    """Parallel-form gains, activation threshold and limits (units of the loop: e.g. N·m per unit LTR)."""

    kp: float
    ki: float
    kd: float
    threshold: float = 0.0
    derivative_filter_n: float = 10.0
    output_min: float = 0.0
    output_max: float = math.inf
    integral_bleed_tau_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "threshold", "derivative_filter_n", "integral_bleed_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"PID {name} must be a finite number >= 0, got {value!r}")
        if self.derivative_filter_n == 0.0 or self.integral_bleed_tau_s == 0.0:
            raise ValueError("PID derivative_filter_n and integral_bleed_tau_s must be > 0")
        if self.kd > 0.0 and self.kp == 0.0:
            raise ValueError("PID with kd > 0 needs kp > 0 (the derivative filter is (kd/kp)/N)")
        if not self.output_min < self.output_max:
            raise ValueError(f"PID output_min {self.output_min} must be < output_max {self.output_max}")

    @property
    def derivative_filter_tau_s(self) -> float:
        """Time constant of the first-order filter on the measurement's derivative."""
        return (self.kd / self.kp) / self.derivative_filter_n if self.kd > 0.0 else 0.0

    def scaled(self, gain: float = 1.0, time: float = 1.0) -> "PidGains":
        """Gains with output scaled by `gain` and time by `time` (K_i ~ 1/time, K_d ~ time), for similitude."""
        fields = dict(self.__dict__)
        fields.update(
            kp=self.kp * gain,
            ki=self.ki * gain / time,
            kd=self.kd * gain * time,
            output_min=self.output_min * gain,
            output_max=self.output_max * gain,
            integral_bleed_tau_s=self.integral_bleed_tau_s * time,
        )
        return PidGains(**fields)


@dataclass
class PidState:
    """What a PID remembers between calls: the I term (output units), the filtered rate, the last y."""

    integral: float = 0.0
    rate: float = 0.0
    last_measurement: float = math.nan


@dataclass
class Pid:
    """A PID with its state; `update(y, dt_s)` returns the output, `reset()` forgets the past."""

    gains: PidGains
    state: PidState = field(default_factory=PidState)

    def reset(self) -> None:
        """Forget the integral, the derivative filter and the last measurement."""
        self.state = PidState()

    @property
    def active(self) -> bool:
        """True while the last measurement was above the activation threshold."""
        return self.state.last_measurement > self.gains.threshold

    def update(self, measurement: float, dt_s: float) -> float:
        """Advance one step of dt_s with the new measurement and return the limited output."""
        if not dt_s > 0.0:
            raise ValueError(f"PID dt_s must be > 0, got {dt_s!r}")
        g, s = self.gains, self.state
        if s.last_measurement == s.last_measurement:  # not NaN: a previous sample exists
            raw_rate = (measurement - s.last_measurement) / dt_s
            tau = g.derivative_filter_tau_s
            s.rate += (raw_rate - s.rate) * dt_s / (tau + dt_s)
        s.last_measurement = measurement
        error = measurement - g.threshold
        if error <= 0.0:
            s.integral *= math.exp(-dt_s / g.integral_bleed_tau_s)
            return min(max(s.integral, g.output_min), g.output_max)
        p_term = g.kp * error
        d_term = g.kd * s.rate
        step = g.ki * error * dt_s
        if p_term + s.integral + step + d_term < g.output_max:
            s.integral = min(s.integral + step, g.output_max)
        return min(max(p_term + s.integral + d_term, g.output_min), g.output_max)
