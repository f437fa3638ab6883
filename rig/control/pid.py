"""PID in parallel form for threshold-activated rollover laws: dt passed in every call, no wall clock.

u = K_p e + K_i ∫e dt + K_d dy_f/dt, with e = max(y - y_th, 0) (spec 7.3). The derivative acts on the
measurement y through a first-order filter (time constant (K_d/K_p)/N), so crossing the threshold gives no
kick and the filter is already settled when the law activates. Anti-windup: the integral stops while the
output is saturated in the direction the error pushes it, and bleeds away while the law is inactive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from rollover.settings import ALLOW_INF
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit


@dataclass(frozen=True)
class PidGains:
    """Parallel-form gains, activation threshold and limits (units of the loop: e.g. N·m per unit LTR)."""

    kp: float
    ki: float
    kd: float
    threshold: float = 0.0
    derivative_filter_n: float = 10.0
    output_min: float = 0.0
    output_max: float = field(default=math.inf, metadata=ALLOW_INF)  # inf: no upper limit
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


# ---- packed layouts of the compiled PID (one lane: a row of the batch) ----------------------------
PG_KP, PG_KI, PG_KD, PG_TH, PG_TAU_D, PG_OMIN, PG_OMAX, PG_BLEED = range(8)
NPG = 8
PS_INTEGRAL, PS_RATE, PS_LAST = range(3)
NPS = 3


def pack_gains(gains: PidGains) -> np.ndarray:
    """The gains in the compiled layout."""
    return np.array([gains.kp, gains.ki, gains.kd, gains.threshold, gains.derivative_filter_tau_s,
                     gains.output_min, gains.output_max, gains.integral_bleed_tau_s])


def initial_state() -> np.ndarray:
    """No integral, no rate, no previous measurement."""
    return np.array([0.0, 0.0, math.nan])


@njit(cache=True)
def pid_update(G, S, measurement, dt):
    """Advance one step of dt with the new measurement and return the limited output (the one PID)."""
    if S[PS_LAST] == S[PS_LAST]:  # not NaN: a previous sample exists
        raw_rate = (measurement - S[PS_LAST]) / dt
        S[PS_RATE] += (raw_rate - S[PS_RATE]) * dt / (G[PG_TAU_D] + dt)
    S[PS_LAST] = measurement
    error = measurement - G[PG_TH]
    if error <= 0.0:
        S[PS_INTEGRAL] *= math.exp(-dt / G[PG_BLEED])
        return min(max(S[PS_INTEGRAL], G[PG_OMIN]), G[PG_OMAX])
    p_term = G[PG_KP] * error
    d_term = G[PG_KD] * S[PS_RATE]
    step = G[PG_KI] * error * dt
    if p_term + S[PS_INTEGRAL] + step + d_term < G[PG_OMAX]:
        S[PS_INTEGRAL] = min(S[PS_INTEGRAL] + step, G[PG_OMAX])
    return min(max(p_term + S[PS_INTEGRAL] + d_term, G[PG_OMIN]), G[PG_OMAX])


@dataclass(frozen=True)
class PidState:
    """What a PID remembers between calls: the I term (output units), the filtered rate, the last y."""

    integral: float = 0.0
    rate: float = 0.0
    last_measurement: float = math.nan


class Pid:
    """A PID with its state; `update(y, dt_s)` returns the output, `reset()` forgets the past."""

    def __init__(self, gains: PidGains) -> None:
        self.gains = gains
        self.packed = pack_gains(gains)
        self.memory = initial_state()

    @property
    def state(self) -> PidState:
        """A snapshot of the state."""
        return PidState(*self.memory.tolist())

    def reset(self) -> None:
        """Forget the integral, the derivative filter and the last measurement."""
        self.memory[:] = initial_state()

    @property
    def active(self) -> bool:
        """True while the last measurement was above the activation threshold."""
        return self.memory[PS_LAST] > self.gains.threshold

    def update(self, measurement: float, dt_s: float) -> float:
        """Advance one step of dt_s with the new measurement and return the limited output."""
        if not dt_s > 0.0:
            raise ValueError(f"PID dt_s must be > 0, got {dt_s!r}")
        return pid_update(self.packed, self.memory, float(measurement), float(dt_s))
