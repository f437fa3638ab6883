"""Is the model's structure adequate for the data: are the residuals what the sensors' noise alone leaves?

A fit can recover parameters inside wide intervals while the model lacks something (a brake delay, a
heavier car, a moved CG): the parameters then absorb what they can and the rest stays in the
residuals. Four pieces of evidence, each against what noise alone gives:

1. whiteness: the Ljung-Box Q(LB_LAGS) of each fitted channel's residuals at WHITENESS_HZ (summed over the
   runs), against the Q
   of the residuals the same measurement chain leaves when the car is the model (run_floor): the
   model driven by the measured steering plus a draw of its noise, through the sensors
   (firmware_proto.sensors: noise at the level the log shows on its straight segment, the DBC's
   quantisation, no latency) and validation.measured (gyro integration, the roll-rotated a_y, the
   entry speed from the wheels), against the model driven by what that measures: integrated gyro
   noise makes the roll and a_y residuals non-white even for a perfect model, and a noisy steering
   feedback drives the model with a noisy input (1 mrad made the true car's cost x3-5.5 a floor
   without it), so Q is compared with that floor, not with chi-square;
2. the fitted time offset: significant when its 95 % interval excludes the span from 0 to the IMU's
   latency (the part of an offset the sensors explain; EXPECTED_LATENCY_S);
3. the final cost against its noise floor (the same floor residuals' cost);
4. the channels' disagreement: the delete-one-channel jackknife's standard uncertainty against the
   statistical (Newey-West) one, per parameter (reported, not part of the verdict: see Limits).

The verdict is "not adequate" when any of 1-3 exceeds its limit (LIMITS, with the figures measured on
simulated runs that set them). Not in the floor: the rig's logging jitter between a sample and its
log timestamp, and any error of the steering and brake inputs; a real car's floor is a lower bound.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from types import MappingProxyType, SimpleNamespace

import numpy as np

import sim
from firmware_proto.sensors import FRAME_SIGNALS, ChannelModel, SensorConfig, imu_truth, measure_series

from .config import ValidationConfig
from .decode import DecodedLog
from .measured import Measured, measure

FIT_CHANNELS = ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps")
FIT_RATE_HZ = 200.0
LB_LAGS = 10
WHITENESS_HZ = 100.0
FLOOR_DRAWS = 4
EXPECTED_LATENCY_S = SensorConfig().gyro.latency_s  # the IMU's latency in firmware_proto.sensors' model, 1 ms


@dataclass(frozen=True)
class Limits:
    """When a piece of evidence says the structure is off."""

    # Q / the largest floor draw's Q of any channel above this. Measured (2 fishhooks of 1.5 s, 4.39 m/s, both
    # directions, the test factory's sensors with 0.3 mrad steering noise): a car differing from the model only in
    # the five fitted parameters x0.15-0.88 per channel; mass x1.1, roll inertia x1.2, brake delay +5 ms, CG 15 mm
    # forward: a_y x3.9-23, yaw rate x3.6-6.2, roll rate x2.2-6.2 (roll angle x1.3-1.8: integrated, its floor is
    # high). The true car reported against itself with 1 mrad steering noise: at most x1.88 (a_y, one of 4 runs)
    whiteness_ratio: float = 2.0
    # final cost / its noise floor above this: the same control x0.70, the mismatched cars x7.1-227
    cost_ratio: float = 1.5
    # jackknife / statistical standard uncertainty: evidence only, no part of the verdict: with four channels the
    # jackknife has 3 degrees of freedom, and the control reached x2.55 (roll inertia x1.2: x3.09)
    channel_disagreement: float | None = None


LIMITS = Limits()


def ljung_box(x: np.ndarray, lags: int = LB_LAGS) -> float:
    """Ljung-Box Q = n (n + 2) sum_k rho_k^2 / (n - k), k = 1..lags, of the demeaned series."""
    x = np.asarray(x, float) - float(np.mean(x))
    n = x.size
    denom = float(x @ x)
    if n <= lags + 1 or denom == 0.0:
        return float("nan")
    rho = np.array([float(x[k:] @ x[:-k]) / denom for k in range(1, lags + 1)])
    return float(n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, lags + 1))))


@dataclass(frozen=True)
class ChannelWhiteness:
    """One channel over the runs: the residuals' Q (summed over runs) against the noise floor's."""

    label: str  # the runs' labels, joined
    channel: str
    q: float
    q_floor: float  # mean over FLOOR_DRAWS noise draws
    q_floor_max: float  # the largest draw's
    ratio: float  # q / q_floor_max: Q of one draw scatters widely (x2 between draws of the same car)
    excess: bool


@dataclass(frozen=True)
class OffsetCheck:
    """The fitted time offset against the part the sensors' latency explains."""

    offset_s: float
    ci95_s: tuple[float, float]
    z: float  # offset / its standard uncertainty
    expected_s: tuple[float, float]  # (0, the IMU latency)
    significant: bool  # the interval excludes expected_s


@dataclass(frozen=True)
class CostCheck:
    cost: float
    floor: float
    ratio: float
    excess: bool


@dataclass(frozen=True)
class ChannelAgreement:
    """Per parameter: delete-one-channel jackknife / statistical standard uncertainty."""

    ratios: Mapping[str, float]
    worst: str
    excess: bool


@dataclass(frozen=True)
class ModelStructure:
    """The verdict and its evidence."""

    adequate: bool
    reasons: tuple[str, ...]
    whiteness: tuple[ChannelWhiteness, ...]
    cost: CostCheck
    offset: OffsetCheck | None = None
    channels: ChannelAgreement | None = None
    limits: Limits = LIMITS
    method: str = ""

    def as_dict(self) -> dict:
        d = asdict(self)
        d["whiteness"] = [asdict(w) for w in self.whiteness]
        d["reasons"] = list(self.reasons)
        return d

    def lines(self) -> list[str]:
        """The verdict and the evidence, one line each, for printing."""
        out = [f"model structure {'adequate' if self.adequate else 'NOT adequate'}"
               + (": " + "; ".join(self.reasons) if self.reasons else "")]
        worst = {w.channel: w for w in self.whiteness}
        out.append("  residual whiteness, Ljung-Box Q(%d) at %g Hz against the largest of the noise floor's draws: " % (
            LB_LAGS, WHITENESS_HZ) + ", ".join(f"{c} {w.q:.0f} vs {w.q_floor_max:.0f} (x{w.ratio:.2f})"
                                            for c, w in worst.items()))
        out.append(f"  cost {self.cost.cost:.4g} against its noise floor {self.cost.floor:.4g} (x{self.cost.ratio:.2f})")
        if self.offset is not None:
            o = self.offset
            out.append(f"  time offset {o.offset_s * 1e3:+.2f} ms (95 % CI {o.ci95_s[0] * 1e3:+.2f} .. "
                       f"{o.ci95_s[1] * 1e3:+.2f} ms, z = {o.z:.1f}) against the sensors' 0 .. "
                       f"{o.expected_s[1] * 1e3:.1f} ms: {'beyond' if o.significant else 'within'}")
        if self.channels is not None:
            c = self.channels
            out.append("  channel disagreement (jackknife / statistical uncertainty"
                       + (", evidence only" if self.limits.channel_disagreement is None else "") + "): "
                       + ", ".join(f"{k} {v:.2f}" for k, v in c.ratios.items()))
        return out


METHOD = ("residuals against the sensors' noise floor: the model's own output through firmware_proto.sensors "
          "(white noise at the level of the log's straight segment, DBC quantisation, no latency) and "
          "validation.measured, {draws} draws; Ljung-Box Q({lags}) at {hz:g} Hz per channel; the fitted offset "
          "against 0 .. {lat:g} ms (IMU latency); the cost against the floor's; the delete-one-channel jackknife "
          "against the Newey-West uncertainty; limits: Q x{lw:g}, cost x{lc:g}, disagreement {ld}")


def method() -> str:
    return METHOD.format(draws=FLOOR_DRAWS, lags=LB_LAGS, hz=WHITENESS_HZ, lat=EXPECTED_LATENCY_S * 1e3,
                         lw=LIMITS.whiteness_ratio, lc=LIMITS.cost_ratio,
                         ld="evidence only" if LIMITS.channel_disagreement is None else f"x{LIMITS.channel_disagreement:g}")


# ---- the noise floor --------------------------------------------------------------------------------

def _straight(frames, t0: float, t_start: float, t_onset: float) -> np.ndarray:
    rel = frames.t_s - t0
    return (rel >= t_start) & (rel < t_onset)


def noise_models(decoded: DecodedLog, measured: Measured, t0_epoch_s: float, dbc) -> dict[str, ChannelModel]:
    """Per sensor frame: white noise at the std the log shows on its straight segment (linear trend removed,
    the DBC step's own share taken out), quantised to the DBC's step, no latency or bias."""
    out = {}
    for frame, (_, signals) in FRAME_SIGNALS.items():
        if frame == "STEER_MEAS" or frame not in decoded:
            continue
        d = decoded[frame]
        sel = _straight(d, t0_epoch_s, measured.t_start_s, measured.steer_onset_s - 0.01)
        msg = dbc.get_message_by_name(frame)
        step = min(float(msg.get_signal_by_name(s).scale) for s in signals)
        var = []
        if sel.sum() >= 8:
            t = d.t_s[sel] - d.t_s[sel][0]
            for s in signals:
                y = d[s][sel]
                resid = y - np.polyval(np.polyfit(t, y, 1), t)
                var.append(float(np.var(resid, ddof=2)))
        std = math.sqrt(max(float(np.mean(var)) - step ** 2 / 12.0, 0.0)) if var else 0.0
        out[frame] = ChannelModel(noise_std=std, resolution=step)
    return out


def _truth(result: sim.Result) -> dict[str, np.ndarray]:
    accel, gyro = imu_truth(SimpleNamespace(**{k: result[k] for k in (
        "roll_rad", "roll_rate_radps", "yaw_rate_radps", "ax_mps2", "ay_mps2")}))
    return {"IMU_ACCEL": accel, "IMU_GYRO": gyro, "WHEEL_SPEED": result.wheel("wheel_speed_{w}_radps")}


def floor_measured(decoded: DecodedLog, measured: Measured, params: sim.VehicleParams, result: sim.Result,
                   t_sim_s: np.ndarray, t0_epoch_s: float, models: Mapping[str, ChannelModel],
                   periods_s: Mapping[str, float | None], rng: np.random.Generator, **measure_kwargs) -> Measured:
    """The measured channels the log would give if the car were the model (`result` on t_sim_s, relative to
    t = 0): the sensor frames replaced by the model's output through the sensors at the frames' own times,
    the steering and brake frames kept, then validation.measured as for the log."""
    truth = _truth(result)
    frames = dict(decoded.messages)
    for frame, model in models.items():
        d = decoded[frame]
        values = measure_series(model, t_sim_s, truth[frame], d.t_s - t0_epoch_s, rng)
        signals = FRAME_SIGNALS[frame][1]
        frames[frame] = replace(d, values=MappingProxyType({s: values[:, i] for i, s in enumerate(signals)}))
    synthetic = DecodedLog(MappingProxyType(frames), decoded.unknown_ids, decoded.log)
    return measure(synthetic, params, periods_s, t0_epoch_s=t0_epoch_s, maneuver_start_s=measured.steer_onset_s,
                   window_s=(measured.t_start_s, measured.t_end_s), roll_method=measured.roll_method, **measure_kwargs)


def remove_roll_bias(residuals: dict[str, np.ndarray], ages: dict[str, np.ndarray],
                     scales: dict[str, float]) -> dict[str, np.ndarray]:
    """The residuals with the least-squares roll-rate bias correction taken out, as the fit's nuisance does
    (a bias b moves the roll-rate target by b and the roll target by b * age)."""
    cols = {"roll_rate_radps": lambda: np.ones_like(ages["roll_rate_radps"]), "roll_rad": lambda: ages["roll_rad"]}
    have = [c for c in cols if c in residuals]
    if not have:
        return residuals
    a = np.concatenate([cols[c]() / scales[c] for c in have])
    r = np.concatenate([residuals[c] for c in have])
    b = -float(a @ r) / float(a @ a)
    out = dict(residuals)
    for c in have:
        out[c] = residuals[c] + b * cols[c]() / scales[c]
    return out


def assess(whiteness: Sequence[ChannelWhiteness], cost: float, cost_floor: float,
           offset: OffsetCheck | None = None, channels: ChannelAgreement | None = None,
           limits: Limits = LIMITS) -> ModelStructure:
    """The verdict from the evidence (see the module docstring)."""
    reasons = []
    bad = [w for w in whiteness if w.excess]
    if bad:
        worst = max(bad, key=lambda w: w.ratio)
        reasons.append(f"residuals of {', '.join(sorted({w.channel for w in bad}))} far from white "
                       f"(worst {worst.channel} over {worst.label}: Q {worst.q:.0f} against at most {worst.q_floor_max:.0f} "
                       f"in the noise floor's draws, x{worst.ratio:.2f} > x{limits.whiteness_ratio:g})")
    ratio = cost / cost_floor if cost_floor > 0 else math.inf
    cost_check = CostCheck(float(cost), float(cost_floor), float(ratio), bool(ratio > limits.cost_ratio))
    if cost_check.excess:
        reasons.append(f"cost x{ratio:.2f} its noise floor (> x{limits.cost_ratio:g})")
    if offset is not None and offset.significant:
        reasons.append(f"time offset {offset.offset_s * 1e3:+.2f} ms, 95 % CI {offset.ci95_s[0] * 1e3:+.2f} .. "
                       f"{offset.ci95_s[1] * 1e3:+.2f} ms outside the sensors' 0 .. {offset.expected_s[1] * 1e3:.1f} ms "
                       f"(a delay the model lacks)")
    if channels is not None and channels.excess and limits.channel_disagreement is not None:
        reasons.append(f"the channels disagree: {channels.worst}'s jackknife uncertainty "
                       f"x{channels.ratios[channels.worst]:.2f} its statistical one (> x{limits.channel_disagreement:g})")
    return ModelStructure(not reasons, tuple(reasons), tuple(whiteness), cost_check, offset, channels, limits, method())


def whiteness_of(label: str, channel: str, residuals: Sequence[np.ndarray], floors: Sequence[Sequence[np.ndarray]],
                 step: int, limits: Limits = LIMITS) -> ChannelWhiteness:
    """Q of a channel's residuals summed over runs (each run's series taken every `step` samples) against the
    same sum for each noise-floor draw (floors[run][draw]): pooled, so more runs do not mean more chances
    for one noisy ratio to cross the limit, and a mismatch's evidence adds up."""
    q = float(sum(ljung_box(r[::step]) for r in residuals))
    n_draws = min(len(f) for f in floors) if floors else 0
    qf = np.array([sum(ljung_box(f[d][::step]) for f in floors) for d in range(n_draws)])
    mean = float(np.nanmean(qf)) if qf.size else float("nan")
    top = float(np.nanmax(qf)) if qf.size else float("nan")
    ratio = q / top if top > 0 else math.inf
    return ChannelWhiteness(label, channel, q, mean, top, float(ratio), bool(ratio > limits.whiteness_ratio))


# ---- one run's evidence -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Target:
    """One channel of one run as it is fitted: times, measured values, the scale residuals are divided by,
    and the time since the window's start (what a roll-rate bias integrates over)."""

    channel: str
    t_s: np.ndarray
    values: np.ndarray
    scale: float
    age_s: np.ndarray


def targets_of(measured: Measured, channels: Sequence[str] = FIT_CHANNELS, rate_hz: float = FIT_RATE_HZ) -> list[Target]:
    """The channels decimated to about rate_hz, each scaled by its measured standard deviation."""
    out = []
    for ch in channels:
        c = measured[ch]
        step = max(1, int(round(c.rate_hz / rate_hz)))
        t, y = c.t_s[::step], c.values[::step]
        out.append(Target(ch, t, y, max(float(np.std(y)), 1e-12), t - measured.t_start_s))
    return out


def steer_noise(decoded: DecodedLog, measured: Measured, t0_epoch_s: float, dbc) -> ChannelModel:
    """The steering feedback's white noise on the straight segment (trend and the DBC step's share removed),
    quantised to the DBC step: an input error the model is driven with, so part of the floor."""
    step = float(dbc.get_message_by_name("STEER_MEAS").get_signal_by_name("steer_angle_rad").scale)
    d = decoded["STEER_MEAS"]
    sel = _straight(d, t0_epoch_s, measured.t_start_s, measured.steer_onset_s - 0.01)
    if sel.sum() < 8:
        return ChannelModel(resolution=step)
    t, y = d.t_s[sel] - d.t_s[sel][0], d["steer_angle_rad"][sel]
    var = float(np.var(y - np.polyval(np.polyfit(t, y, 1), t), ddof=2))
    return ChannelModel(noise_std=math.sqrt(max(var - step ** 2 / 12.0, 0.0)), resolution=step)


def run_floor(analysis, simulated, targets: Sequence[Target], config: ValidationConfig, rng: np.random.Generator,
              draws: int = FLOOR_DRAWS) -> tuple[dict[str, list[np.ndarray]], float]:
    """(channel -> residuals of each noise draw, mean cost of a draw) of one run, the measurement mirrored
    on the model: a 'true' car that is the model (simulated.params) driven by the measured steering plus
    a draw of its noise, seen through the sensors and the measurement chain (keeping the measured steering
    frames, so the model is driven by an input as noisy as the log's), minus the model driven by those
    measured inputs; the roll-rate bias taken out as the fit does. `analysis` is a
    validation.analysis.RunAnalysis, `simulated` a validation.resim.Simulated."""
    from .resim import resimulate_inputs
    a = analysis
    t0 = a.window.t0_epoch_s if a.window is not None else a.source.t0_epoch_s
    periods = {m.name: (m.cycle_time / 1000.0 if m.cycle_time else None) for m in a.source.dbc.messages}
    models = noise_models(a.decoded, a.measured, t0, a.source.dbc)
    steer = steer_noise(a.decoded, a.measured, t0, a.source.dbc)
    m, params = a.measured, simulated.params
    floors: dict[str, list[np.ndarray]] = {tg.channel: [] for tg in targets}
    cost = 0.0
    for _ in range(draws):
        noisy = m.inputs.steer_rad + rng.normal(0.0, steer.noise_std, m.inputs.steer_rad.shape)
        if steer.resolution > 0:
            noisy = np.round(noisy / steer.resolution) * steer.resolution
        truth = resimulate_inputs(params, replace(m.inputs, steer_rad=noisy,
                                                  speed0_mps=float(simulated.result["speed_mps"][0])),
                                  m.t_start_s, m.t_end_s)
        syn = floor_measured(a.decoded, m, a.source.car, truth.result, truth.t_s, t0, models, periods, rng,
                             fusion_time_constant_s=config.roll.fusion_time_constant_s,
                             bias_margin_s=config.roll.bias_margin_s)
        model = resimulate_inputs(params, syn.inputs, m.t_start_s, m.t_end_s)
        draw = {tg.channel: (model.sample(tg.channel, tg.t_s) - np.interp(tg.t_s, syn[tg.channel].t_s,
                                                                        syn[tg.channel].values)) / tg.scale
                for tg in targets}
        draw = remove_roll_bias(draw, {tg.channel: tg.age_s for tg in targets}, {tg.channel: tg.scale for tg in targets})
        cost += 0.5 * sum(float(r @ r) for r in draw.values()) / draws
        for ch, r in draw.items():
            floors[ch].append(r)
    return floors, cost


def report_structure(analysis, config: ValidationConfig, channels: Sequence[str] = FIT_CHANNELS,
                     rate_hz: float = FIT_RATE_HZ, seed: int = 0) -> ModelStructure:
    """The evidence of one report run, the model as given (its parameters not fitted): the re-simulation's
    residuals after the alignment offset, the roll-rate bias taken out, against the noise floor. A model whose
    parameters are off fails this too; `rig identify` separates the parameters' share from the structure's."""
    a = analysis
    targets = targets_of(a.measured, channels, rate_hz)
    real = {tg.channel: (a.simulated.sample(tg.channel, tg.t_s, a.alignment.offset_s) - tg.values) / tg.scale
            for tg in targets}
    real = remove_roll_bias(real, {tg.channel: tg.age_s for tg in targets}, {tg.channel: tg.scale for tg in targets})
    floors, cost_floor = run_floor(a, a.simulated, targets, config, np.random.default_rng(seed))
    step = max(1, int(round(rate_hz / WHITENESS_HZ)))
    whiteness = [whiteness_of(a.source.label, ch, [real[ch]], [floors[ch]], step) for ch in real]
    return assess(whiteness, 0.5 * sum(float(r @ r) for r in real.values()), cost_floor)
