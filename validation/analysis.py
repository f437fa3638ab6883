"""One run from log to scores: read, decode and check, measure, re-simulate, align, score."""
from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy import signal as sps

import sim

from .align import Alignment, xcorr_offset
from .config import ValidationConfig
from .decode import DecodedLog, LogDecoder
from .logs import read_log
from .measured import CHANNEL_FRAMES, Measured, measure
from .resim import Simulated, resimulate
from .rundir import RunSource
from .scores import ChannelScore, check_pass, score_channel
from .window import ManeuverWindow, find_window


@dataclass(frozen=True)
class RunAnalysis:
    """Everything a report says about one run."""

    source: RunSource
    decoded: DecodedLog
    measured: Measured
    simulated: Simulated
    alignment: Alignment
    scores: Mapping[str, ChannelScore]
    series: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # channel -> (grid, measured, simulated) as scored
    filtered_hz: Mapping[str, float]  # channel -> low-pass corner applied before scoring (0: none)
    passed: bool
    failures: list[str]
    timings_s: dict[str, float] = field(default_factory=dict)
    window: ManeuverWindow | None = None  # t = 0 and the scored window, and how they were found



def _grid(t_s: np.ndarray, resample_hz: float) -> np.ndarray:
    if resample_hz <= 0:
        return t_s
    n = int(np.floor((t_s[-1] - t_s[0]) * resample_hz + 1e-9)) + 1
    return t_s[0] + np.arange(n) / resample_hz


def lowpass(x: np.ndarray, corner_hz: float, rate_hz: float) -> np.ndarray:
    """Zero-phase 2nd-order Butterworth low-pass (applied to both sides alike before scoring)."""
    b, a = sps.butter(2, corner_hz, fs=rate_hz)
    return sps.filtfilt(b, a, x)


def scored_series(measured: Measured, simulated: Simulated, name: str, offset_s: float,
                  config: ValidationConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(grid, measured, simulated, corner_hz) of one channel as it is scored."""
    ch = measured[name]
    grid = _grid(ch.t_s, config.scoring.resample_hz)
    m = np.interp(grid, ch.t_s, ch.values)
    s = simulated.sample(name, grid, offset_s)
    rate = 1.0 / float(np.mean(np.diff(grid)))
    corner = config.scoring.lowpass_hz
    if 0 < corner < 0.45 * rate and grid.size > 15:
        return grid, lowpass(m, corner, rate), lowpass(s, corner, rate), corner
    return grid, m, s, 0.0


def gap_failures(decoded: DecodedLog, measured: Measured, key, max_gap_s: float,
                 t0_epoch_s: float | None) -> list[str]:
    """A sentence per frame behind a key channel with a gap longer than max_gap_s inside the scored window."""
    t0 = float(t0_epoch_s) if t0_epoch_s is not None else float(decoded.log.t_range_s[0])
    frames = sorted({f for name in key for f in CHANNEL_FRAMES[name]})
    out = []
    for name in frames:
        inside = [(max(g.start_s - t0, measured.t_start_s), min(g.start_s + g.length_s - t0, measured.t_end_s))
                  for g in decoded[name].gaps]
        inside = [(a, b) for a, b in inside if b - a > max_gap_s]
        if inside:
            a, b = max(inside, key=lambda ab: ab[1] - ab[0])
            users = ", ".join(n for n in key if name in CHANNEL_FRAMES[n])
            out.append(f"{name} ({users}): {len(inside)} gap(s) longer than {max_gap_s * 1e3:g} ms in the scored "
                       f"window, the longest {(b - a) * 1e3:.1f} ms from t = {a:.3f} s")
    return out


def maneuver_window(source: RunSource, decoded: DecodedLog, config: ValidationConfig,
                    log_window_s: tuple[float, float] | None = None) -> ManeuverWindow:
    """t = 0 and the window: given by hand (seconds from the log's first frame), from run.json's t0 to the
    log's end ([window] of the settings relative to it), or found in a bare log (validation.window)."""
    if log_window_s is None and source.t0_epoch_s is not None:
        return ManeuverWindow(float(source.t0_epoch_s), config.window.start_s, config.window.end_s,
                              "run.json t0_epoch_s (the rig's maneuver start) to the end of the rig's log"
                              if config.window == type(config.window)() else
                              "run.json t0_epoch_s, [window] of the validation settings",
                              float(decoded.log.t_range_s[0]))
    found = find_window(decoded, log_window_s)
    if log_window_s is None and (config.window.start_s is not None or config.window.end_s is not None):
        found = ManeuverWindow(found.t0_epoch_s, config.window.start_s if config.window.start_s is not None
                               else found.start_s, config.window.end_s if config.window.end_s is not None
                               else found.end_s, found.source + ", [window] of the validation settings",
                               found.log_start_s)
    return found


def analyse(source: RunSource, config: ValidationConfig, reference: str = "car",
            params: sim.VehicleParams | None = None, decoded: DecodedLog | None = None,
            measured: Measured | None = None, log_window_s: tuple[float, float] | None = None,
            window: ManeuverWindow | None = None) -> RunAnalysis:
    """Analyse one run; `params` overrides the model parameters, `decoded`/`measured`/`window` reuse earlier
    work; `log_window_s` (T0, T1) in seconds from the log's first frame sets the window by hand."""
    timings = {}
    t = time.perf_counter()
    if decoded is None:
        decoder = LogDecoder(source.dbc, max_delta_counter=config.decode.max_delta_counter,
                             timeout_periods=config.decode.timeout_periods)
        decoded = decoder.decode(read_log(source.log_path))
    timings["read_decode"] = time.perf_counter() - t
    t = time.perf_counter()
    if window is None:
        window = maneuver_window(source, decoded, config, log_window_s)
    if measured is None:
        periods = {m.name: (m.cycle_time / 1000.0 if m.cycle_time else None) for m in source.dbc.messages}
        from_run = source.t0_epoch_s is not None and window.t0_epoch_s == source.t0_epoch_s
        measured = measure(decoded, source.car, periods, t0_epoch_s=window.t0_epoch_s,
                           maneuver_start_s=source.maneuver.start_s if source.maneuver and from_run else None,
                           window_s=(window.start_s, window.end_s), roll_method=config.roll.method,
                           fusion_time_constant_s=config.roll.fusion_time_constant_s,
                           bias_margin_s=config.roll.bias_margin_s)
    timings["measure"] = time.perf_counter() - t
    t = time.perf_counter()
    simulated = resimulate(source.car, measured, reference, params)
    timings["resimulate"] = time.perf_counter() - t
    align_ch = measured[config.align.channel]
    alignment = xcorr_offset(align_ch.values, simulated.sample(config.align.channel, align_ch.t_s),
                             1.0 / align_ch.rate_hz, config.align.max_lag_s, config.align.channel)
    if not config.align.apply:
        alignment = Alignment(0.0, alignment.correlation, alignment.channel)
    t = time.perf_counter()
    scores, series, corners = {}, {}, {}
    for name in config.channels.report:
        grid, m, s, corners[name] = scored_series(measured, simulated, name, alignment.offset_s, config)
        series[name] = (grid, m, s)
        scores[name] = score_channel(name, measured[name].unit, grid, m, s, config.iso18571)
    timings["score"] = time.perf_counter() - t
    passed, failures = check_pass(scores, config.channels.key, config.pass_rules)
    failures += gap_failures(decoded, measured, config.channels.key, config.pass_rules.max_gap_s, window.t0_epoch_s)
    passed = not failures
    return RunAnalysis(source, decoded, measured, simulated, alignment, scores, series, corners, passed, failures,
                       timings, window)
