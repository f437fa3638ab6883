"""The noise-floor R per channel: the best ISO/TS 18571 rating a perfect model reaches given the sensors.

A model identical to the car still scores below 1: the measured side carries the sensors' white noise and
quantisation, the roll angle is integrated gyro noise, and the model is driven by a noisy steering
feedback. The floor's car is the model (the run's model parameters) driven by the measured steering with
its noise filtered out (smooth_steer); its output goes through the sensors (firmware_proto.sensors, at the
noise each sensor frame shows on the log's straight segment, the DBC's quantisation, no latency: the
alignment takes a latency out) at the logged frames' own times, and its steering feedback is that steering
plus a draw of the feedback's noise (as it shows on the straight segment); then validation.measured as for
the log. The model driven by what that measures is scored against it exactly as the report scores the run
(validation.analysis.scored_series: the grid, the low-pass, the rating's parameters). The floor is the mean
R over FLOOR_DRAWS draws, with their minimum and maximum; the measurement chain's pieces are
validation.structure's (noise_models, steer_noise, floor_measured).

Measured (tests/validation/test_validation_report_paper.py, the test factory's car reported against itself): the
perfect model's R within 0.006 of the floor for every IMU channel, at the factory's sensor noise (a_y 0.965
against 0.966) and at four times it (a_y 0.874 against 0.874, LTR 0.883 against 0.883). Not in the floor:
the logging jitter between a sample and its timestamp, sensor bias drift and latency, any error of the
brake inputs; a real car's floor is lower still. A run's R above its floor is chance (the log holds one
draw of the noise too).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace
from types import MappingProxyType

import numpy as np
from scipy import signal as sps

from .analysis import RunAnalysis, scored_series
from .config import ValidationConfig
from .decode import DecodedLog
from .resim import resimulate_inputs
from .scores import score_channel
from .structure import floor_measured, noise_models, steer_noise

FLOOR_DRAWS = 6
STEER_SMOOTH_HZ = 10.0


def smooth_steer(t_s: np.ndarray, steer_rad: np.ndarray, onset_s: float,
                 corner_hz: float = STEER_SMOOTH_HZ) -> np.ndarray:
    """The measured steering without its noise, as near as a zero-phase 2nd-order Butterworth low-pass at
    corner_hz gets it, relative to the straight segment's median and zero before the first steer at onset_s
    (times relative to t = 0). The model starts driving straight: a constant non-zero angle (the median of a
    noisy straight segment, 1.5 mrad with 4 mrad of noise) would make it roll on the straight segment the
    gyro's bias is taken from, and the roll angle integrated from it would drift; the filter alone would
    move the wheels before the onset for the same effect."""
    steer = np.asarray(steer_rad, float)
    rate = (t_s.size - 1) / float(t_s[-1] - t_s[0])
    out = steer.copy()
    if t_s.size >= 16 and corner_hz < 0.45 * rate:
        b, a = sps.butter(2, corner_hz, fs=rate)
        out = sps.filtfilt(b, a, steer)
    straight = t_s < onset_s
    if straight.any():
        out = out - float(np.median(steer[straight]))
        out[straight] = 0.0
    return out


@dataclass(frozen=True)
class ChannelFloor:
    """One channel's noise-floor R over the draws."""

    channel: str
    r_mean: float
    r_min: float
    r_max: float
    draws: int

    def as_dict(self) -> dict:
        return {"r_mean": self.r_mean, "r_min": self.r_min, "r_max": self.r_max, "draws": self.draws}


def noise_floor(a: RunAnalysis, config: ValidationConfig, draws: int = FLOOR_DRAWS,
                seed: int = 0) -> dict[str, ChannelFloor]:
    """channel -> its noise-floor R (see the module docstring), for every channel the run was scored on."""
    m, params = a.measured, a.simulated.params
    t0 = a.window.t0_epoch_s if a.window is not None else a.source.t0_epoch_s
    if t0 is None:
        t0 = float(a.decoded.log.t_range_s[0])
    periods = {msg.name: (msg.cycle_time / 1000.0 if msg.cycle_time else None) for msg in a.source.dbc.messages}
    models = noise_models(a.decoded, m, t0, a.source.dbc)
    steer = steer_noise(a.decoded, m, t0, a.source.dbc)
    rng = np.random.default_rng(seed)
    frames = a.decoded["STEER_MEAS"]
    steer_t = frames.t_s - t0
    smooth = smooth_steer(steer_t, frames["steer_angle_rad"], m.steer_onset_s)
    truth = resimulate_inputs(params, replace(m.inputs, steer_t_s=steer_t, steer_rad=smooth,
                                              speed0_mps=float(a.simulated.result["speed_mps"][0])),
                              m.t_start_s, m.t_end_s)
    r: dict[str, list[float]] = {name: [] for name in a.scores}
    for _ in range(draws):
        noisy = smooth + rng.normal(0.0, steer.noise_std, smooth.shape)
        if steer.resolution > 0:
            noisy = np.round(noisy / steer.resolution) * steer.resolution
        decoded = DecodedLog(MappingProxyType({**a.decoded.messages, "STEER_MEAS": dataclasses.replace(
            frames, values=MappingProxyType({**frames.values, "steer_angle_rad": noisy}))}),
            a.decoded.unknown_ids, a.decoded.log)
        syn = floor_measured(decoded, m, a.source.car, truth.result, truth.t_s, t0, models, periods, rng,
                             fusion_time_constant_s=config.roll.fusion_time_constant_s,
                             bias_margin_s=config.roll.bias_margin_s)
        model = resimulate_inputs(params, syn.inputs, m.t_start_s, m.t_end_s)
        for name in r:
            grid, meas, simu, _ = scored_series(syn, model, name, 0.0, config)
            r[name].append(score_channel(name, syn[name].unit, grid, meas, simu, config.iso18571).iso.overall)
    return {name: ChannelFloor(name, float(np.mean(v)), float(np.min(v)), float(np.max(v)), draws)
            for name, v in r.items()}
