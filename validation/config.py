"""Validation settings: frozen dataclasses loaded from TOML with validation (defaults in defaults.toml).

Sections: [channels] key and reported channels; [pass] the pass rules; [align] the
cross-correlation alignment; [decode] the E2E counter rule; [roll] the offline roll estimate;
[window] the analysis window; [scoring] resampling; [iso18571] the rating's parameters.
"""
from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from .iso18571 import GRADE_ORDER, IsoParams
from .measured import CHANNELS, ROLL_METHODS


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the key."""


@dataclass(frozen=True)
class ChannelsConfig:
    key: tuple[str, ...] = ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps")
    report: tuple[str, ...] = CHANNELS


@dataclass(frozen=True)
class PassConfig:
    min_grade: str = "good"  # every key channel at this ISO/TS 18571 grade or better
    max_nrmse: float | None = None  # every key channel at most this NRMSE
    min_pearson_r: float | None = None  # every key channel at least this r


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
    pass_rules: PassConfig = field(default_factory=PassConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    roll: RollConfig = field(default_factory=RollConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    iso18571: IsoParams = field(default_factory=IsoParams)


_SECTIONS = {"channels": "channels", "pass": "pass_rules", "align": "align", "decode": "decode",
             "roll": "roll", "window": "window", "scoring": "scoring", "iso18571": "iso18571"}


def _value(section: str, key: str, value, hint, source: str):
    where = f"{source}: {section}.{key}"
    optional = typing.get_origin(hint) is typing.Union or type(None) in typing.get_args(hint)
    base = next((a for a in typing.get_args(hint) if a is not type(None)), hint) if optional else hint
    if base is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if base is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if base is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if base is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if typing.get_origin(base) is tuple:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{where} must be a list of strings, got {value!r}")
        return tuple(value)
    raise ConfigError(f"{where}: unsupported setting type {hint}")


def _section(name: str, cls, table, source: str):
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown key {name}.{unknown[0]}; expected one of {', '.join(sorted(known))}")
    values = {k: _value(name, k, v, hints[k], source) for k, v in table.items()}
    try:
        return cls(**values)
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def config_from_dict(data: dict, source: str = "<config>") -> ValidationConfig:
    """Build and check a ValidationConfig from a TOML-shaped dict (missing keys take defaults)."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown section [{unknown[0]}]; expected {', '.join(_SECTIONS)}")
    hints = typing.get_type_hints(ValidationConfig)
    sections = {attr: _section(name, hints[attr], data[name], source) for name, attr in _SECTIONS.items()
                if name in data}
    cfg = ValidationConfig(**sections)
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
        text, source = resources.files("validation").joinpath("defaults.toml").read_text(), "validation/defaults.toml"
    else:
        path = Path(path)
        try:
            text, source = path.read_text(), str(path)
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return config_from_dict(data, source)
