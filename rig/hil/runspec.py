"""A rig run's specification from its settings: the one builder `rig run` and `rig campaign` share.

    request = RunRequest(car="scale10", maneuver="fishhook", speed_kph=50.0, speed_basis="full-scale",
                         controller=load_controller("my_brake.py:LtrBrake", {"k_Nm": 3.0e4}),
                         bus=BusConfig.parse("virtual:rig"))
    spec = build_run_spec(request)          # -> rig.hil.session.RunSpec, everything checked before any bus

`rig run` turns its command line into a RunRequest (its bus, loop and session options over its --config
file's tables); `rig campaign` turns each planned run into one (the plan's keys over the plan's `config`
file). Both then build through `build_run_spec`, so a campaign's run is the run `rig run` makes of the
same settings. What it checks, each a one-line InputError (exit 2) before any bus is opened or any car
armed: the car file, the controller (imported, built for the car and called once on a level car at rest),
the built-in law's settings, the output directory, the entry speed (a full-scale equivalent in 35-80 km/h
and within what the car's WHEEL_SPEED frame can report) and the maneuver.
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path

import sim
from rig.control.config import ControllerConfig, config_from_dict, load_config
from rig.control.loading import LoadedController, load_controller, probe
from rig.hil.busconfig import BusConfig
from rig.hil.entry_speed import resolve_speed
from rig.hil.loop import LoopConfig
from rig.hil.scheduler import RealtimeRequest
from rig.hil.session import RunSpec, SessionConfig
from runformat.run import RunMetadata
from rollover.outdir import check_output_dir
from rollover.settings import ConfigError, from_mapping

DEFAULT_RT_PRIORITY = 50
CONFIG_TABLES = ("bus", "loop", "session", "emulator", "metadata")


@dataclass(frozen=True)
class LoopOverrides:
    """What a command line or a plan sets over the --config file's [loop] table (None: the file's, else the
    default)."""

    rate_scale: float | None = None
    rate_hz: float | None = None
    spin_s: float | None = None
    phase_guard_s: float | None = None
    phase_lock: bool = True
    rt_priority: int | None = None
    cpu: int | None = None
    max_p99_wake_lateness_s: float | None = None
    max_p99_latency_s: float | None = None
    max_overrun_fraction: float | None = None


def read_run_config(path: Path | None) -> dict:
    """A `rig run --config` TOML ([bus], [loop], [session], [emulator]) as a dict ({} without a file); a
    ConfigError names the file and what is wrong."""
    if path is None:
        return {}
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"--config {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"--config {path}: expected UTF-8 text (TOML), got byte 0x{exc.object[exc.start]:02x} "
                          f"at offset {exc.start}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - set(CONFIG_TABLES))
    if unknown:
        raise ConfigError(f"--config {path}: unknown table(s) {unknown}; expected bus, loop, session, emulator, metadata")
    emulator = data.get("emulator", {})
    bad = sorted(set(emulator) - {"car"}) if isinstance(emulator, dict) else ["(not a table)"]
    if bad or not isinstance(emulator.get("car", ""), str):
        raise ConfigError(f"--config {path}: [emulator] {bad[0] if bad else 'car'!r}: expected only car = "
                          f"\"PRESET\" or \"car.toml\"")
    for name, value in data.items():
        if not isinstance(value, dict):
            raise ConfigError(f"--config {path}: {name} must be a table ([{name}]), got {value!r}")
    return data


def config_table(cls, file_cfg: dict, name: str, source: Path | None):
    """The frozen dataclass cls from the --config file's [name] table (defaults without one), bad keys named."""
    return from_mapping(cls, file_cfg.get(name, {}), f"--config {source}" if source else "--config", name)


def file_bus(file_cfg: dict, source: Path | None) -> BusConfig | None:
    """The --config file's [bus] table, None without one."""
    if "bus" not in file_cfg:
        return None
    return BusConfig.from_mapping(file_cfg["bus"], f"--config {source}: [bus]")


def loop_config(file_cfg: dict, source: Path | None, over: LoopOverrides = LoopOverrides()) -> LoopConfig:
    """LoopConfig: the config file's [loop], then the overrides. The rate defaults to 1 kHz x rate scale; the
    spin and phase guard (set for 1 kHz) stay inside a slower or faster period."""
    base = config_table(LoopConfig, file_cfg, "loop", source)
    table = file_cfg.get("loop", {})
    scale = over.rate_scale if over.rate_scale is not None else base.rate_scale
    changes: dict = {"rate_scale": scale}
    if over.rate_hz is not None:
        changes["rate_hz"] = over.rate_hz
    elif "rate_hz" not in table:
        changes["rate_hz"] = 1000.0 * scale
    if over.spin_s is not None:
        changes["spin_s"] = over.spin_s
    if over.phase_guard_s is not None:
        changes["phase_guard_s"] = over.phase_guard_s
    if not over.phase_lock:
        changes["phase_lock"] = False
    rt = base.realtime if "realtime" in table else RealtimeRequest(priority=DEFAULT_RT_PRIORITY)
    if over.rt_priority is not None or over.cpu is not None:
        rt = RealtimeRequest(priority=over.rt_priority if over.rt_priority is not None else rt.priority,
                             cpu=over.cpu if over.cpu is not None else rt.cpu)
    budget = dataclasses.replace(base.budget, **{
        k: getattr(over, k) for k in ("max_p99_wake_lateness_s", "max_p99_latency_s", "max_overrun_fraction")
        if getattr(over, k) is not None})
    period = 1.0 / changes.get("rate_hz", base.rate_hz)
    if "spin_s" not in changes and "spin_s" not in table:
        changes["spin_s"] = min(base.spin_s, 0.25 * period)
    if "phase_guard_s" not in changes and "phase_guard_s" not in table:
        changes["phase_guard_s"] = min(base.phase_guard_s, 0.3 * period)
    # the relative bounds (rate vs rate scale, spin and guard vs the period) are LoopConfig's: ConfigError
    return dataclasses.replace(base, realtime=rt, budget=budget, **changes)


def car_speed_limit(car: sim.VehicleParams) -> tuple[float, str]:
    """The car's own speed limit on the bus: the fastest its WHEEL_SPEED frames can report (the DBC's signal
    range x the wheel radius; 204.75 rad/s, 25.3 km/h on scale10). Above it the rig cannot measure, so
    cannot hold, the speed: the approach phase would hold full throttle."""
    import firmware_proto
    signal_ = firmware_proto.database().get_message_by_name("WHEEL_SPEED").get_signal_by_name("wheel_speed_fl_radps")
    return signal_.maximum * car.wheel.radius_m, (f"its WHEEL_SPEED frame reports up to {signal_.maximum:g} rad/s "
                                                  f"at a wheel radius of {car.wheel.radius_m:g} m")


def controller_config(loaded: LoadedController, source: str) -> ControllerConfig:
    """The rig controller settings a run uses: a built-in law's own settings (a rig controller file's
    table) when it has them, else the shipped ones (a plain-Python controller runs on the shipped
    estimator, allocation and rate)."""
    if loaded.builtin is not None and loaded.source.settings:
        return config_from_dict(dict(loaded.source.settings), source)
    return load_config(None)


@dataclass(frozen=True)
class RunRequest:
    """The settings of one rig run, as a command line or a campaign plan gives them."""

    car: str                                    # preset or car TOML: the rig's model car
    maneuver: str                               # sim.catalog name or a FILE.csv steering profile
    speed_kph: float
    controller: LoadedController | str = "pid-ltr"
    controller_settings_source: str = "controller settings"   # names the settings in errors
    speed_basis: str = "auto"                   # auto, car, full-scale (Froude)
    direction: str = "left"
    duration_s: float | None = None
    bus: BusConfig = BusConfig.parse("virtual:rig")
    loop: LoopConfig = LoopConfig()
    session: SessionConfig = SessionConfig()
    runs_dir: Path = Path("runs")
    emulate_car: str | None = None              # the emulated car's own parameter set (None: the model car)
    rerun_connect: str | None = None
    rerun_serve_port: int | None = None
    twin: bool = True
    log_formats: tuple[str, ...] = ("blf",)
    run_metadata: RunMetadata = RunMetadata()  # the operator's [metadata] and notes, into run.json


def _load_car(source: str, what: str) -> sim.VehicleParams:
    try:
        return sim.load_car(source)
    except sim.ConfigError as exc:
        raise ConfigError(f"--{what.replace('_', '-')}: {exc}") from None


def build_run_spec(req: RunRequest) -> RunSpec:
    """The run's full specification (see the module docstring for what is checked before any work)."""
    car = _load_car(req.car, "car")
    loaded = req.controller if isinstance(req.controller, LoadedController) else load_controller(req.controller)
    config = controller_config(loaded, req.controller_settings_source)
    config.for_car(car)  # a rate or scale the car cannot take: ConfigError
    if loaded.builtin is None:
        probe(loaded, car, 1.0 / config.for_car(car).rate_hz)  # before any bus or car: exit 2
    check_output_dir(req.runs_dir, "--runs-dir")
    speed, note = resolve_speed(car, req.speed_kph, req.speed_basis, *car_speed_limit(car))
    kwargs: dict = {"direction": 1 if req.direction == "left" else -1, "handwheel_03g_rad": sim.delta_03g(car)}
    if req.duration_s is not None:
        kwargs["duration_s"] = req.duration_s
    maneuver = sim.build_maneuver(req.maneuver, car, speed, **kwargs)
    driven = _load_car(req.emulate_car, "emulate_car") if req.emulate_car else None
    return RunSpec(bus=req.bus, car=car, maneuver=maneuver, controller=loaded.builtin or loaded,
                   controller_config=config, loop=req.loop, session=req.session, runs_dir=req.runs_dir,
                   speed_note=note, duration_s=req.duration_s, rerun_connect=req.rerun_connect,
                   rerun_serve_port=req.rerun_serve_port, car_source=req.car, driven_car=driven,
                   driven_car_source=req.emulate_car, twin=req.twin, log_formats=req.log_formats,
                   run_metadata=req.run_metadata)
