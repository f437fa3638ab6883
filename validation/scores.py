"""Per-channel agreement of simulation with measurement, and the configured pass rules.

Per channel: RMSE, NRMSE (RMSE over the measured range), the measured peak (largest |value|, with
its sign) and the simulated peak of the same lobe (scores.same_lobe_peak), their times, the
peak-time error (simulated minus measured), Pearson r and the ISO/TS 18571 rating. Repeated runs are summarised by the mean, standard deviation and
minimum of every figure over the runs.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from . import iso18571
from .config import PassConfig

FIGURES = ("rmse", "nrmse", "peak_measured", "peak_simulated", "peak_time_error_s", "pearson_r",
           "iso_corridor", "iso_phase", "iso_magnitude", "iso_slope", "iso_overall")


@dataclass(frozen=True)
class ChannelScore:
    """How well one simulated channel matches its measurement."""

    channel: str
    unit: str
    n_samples: int
    rate_hz: float
    rmse: float
    nrmse: float
    peak_measured: float
    peak_simulated: float
    peak_time_measured_s: float
    peak_time_simulated_s: float
    pearson_r: float
    iso: iso18571.Rating

    @property
    def peak_time_error_s(self) -> float:
        return self.peak_time_simulated_s - self.peak_time_measured_s

    def figure(self, name: str) -> float:
        """A figure by its FIGURES name."""
        if name.startswith("iso_"):
            return float(getattr(self.iso, name[4:]))
        return float(getattr(self, name))

    def as_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ("channel", "unit", "n_samples", "rate_hz", "rmse", "nrmse",
                                             "peak_measured", "peak_simulated", "peak_time_measured_s",
                                             "peak_time_simulated_s", "peak_time_error_s", "pearson_r")}
        out["iso18571"] = self.iso.as_dict()
        return out


def lobe(x: np.ndarray, k: int, widen: float = 0.25) -> slice:
    """The lobe of x around sample k (where x keeps the sign of x[k]), widened by `widen` of its length each side."""
    sign = np.sign(x[k]) or 1.0
    same = sign * x > 0
    lo = k
    while lo > 0 and same[lo - 1]:
        lo -= 1
    hi = k
    while hi < x.size - 1 and same[hi + 1]:
        hi += 1
    pad = int(round(widen * (hi - lo + 1)))
    return slice(max(0, lo - pad), min(x.size, hi + pad + 1))


def same_lobe_peak(t_s: np.ndarray, measured: np.ndarray, simulated: np.ndarray) -> tuple[float, float, float, float]:
    """(measured peak, its time, simulated peak of the same lobe, its time).

    The measured peak is the largest |value|; the simulated one is the simulation's extreme of the same
    sign within that measured lobe (widened by a quarter each side for a time shift), so a simulation whose
    largest lobe is the other one is not compared with the wrong lobe (+5.5 against -5.5 m/s^2)."""
    k = int(np.argmax(np.abs(measured)))
    sign = np.sign(measured[k]) or 1.0
    window = lobe(measured, k)
    j = window.start + int(np.argmax(sign * simulated[window]))
    return float(measured[k]), float(t_s[k]), float(simulated[j]), float(t_s[j])


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson r, 0 when either signal is constant."""
    a = a - a.mean()
    b = b - b.mean()
    denom = math.sqrt(float(np.sum(a * a) * np.sum(b * b)))
    return float(np.sum(a * b) / denom) if denom > 0 else 0.0


def score_channel(channel: str, unit: str, t_s: np.ndarray, measured: np.ndarray, simulated: np.ndarray,
                  iso_params: iso18571.IsoParams = iso18571.IsoParams()) -> ChannelScore:
    """All figures of one channel on one uniform grid t_s."""
    t_s, m, s = (np.asarray(a, float) for a in (t_s, measured, simulated))
    if not (t_s.shape == m.shape == s.shape):
        raise ValueError(f"{channel}: time, measured and simulated differ in shape")
    dt = float(np.mean(np.diff(t_s)))
    err = s - m
    rmse = float(np.sqrt(np.mean(err * err)))
    span = float(np.max(m) - np.min(m))
    pm, tm, ps, tp = same_lobe_peak(t_s, m, s)
    return ChannelScore(channel, unit, int(t_s.size), 1.0 / dt, rmse, rmse / span if span > 0 else math.inf,
                        pm, ps, tm, tp, pearson(m, s), iso18571.rate(m, s, dt, iso_params))


def check_pass(scores: Mapping[str, ChannelScore], key: Sequence[str], rules: PassConfig) -> tuple[bool, list[str]]:
    """Whether every key channel meets the rules, and a sentence per failure."""
    floor = iso18571.GRADE_ORDER.index(rules.min_grade)
    failures = []
    for name in key:
        sc = scores[name]
        if iso18571.GRADE_ORDER.index(sc.iso.grade) > floor:
            failures.append(f"{name}: ISO/TS 18571 grade {sc.iso.grade} (R = {sc.iso.overall:.3f}), "
                            f"needs {rules.min_grade} or better")
        if rules.max_nrmse is not None and not sc.nrmse <= rules.max_nrmse:
            failures.append(f"{name}: NRMSE {sc.nrmse:.3f} above {rules.max_nrmse:g}")
        if rules.min_pearson_r is not None and not sc.pearson_r >= rules.min_pearson_r:
            failures.append(f"{name}: Pearson r {sc.pearson_r:.3f} below {rules.min_pearson_r:g}")
    return not failures, failures


def summarise(runs: Sequence[Mapping[str, ChannelScore]]) -> dict[str, dict[str, dict[str, float]]]:
    """channel -> figure -> {mean, std, min, max} over repeated runs (std with ddof=1 for 2+ runs)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for channel in runs[0]:
        out[channel] = {}
        for fig in FIGURES:
            v = np.array([r[channel].figure(fig) for r in runs if channel in r])
            out[channel][fig] = {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if v.size > 1 else 0.0,
                                 "min": float(np.min(v)), "max": float(np.max(v))}
    return out


@dataclass(frozen=True)
class CorridorCheck:
    """Whether the ISO/TS 18571 corridors say anything about a channel's variation.

    The corridors' half-widths are fractions of max|T| (a0 inner, b0 outer), so a signal far from zero
    relative to its variation (a wheel speed of 100 +/- 5 rad/s) has corridors wider than what it does:
    with b0 max|T| at or above the measured range (max T - min T), a simulation anywhere within the
    signal's whole span earns corridor credit, and the grade says little about the dynamics. `offset_ratio`
    is max|T| / (max T - min T) (0.5 for a signal symmetric about zero, 1 for one from zero to its peak);
    `flat_r` the rating a constant at the measured mean reaches, the score one gets for nothing."""

    offset_ratio: float
    outer_over_range: float  # b0 max|T| / (max T - min T)
    flat_r: float
    meaningless: bool  # outer_over_range >= 1

    def as_dict(self) -> dict:
        return {"offset_ratio": self.offset_ratio, "outer_over_range": self.outer_over_range,
                "flat_r": self.flat_r, "meaningless": self.meaningless}

    def sentence(self) -> str:
        """What the report prints beside the score ('' when the corridors are meaningful)."""
        if not self.meaningless:
            return ""
        return (f"corridor wider than the signal's variation (max|T| {self.offset_ratio:.1f} x its range; outer "
                f"corridor {self.outer_over_range:.1f} x the range): a constant at the measured mean scores "
                f"R = {self.flat_r:.3f}")


def corridor_check(t_s: np.ndarray, measured: np.ndarray,
                   iso_params: iso18571.IsoParams = iso18571.IsoParams()) -> CorridorCheck:
    """CorridorCheck of a measured channel on its uniform grid t_s."""
    m = np.asarray(measured, float)
    span = float(np.max(m) - np.min(m))
    peak = float(np.max(np.abs(m)))
    ratio = peak / span if span > 0 else math.inf
    dt = float(np.mean(np.diff(np.asarray(t_s, float))))
    flat = iso18571.rate(m, np.full_like(m, float(np.mean(m))), dt, iso_params).overall
    outer = iso_params.b0 * ratio
    return CorridorCheck(ratio, outer, float(flat), bool(outer >= 1.0))
