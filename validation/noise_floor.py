"""The noise-floor R per channel: the best ISO/TS 18571 rating a perfect model reaches given the sensors.

A model identical to the car still scores below 1: the measured side carries the sensors' white noise and
quantisation, the roll angle is integrated gyro noise, and the model is driven by a noisy steering
feedback. Per draw, the car is taken to be the model (the run's model parameters) driven by the measured
steering plus a draw of its noise; its output goes through the sensors (firmware_proto.sensors, at the
noise each sensor frame shows on the log's straight segment, the DBC's quantisation, no latency: the
alignment takes a latency out) at the logged frames' own times, then through validation.measured as the log
did; the model driven by what that measures is scored against it exactly as the report scores the run
(validation.analysis.scored_series: the grid, the low-pass, the rating's parameters). The floor is the mean
R over FLOOR_DRAWS draws, with their minimum and maximum; the measurement chain's pieces are
validation.structure's (noise_models, steer_noise, floor_measured), the model-structure verdict's floor.

Not in the floor: the logging jitter between a sample and its timestamp, sensor bias drift and latency, and
any error of the brake inputs; a real car's floor is lower still. A run's R above its floor is chance (the
draw of noise the log holds is one draw too).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .analysis import RunAnalysis, scored_series
from .config import ValidationConfig
from .resim import resimulate_inputs
from .scores import score_channel
from .structure import floor_measured, noise_models, steer_noise

FLOOR_DRAWS = 6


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
    r: dict[str, list[float]] = {name: [] for name in a.scores}
    for _ in range(draws):
        noisy = m.inputs.steer_rad + rng.normal(0.0, steer.noise_std, m.inputs.steer_rad.shape)
        if steer.resolution > 0:
            noisy = np.round(noisy / steer.resolution) * steer.resolution
        truth = resimulate_inputs(params, replace(m.inputs, steer_rad=noisy,
                                                  speed0_mps=float(a.simulated.result["speed_mps"][0])),
                                  m.t_start_s, m.t_end_s)
        syn = floor_measured(a.decoded, m, a.source.car, truth.result, truth.t_s, t0, models, periods, rng,
                             fusion_time_constant_s=config.roll.fusion_time_constant_s,
                             bias_margin_s=config.roll.bias_margin_s)
        model = resimulate_inputs(params, syn.inputs, m.t_start_s, m.t_end_s)
        for name in r:
            grid, meas, simu, _ = scored_series(syn, model, name, 0.0, config)
            r[name].append(score_channel(name, syn[name].unit, grid, meas, simu, config.iso18571).iso.overall)
    return {name: ChannelFloor(name, float(np.mean(v)), float(np.min(v)), float(np.max(v)), draws)
            for name, v in r.items()}
