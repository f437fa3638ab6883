"""Time alignment of simulated against measured signals by cross-correlation."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal as sps


@dataclass(frozen=True)
class Alignment:
    """The offset that best lines the simulation up with the measurement."""

    offset_s: float  # > 0: the measurement lags the simulation; simulated times are moved later by this
    correlation: float  # normalised cross-correlation at the offset
    channel: str


def xcorr_offset(measured: np.ndarray, simulated: np.ndarray, dt_s: float, max_lag_s: float,
                 channel: str = "") -> Alignment:
    """Offset of `measured` behind `simulated` (same uniform grid), with parabolic sub-sample refinement."""
    m = np.asarray(measured, float) - np.mean(measured)
    s = np.asarray(simulated, float) - np.mean(simulated)
    if m.shape != s.shape or m.size < 3:
        raise ValueError(f"alignment needs two equal 1-D signals of 3+ samples, got {m.shape} and {s.shape}")
    norm = float(np.sqrt(np.sum(m * m) * np.sum(s * s)))
    if norm == 0.0:
        return Alignment(0.0, 0.0, channel)
    xc = sps.correlate(m, s, mode="full", method="fft") / norm  # xc[lag] = sum m[i + lag] s[i]
    lags = sps.correlation_lags(m.size, s.size, mode="full")
    max_lag = int(round(max_lag_s / dt_s))
    sel = np.flatnonzero(np.abs(lags) <= max_lag)
    k = sel[np.argmax(xc[sel])]
    frac = 0.0
    if sel[0] < k < sel[-1]:
        y0, y1, y2 = xc[k - 1], xc[k], xc[k + 1]
        denom = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / denom if denom < 0 else 0.0
    return Alignment(float((lags[k] + frac) * dt_s), float(xc[k]), channel)
