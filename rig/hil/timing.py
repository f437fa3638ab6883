"""Timing of a fixed-rate run: the per-tick figures the loop records, their summary and the budget verdict.

Per tick (columns of the trace): wake lateness (wake - deadline), compute (wake to the last command
frame sent), sensor age at use (newest sensor frame's arrival to the controller step), sensor-frame-to-
brake-frame latency (that arrival to the BRAKE_CMD send that carries the decision made on it: ticks with
a fresh sample only), overrun (the tick ended after the next deadline) and deadlines skipped before the
tick. Ticks without a fresh sample (the car's frames came late or not at all: the brake frame repeats
the last decision) are counted apart, `samples_missed`: they are the car's lateness, not the rig's
latency; counted into the latency they made its p99 the car's jitter (measured: `rig demo` on a loaded
machine, fresh ticks p99 0.82 ms, the 6-12 % ticks without a fresh sample 1-130 ms, p99 of all 19-127 ms). `summarize` turns them into percentiles, counts and
the longest run of consecutive overruns, and says whether the run kept its `TimingBudget`.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from rollover.settings import bounded, check_fields

PERCENTILES = (50, 90, 99, 99.9)


@dataclass(frozen=True)
class TimingBudget:
    """Limits a run must keep; None for a limit in seconds means the default fraction of the period."""

    max_p99_wake_lateness_s: float | None = field(default=None, metadata=bounded(  # default: 0.5 period
        1e-6, 1.0, "s", "a budget between a microsecond and a second"))
    max_p99_latency_s: float | None = field(default=None, metadata=bounded(  # sensor frame to brake frame; 1 period
        1e-6, 1.0, "s", "a budget between a microsecond and a second"))
    max_overrun_fraction: float = field(default=0.01, metadata=bounded(0.0, 1.0, "", "a fraction of the ticks"))
    max_consecutive_overruns: int = field(default=5, metadata=bounded(
        0, 1000, "ticks", "a second at 1 kHz: longer is a stalled loop, not a budget"))
    # a plain-Python controller's update (rig.control.interface): default a quarter of the period, the rest
    # of the tick is the loop's own; that many overruns in a row release the brakes and end the run
    max_controller_compute_s: float | None = field(default=None, metadata=bounded(
        1e-6, 1.0, "s", "a budget between a microsecond and a second"))
    max_consecutive_controller_overruns: int = field(default=5, metadata=bounded(
        1, 1000, "steps", "a second at 1 kHz: longer is a stalled controller, not a budget"))

    def __post_init__(self) -> None:
        check_fields(self, "loop.budget")
        for name in ("max_p99_wake_lateness_s", "max_p99_latency_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"timing budget {name} must be > 0 s, got {value!r}")
        if not 0 <= self.max_overrun_fraction <= 1:
            raise ValueError(f"timing budget max_overrun_fraction must be in [0, 1], got {self.max_overrun_fraction!r}")
        if self.max_consecutive_overruns < 0:
            raise ValueError(f"timing budget max_consecutive_overruns must be >= 0, got {self.max_consecutive_overruns}")

    def resolved(self, period_s: float) -> dict[str, float]:
        """The limits in seconds and counts for a loop of this period."""
        return {
            "max_p99_wake_lateness_s": self.max_p99_wake_lateness_s or 0.5 * period_s,
            "max_p99_latency_s": self.max_p99_latency_s or 1.0 * period_s,
            "max_overrun_fraction": self.max_overrun_fraction,
            "max_consecutive_overruns": self.max_consecutive_overruns,
            "max_controller_compute_s": self.max_controller_compute_s or 0.25 * period_s,
            "max_consecutive_controller_overruns": self.max_consecutive_controller_overruns,
        }


def distribution(values: np.ndarray) -> dict[str, float | int | None]:
    """Count, mean, percentiles and max of the finite values (None when there are none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    out: dict[str, float | int | None] = {"n": int(v.size)}
    if v.size == 0:
        out.update({"mean": None, **{f"p{p:g}": None for p in PERCENTILES}, "max": None})
        return out
    out["mean"] = float(v.mean())
    for p, q in zip(PERCENTILES, np.percentile(v, PERCENTILES)):
        out[f"p{p:g}"] = float(q)
    out["max"] = float(v.max())
    return out


def longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of consecutive True values."""
    f = np.asarray(flags, dtype=bool)
    if not f.any():
        return 0
    edges = np.diff(np.concatenate([[0], f.view(np.int8), [0]]))
    return int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())


def summarize(trace: Mapping[str, np.ndarray], period_s: float, budget: TimingBudget = TimingBudget(),
              controller: Mapping | None = None) -> dict:
    """The timing summary of a run from its per-tick columns, with the budget verdict.

    controller: a plain-Python controller's compute record (rig.control.guard.ControllerGuard.summary plus
    the distribution of its times under "compute_s"), kept as summary["controller"] and held to the budget."""
    lateness = np.asarray(trace["wake_lateness_s"], dtype=float)
    overrun = np.asarray(trace["overrun"], dtype=bool)
    skipped = np.asarray(trace["skipped_deadlines"], dtype=np.int64)
    ticks = int(lateness.size)
    summary = {
        "ticks": ticks,
        "period_s": period_s,
        "rate_hz": 1.0 / period_s,
        "wake_lateness_s": distribution(lateness),
        "compute_s": distribution(trace["compute_s"]),
        "sensor_age_s": distribution(trace["sensor_age_s"]),
        "sensor_to_brake_latency_s": distribution(trace["sensor_to_brake_s"]),
        "samples_missed": int(np.isnan(np.asarray(trace["sensor_age_s"], dtype=float)).sum()),
        "overruns": int(overrun.sum()),
        "overrun_fraction": float(overrun.mean()) if ticks else 0.0,
        "longest_overrun_run": longest_run(overrun),
        "wakeups_later_than_period": int((lateness > period_s).sum()),
        "skipped_deadlines": int(skipped.sum()),
        "overrun_policy": "skip: at most one late tick, older deadlines dropped and counted",
    }
    if "t_mono_s" in trace and ticks > 1:
        t = np.asarray(trace["t_mono_s"], dtype=float)
        summary["achieved_rate_hz"] = float((ticks - 1) / (t[-1] - t[0])) if t[-1] > t[0] else None
    if controller is not None:
        summary["controller"] = dict(controller)
    limits = budget.resolved(period_s)
    summary["budget"] = {"limits": limits, **verdict(summary, limits)}
    return summary


def verdict(summary: Mapping, limits: Mapping[str, float]) -> dict:
    """Whether the summary keeps the limits, and a sentence for every limit it broke."""
    broken = []
    late = summary["wake_lateness_s"]["p99"]
    if late is not None and late > limits["max_p99_wake_lateness_s"]:
        broken.append(f"p99 wake lateness {late * 1e6:.0f} us > {limits['max_p99_wake_lateness_s'] * 1e6:.0f} us")
    lat = summary["sensor_to_brake_latency_s"]["p99"]
    if lat is not None and lat > limits["max_p99_latency_s"]:
        broken.append(f"p99 sensor-to-brake latency {lat * 1e6:.0f} us > {limits['max_p99_latency_s'] * 1e6:.0f} us")
    if summary["overrun_fraction"] > limits["max_overrun_fraction"]:
        broken.append(f"overruns {summary['overrun_fraction']:.2%} of ticks > {limits['max_overrun_fraction']:.2%}")
    if summary["longest_overrun_run"] > limits["max_consecutive_overruns"]:
        broken.append(f"{summary['longest_overrun_run']} consecutive overruns > {limits['max_consecutive_overruns']}")
    ctrl = summary.get("controller")
    if ctrl is not None and "max_controller_compute_s" in limits:
        p99, limit = ctrl["compute_s"]["p99"], limits["max_controller_compute_s"]
        if p99 is not None and p99 > limit:
            broken.append(f"p99 compute of controller {ctrl['controller']} {p99 * 1e6:.0f} us > {limit * 1e6:.0f} us")
    return {"within_budget": not broken, "broken": broken}


def budget_to_dict(budget: TimingBudget) -> dict:
    """JSON-able budget as configured (None = default fraction of the period)."""
    return asdict(budget)


def describe(summary: Mapping) -> list[str]:
    """A few human-readable lines of a timing summary (microseconds at the edge)."""
    def us(d: Mapping, key: str) -> str:
        v = d.get(key)
        return "-" if v is None else f"{v * 1e6:.0f}"
    lines = []
    for key, label in (("wake_lateness_s", "wake lateness"), ("compute_s", "compute"),
                       ("sensor_age_s", "sensor age at use"), ("sensor_to_brake_latency_s", "sensor->brake latency")):
        d = summary[key]
        lines.append(f"{label:<22} p50 {us(d, 'p50'):>6}  p99 {us(d, 'p99'):>6}  max {us(d, 'max'):>7} us")
    if "samples_missed" in summary:
        lines.append(f"{'samples missed':<22} {summary['samples_missed']} ticks without a fresh sensor sample "
                     f"(the car's frames late; {summary['samples_missed'] / max(summary['ticks'], 1):.1%})")
    lines.append(f"{'overruns':<22} {summary['overruns']} of {summary['ticks']} ticks "
                 f"(longest run {summary['longest_overrun_run']}), {summary['skipped_deadlines']} deadlines skipped")
    b = summary["budget"]
    lines.append("timing budget kept" if b["within_budget"] else "TIMING BUDGET BROKEN: " + "; ".join(b["broken"]))
    return lines
