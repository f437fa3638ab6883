"""The validation report's figures: per run and channel, measured against simulated inside the ISO/TS 18571
corridors with the error below; per run the inputs the model was driven with; per test of repeated runs the
corridor of the measurements.

Every figure is saved as PNG (for the HTML page, inlined), SVG and PDF (vector, for a paper) under the same
stem, at the report's full text width. Axes are named with their units in parentheses, "roll angle (deg)",
"LTR (-)" for the dimensionless load transfer ratio; time is seconds since the run's t = 0 (its maneuver's
start, run.json t0_epoch_s). Angles and rates are shown in degrees at this edge only.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sim  # noqa: E402

from .analysis import RunAnalysis  # noqa: E402
from .config import ValidationConfig  # noqa: E402
from .report_document import repeat_groups  # noqa: E402

DEG = 180.0 / math.pi
DISPLAY = {"roll_rad": ("deg", DEG), "roll_rate_radps": ("deg/s", DEG), "yaw_rate_radps": ("deg/s", DEG)}
TITLES = {"roll_rad": "roll angle", "roll_rate_radps": "roll rate", "ay_mps2": "lateral acceleration",
          "yaw_rate_radps": "yaw rate", "ltr_est": "LTR",
          **{f"wheel_speed_{w}_radps": f"wheel speed {w}" for w in sim.WHEELS}}
TIME_LABEL = "time since the run's start t = 0 (s)"
FORMATS = ("png", "svg", "pdf")
WIDTH_IN = 10.0  # the report's text width; PNG at PNG_DPI is 1000 px wide
PNG_DPI = 100


def display(channel: str, unit: str) -> tuple[str, float]:
    """(unit shown, factor from SI) of a channel; a ratio's unit "1" is shown as "-"."""
    unit, k = DISPLAY.get(channel, (unit, 1.0))
    return ("-" if unit == "1" else unit), k


def axis_label(channel: str, unit: str) -> str:
    """'roll angle (deg)', 'LTR (-)': the channel's name and its display unit."""
    return f"{TITLES.get(channel, channel)} ({display(channel, unit)[0]})"


@dataclass(frozen=True)
class Figure:
    """One figure in its three files; `section` is where the report shows it ("run1", "corridor",
    "corridor2"), `kind` what it shows ("channel", "inputs", "corridor")."""

    stem: str
    section: str
    kind: str
    channel: str | None
    png: Path
    svg: Path
    pdf: Path

    def files(self) -> tuple[Path, Path, Path]:
        return self.png, self.svg, self.pdf


def _save(fig, plot_dir: Path, stem: str, section: str, kind: str, channel: str | None) -> Figure:
    fig.tight_layout()
    paths = {ext: plot_dir / f"{stem}.{ext}" for ext in FORMATS}
    # text stays text (SVG) and TrueType (PDF), editable in a paper; no creation date: a run gives the same files
    with matplotlib.rc_context({"svg.fonttype": "none", "pdf.fonttype": 42, "svg.hashsalt": stem}):
        for ext, path in paths.items():
            fig.savefig(path, dpi=PNG_DPI, metadata={"Date": None} if ext in ("svg", "pdf") else None)
    plt.close(fig)
    return Figure(stem, section, kind, channel, paths["png"], paths["svg"], paths["pdf"])


def plot_channel(a: RunAnalysis, name: str, config: ValidationConfig, plot_dir: Path, stem: str,
                 section: str) -> Figure:
    """Measured and simulated as scored, inside the inner and outer corridors; the error below."""
    grid, m, s = a.series[name]
    unit, k = display(name, a.measured[name].unit)
    norm = float(np.max(np.abs(m)))
    inner, outer = config.iso18571.a0 * norm, config.iso18571.b0 * norm
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(WIDTH_IN, 5.4), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1.3]})
    ax.fill_between(grid, (m - outer) * k, (m + outer) * k, color="0.92", label="ISO 18571 outer corridor")
    ax.fill_between(grid, (m - inner) * k, (m + inner) * k, color="0.78", label="ISO 18571 inner corridor")
    ax.plot(grid, m * k, color="C0", lw=1.0, label="measured")
    ax.plot(grid, s * k, color="C3", lw=1.0, ls="--", label="simulated")
    sc = a.scores[name]
    ax.set_title(f"{TITLES.get(name, name)}, {a.source.label}: R = {sc.iso.overall:.3f} ({sc.iso.grade})",
                 fontsize=10)
    ax.set_ylabel(axis_label(name, a.measured[name].unit))
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    ax_err.plot(grid, (s - m) * k, color="C2", lw=0.8)
    ax_err.axhline(0, color="0.5", lw=0.6)
    ax_err.set_ylabel(f"sim - meas ({unit})", fontsize=9)
    ax_err.set_xlabel(TIME_LABEL)
    ax_err.grid(alpha=0.3)
    return _save(fig, plot_dir, stem, section, "channel", name)


def plot_inputs(a: RunAnalysis, plot_dir: Path, stem: str, section: str) -> Figure:
    """What drove the model: the measured road-wheel angle, the brake torque per wheel commanded (BRAKE_CMD
    through the car's PWM map) and delivered (the model's brake actuator: lag, rate limit, delay), and the
    speed measured (mean wheel speed times the wheel radius) against the simulated."""
    inp, res = a.measured.inputs, a.simulated.result
    t_sim = a.simulated.t_s + a.alignment.offset_s
    fig, (ax_s, ax_b, ax_v) = plt.subplots(3, 1, figsize=(WIDTH_IN, 7.0), sharex=True)
    ax_s.plot(inp.steer_t_s, inp.steer_rad * DEG, color="C0", lw=1.0, label="measured (STEER_MEAS)")
    ax_s.plot(t_sim, res["steer_rad"] * DEG, color="C3", lw=0.8, ls="--", label="model input")
    ax_s.set_ylabel("road-wheel angle (deg)")
    ax_s.set_title(f"inputs, {a.source.label}", fontsize=10)
    for i, w in enumerate(sim.WHEELS):
        ax_b.step(inp.brake_t_s, inp.brake_torque_cmd_Nm[:, i], where="post", color=f"C{i}", lw=1.0,
                  label=f"{w} commanded")
        ax_b.plot(t_sim, res[f"brake_torque_{w}_Nm"], color=f"C{i}", lw=0.8, ls="--", label=f"{w} delivered (model)")
    ax_b.set_ylabel("brake torque (N m)")
    ax_b.legend(fontsize=7, ncol=4, loc="upper right")
    radius = a.source.car.wheel.radius_m
    wheels = [a.measured[f"wheel_speed_{w}_radps"] for w in sim.WHEELS]
    ax_v.plot(wheels[0].t_s, np.mean([w.values for w in wheels], axis=0) * radius, color="C0", lw=1.0,
              label="measured (mean wheel speed x radius)")
    ax_v.plot(t_sim, res["speed_mps"], color="C3", lw=0.8, ls="--", label="simulated")
    ax_v.set_ylabel("speed (m/s)")
    ax_v.set_xlabel(TIME_LABEL)
    for ax in (ax_s, ax_v):
        ax.legend(fontsize=8, loc="upper right")
    for ax in (ax_s, ax_b, ax_v):
        ax.grid(alpha=0.3)
        ax.set_xlim(a.measured.t_start_s, a.measured.t_end_s)
    return _save(fig, plot_dir, stem, section, "inputs", None)


def plot_corridor(analyses: Sequence[RunAnalysis], name: str, plot_dir: Path, stem: str, section: str) -> Figure:
    """Repeated runs: every measured run, their mean +/- 2 sigma, and the simulations' mean."""
    grid = analyses[0].series[name][0]
    meas = np.stack([np.interp(grid, a.series[name][0], a.series[name][1]) for a in analyses])
    simu = np.stack([np.interp(grid, a.series[name][0], a.series[name][2]) for a in analyses])
    _, k = display(name, analyses[0].measured[name].unit)
    mean, std = meas.mean(0), meas.std(0, ddof=1)
    fig, ax = plt.subplots(figsize=(WIDTH_IN, 4.2))
    ax.fill_between(grid, (mean - 2 * std) * k, (mean + 2 * std) * k, color="C0", alpha=0.2,
                    label="measured mean +/- 2 sigma")
    for i, row in enumerate(meas):
        ax.plot(grid, row * k, color="C0", lw=0.5, alpha=0.6, label="measured runs" if i == 0 else None)
    ax.plot(grid, mean * k, color="C0", lw=1.2, label="measured mean")
    ax.plot(grid, simu.mean(0) * k, color="C3", lw=1.2, ls="--", label="simulated mean")
    ax.set_title(f"{TITLES.get(name, name)}: {len(analyses)} runs", fontsize=10)
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(axis_label(name, analyses[0].measured[name].unit))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, plot_dir, stem, section, "corridor", name)


def write_figures(analyses: Sequence[RunAnalysis], config: ValidationConfig, plot_dir: Path) -> list[Figure]:
    """All figures: per run its inputs and each channel, then the corridors over each test's repeats."""
    out = []
    for i, a in enumerate(analyses):
        section = f"run{i + 1}"
        out.append(plot_inputs(a, plot_dir, f"{section}_inputs", section))
        for name in config.channels.report:
            out.append(plot_channel(a, name, config, plot_dir, f"{section}_{name}", section))
    groups = [g for g in repeat_groups(analyses) if len(g) > 1]
    for n, g in enumerate(groups):
        section = "corridor" if len(groups) == 1 and len(g) == len(analyses) else f"corridor{n + 1}"
        for name in config.channels.report:
            out.append(plot_corridor([analyses[i] for i in g], name, plot_dir, f"{section}_{name}", section))
    return out
