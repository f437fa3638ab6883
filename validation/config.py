"""Validation settings: frozen dataclasses loaded from TOML with validation (defaults in defaults.toml).

Sections: [channels] key and reported channels; [pass] the pass rules; [align] the
cross-correlation alignment; [decode] the E2E counter rule; [roll] the offline roll estimate;
[window] the analysis window; [scoring] resampling; [iso18571] the rating's parameters.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from rollover.settings import ConfigError, from_mapping, load_resource, load_toml

from .iso18571 import GRADE_ORDER, IsoParams
from .measured import CHANNELS, ROLL_METHODS


@dataclass(frozen=True)
class ChannelsConfig:
    key: tuple[str, ...] = ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps")
    report: tuple[str, ...] = CHANNELS


@dataclass(frozen=True)
class PassConfig:
    min_grade: str = "good"  # every key channel at this ISO/TS 18571 grade or better
    max_nrmse: float | None = None  # every key channel at most this NRMSE
    min_pearson_r: float | None = None  # every key channel at least this r
    max_gap_s: float = 0.05  # no frame a key channel is made from may have a longer gap in the scored window


@dataclass(frozen=True)
class AlignConfig:
    channel: str = "roll_rate_radps"
    max_lag_s: float = 0.1
    apply: bool = True  # shift the simulation by the offset before scoring


@dataclass(frozen=True)
class DecodeConfig:
    max_delta_counter: int = 1
    timeout_periods: float = 10.0


@dataclass(frozen=True)
class RollConfig:
    method: str = "gyro"
    fusion_time_constant_s: float = 1.0
    bias_margin_s: float = 0.01


@dataclass(frozen=True)
class WindowConfig:
    start_s: float | None = None  # default: t = 0 of the maneuver (or the first frame)
    end_s: float | None = None  # default: the end of the log


@dataclass(frozen=True)
class ScoringConfig:
    resample_hz: float = 0.0  # 0: score each channel at its native frame rate
    lowpass_hz: float = 50.0  # zero-phase low-pass of both signals before scoring (0: none)


@dataclass(frozen=True)
class ValidationConfig:
    channels: ChannelsConfig = field(default_factory=ChannelsConfig)
    pass_rules: PassConfig = field(default_factory=PassConfig, metadata={"key": "pass"})
    align: AlignConfig = field(default_factory=AlignConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    roll: RollConfig = field(default_factory=RollConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    iso18571: IsoParams = field(default_factory=IsoParams)


def config_from_dict(data: dict, source: str = "<config>") -> ValidationConfig:
    """Build and check a ValidationConfig from a TOML-shaped dict (missing keys take defaults)."""
    cfg = from_mapping(ValidationConfig, data, source)
    _check(cfg, source)
    return cfg


def _check(cfg: ValidationConfig, source: str) -> None:
    for key in ("key", "report"):
        bad = [c for c in getattr(cfg.channels, key) if c not in CHANNELS]
        if bad:
            raise ConfigError(f"{source}: channels.{key} names unknown channel {bad[0]!r}; expected {', '.join(CHANNELS)}")
    missing = [c for c in cfg.channels.key if c not in cfg.channels.report]
    if missing:
        raise ConfigError(f"{source}: channels.key channel {missing[0]!r} must also be in channels.report")
    if cfg.pass_rules.min_grade not in GRADE_ORDER:
        raise ConfigError(f"{source}: pass.min_grade {cfg.pass_rules.min_grade!r}; expected one of {', '.join(GRADE_ORDER)}")
    if not 0 < cfg.pass_rules.max_gap_s <= 10.0:
        raise ConfigError(f"{source}: pass.max_gap_s: expected 0 < max_gap_s <= 10 s, got {cfg.pass_rules.max_gap_s!r}")
    if cfg.align.channel not in CHANNELS:
        raise ConfigError(f"{source}: align.channel {cfg.align.channel!r}; expected one of {', '.join(CHANNELS)}")
    if not cfg.align.max_lag_s > 0:
        raise ConfigError(f"{source}: align.max_lag_s must be positive")
    if not 1 <= cfg.decode.max_delta_counter <= 15:
        raise ConfigError(f"{source}: decode.max_delta_counter must be 1..15")
    if not cfg.decode.timeout_periods > 0:
        raise ConfigError(f"{source}: decode.timeout_periods must be positive")
    if cfg.roll.method not in ROLL_METHODS:
        raise ConfigError(f"{source}: roll.method {cfg.roll.method!r}; expected one of {', '.join(ROLL_METHODS)}")
    if not cfg.roll.fusion_time_constant_s > 0 or cfg.roll.bias_margin_s < 0:
        raise ConfigError(f"{source}: roll.fusion_time_constant_s must be > 0 and roll.bias_margin_s >= 0")
    if cfg.scoring.resample_hz < 0 or cfg.scoring.lowpass_hz < 0:
        raise ConfigError(f"{source}: scoring.resample_hz and scoring.lowpass_hz must be >= 0 (0 = off)")
    w = cfg.window
    if w.start_s is not None and w.end_s is not None and not w.end_s > w.start_s:
        raise ConfigError(f"{source}: window.end_s must be after window.start_s")


def load_config(path: str | Path | None = None) -> ValidationConfig:
    """The packaged defaults.toml, or the TOML file at `path`."""
    if path is None:
        return load_resource(config_from_dict, "validation", "defaults.toml")
    return load_toml(config_from_dict, path, what="validation settings file")
