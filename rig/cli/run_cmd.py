"""`rig run`: one HIL run of the fixed-rate loop against the real car or an emulated car on a CAN bus."""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import signal
import threading
import tomllib
from pathlib import Path

import sim
from sim.config import ConfigError, from_mapping
from rig.busconfig import BusConfig, BusConfigError, BusOpenError
from rig.cli import CliError, sim_cmd
from rig.control.config import load_config
from rig.control.laws import LAW_NAMES
from rig.loop import LoopConfig, StopFlag
from rig.scheduler import RealtimeRequest
from rig.session import RunSpec, SessionConfig
from rig import harness, session as session_mod
from rig.demo import validation_report
from rig.timing import describe

MANEUVERS = ("fishhook", "jturn", "human")
DEFAULT_RT_PRIORITY = 50


def register(sub) -> None:
    p = sub.add_parser("run", help="run the HIL loop against a car on a CAN bus (real or emulated)",
                       description="Connect to the car, calibrate, arm, drive the maneuver at the scaled speed with "
                                   "the controller closed over CAN, disarm; everything recorded in a run directory. "
                                   "Ctrl-C or SIGTERM stops (disarm), SIGQUIT (Ctrl-\\) is an E-stop.")
    add_bus_arguments(p)
    sim_cmd.add_car_arguments(p)
    p.set_defaults(car="scale10")
    p.add_argument("--maneuver", choices=MANEUVERS, default="fishhook",
                   help="scripted NHTSA maneuver, or `human`: follow a human driver and only brake")
    p.add_argument("--direction", choices=("left", "right"), default="left", help="first steer direction")
    p.add_argument("--duration-s", type=float, default=None,
                   help="maneuver length (default: the maneuver's own; human: until Ctrl-C)")
    add_loop_arguments(p)
    p.add_argument("--emulate", action="store_true",
                   help="also run the emulated car (firmware_proto.emulator) in this process on the same bus")
    add_emulate_car_argument(p)
    p.add_argument("--report", action="store_true", help="write the validation report of the run afterwards")
    p.set_defaults(func=main)


def add_emulate_car_argument(p: argparse.ArgumentParser, default: str | None = None) -> None:
    """--emulate-car: the emulated car's own parameter set, apart from the rig's model car (--car)."""
    p.add_argument("--emulate-car", metavar="FILE|PRESET", default=default,
                   help="the parameter set the emulated car drives with (implies --emulate; default: the --config "
                        "file's [emulator] car, else the --car model itself); run.json records it as driven_car"
                        + (f" (default here: {default})" if default else ""))


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """--bus, --bus-config, --bitrate, --filter, --bus-option."""
    g = p.add_argument_group("CAN bus")
    g.add_argument("--bus", metavar="INTERFACE:CHANNEL", default=None,
                   help="e.g. socketcan:can0, socketcan:vcan0, slcan:/dev/ttyACM0@115200, virtual:rig "
                        "(default virtual:rig, or the --config file's [bus])")
    g.add_argument("--bitrate", type=int, default=None, help="bit/s, for interfaces that set it")
    g.add_argument("--filter", action="append", default=[], metavar="ID:MASK",
                   help="receive filter, hex or decimal (repeatable); default: every frame")
    g.add_argument("--bus-option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra python-can interface argument, e.g. sleep_after_open=0 (repeatable)")


def add_loop_arguments(p: argparse.ArgumentParser) -> None:
    """Controller, loop timing, realtime, record and telemetry options shared by run and demo."""
    p.add_argument("--controller", choices=LAW_NAMES, default="pid-ltr")
    p.add_argument("--firmware", choices=("python", "c"), default="python",
                   help="the emulated car's firmware: the Python reference or the C core (firmware_proto/c)")
    p.add_argument("--controller-config", type=Path, default=None,
                   help="controller TOML (default: the shipped settings, scaled to the car)")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML with optional [bus], [loop] (with [loop.realtime], [loop.budget]) and [session] tables")
    g = p.add_argument_group("loop timing")
    g.add_argument("--rate-hz", type=float, default=None, help="loop rate (default 1000 x rate scale)")
    g.add_argument("--rate-scale", type=float, default=None,
                   help="the car's rate scale (frame rates x scale, timeouts / scale), e.g. 0.25 in a slow guest")
    g.add_argument("--spin-us", type=float, default=None, help="spin this long before each deadline (default 250)")
    g.add_argument("--phase-guard-us", type=float, default=None,
                   help="tick this long after (nearly) all of the car's IMU frames arrived (default 150)")
    g.add_argument("--no-phase-lock", action="store_true", help="free-running deadline grid")
    g.add_argument("--rt-priority", type=int, default=None,
                   help=f"SCHED_FIFO priority 1..99 of the loop thread where permitted, 0: off "
                        f"(default {DEFAULT_RT_PRIORITY}; refused without the privilege, and recorded so)")
    g.add_argument("--cpu", type=int, default=None, help="pin the loop thread to this CPU")
    g.add_argument("--max-p99-lateness-us", type=float, default=None, help="timing budget (default half a period)")
    g.add_argument("--max-p99-latency-us", type=float, default=None,
                   help="timing budget of the sensor-to-brake latency (default one period)")
    g.add_argument("--max-overrun-fraction", type=float, default=None, help="timing budget (default 0.01)")
    g = p.add_argument_group("record")
    g.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where run directories go (default runs/)")
    g.add_argument("--rerun-connect", metavar="URL", default=None,
                   help="also stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    g.add_argument("--rerun-serve", metavar="PORT", type=int, default=None,
                   help="host a gRPC server on 127.0.0.1:PORT for a viewer to connect to")


def _int(text: str, what: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise CliError(f"{what}: expected an integer (decimal or 0x hex), got {text!r}") from None


def _option_value(text: str):
    for convert in (int, float):
        with contextlib.suppress(ValueError):
            return convert(text)
    return {"true": True, "false": False}.get(text.lower(), text)


def read_config_file(path: Path | None) -> dict:
    """The --config TOML as a dict (empty without a file)."""
    if path is None:
        return {}
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CliError(f"--config {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CliError(f"--config {path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - {"bus", "loop", "session", "emulator"})
    if unknown:
        raise CliError(f"--config {path}: unknown table(s) {unknown}; expected bus, loop, session, emulator")
    emulator = data.get("emulator", {})
    bad = sorted(set(emulator) - {"car"}) if isinstance(emulator, dict) else ["(not a table)"]
    if bad or not isinstance(emulator.get("car", ""), str):
        raise CliError(f"--config {path}: [emulator] {bad[0] if bad else 'car'!r}: expected only car = "
                       f"\"PRESET\" or \"car.toml\"")
    return data


def config_table(cls, file_cfg: dict, name: str, source: Path | None):
    """The frozen dataclass cls from the --config file's [name] table (defaults without one), bad keys named."""
    try:
        return from_mapping(cls, file_cfg.get(name, {}), f"--config {source}" if source else "--config", name)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def bus_config(args, file_cfg: dict) -> BusConfig:
    """The bus from --bus (or the config file's [bus], or virtual:rig) and the bus options."""
    try:
        if args.bus is None and "bus" in file_cfg:
            base = BusConfig.from_mapping(file_cfg["bus"], f"{args.config}: [bus]")
        else:
            base = BusConfig.parse(args.bus or "virtual:rig")
        filters = list(base.filters)
        for item in args.filter:
            can_id, sep, mask = item.partition(":")
            filters.append((_int(can_id, "--filter"), _int(mask, "--filter") if sep else 0x7FF))
        options = dict(base.options)
        for item in args.bus_option:
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise CliError(f"--bus-option: expected KEY=VALUE, got {item!r}")
            options[key] = _option_value(value)
        return dataclasses.replace(base, bitrate=args.bitrate if args.bitrate is not None else base.bitrate,
                                   filters=tuple(filters), options=tuple(sorted(options.items())))
    except BusConfigError as exc:
        raise CliError(str(exc)) from None


def loop_config(args, file_cfg: dict) -> LoopConfig:
    """LoopConfig: the config file's [loop], then the command-line overrides."""
    base = config_table(LoopConfig, file_cfg, "loop", args.config)
    scale = args.rate_scale if args.rate_scale is not None else base.rate_scale
    changes = {"rate_scale": scale}
    if args.rate_hz is not None:
        changes["rate_hz"] = args.rate_hz
    elif "rate_hz" not in file_cfg.get("loop", {}):
        changes["rate_hz"] = 1000.0 * scale
    if args.spin_us is not None:
        changes["spin_s"] = args.spin_us * 1e-6
    if args.phase_guard_us is not None:
        changes["phase_guard_s"] = args.phase_guard_us * 1e-6
    if args.no_phase_lock:
        changes["phase_lock"] = False
    rt = base.realtime
    if "realtime" not in file_cfg.get("loop", {}):
        rt = RealtimeRequest(priority=DEFAULT_RT_PRIORITY)
    if args.rt_priority is not None or args.cpu is not None:
        try:
            rt = RealtimeRequest(priority=args.rt_priority if args.rt_priority is not None else rt.priority,
                                 cpu=args.cpu if args.cpu is not None else rt.cpu)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    budget = base.budget
    overrides = {k: v for k, v in (("max_p99_wake_lateness_s", _us(args.max_p99_lateness_us)),
                                   ("max_p99_latency_s", _us(args.max_p99_latency_us)),
                                   ("max_overrun_fraction", args.max_overrun_fraction)) if v is not None}
    try:
        budget = dataclasses.replace(budget, **overrides)
        # spin and guard defaults are for 1 kHz: keep them inside a slower or faster period
        period = 1.0 / changes.get("rate_hz", base.rate_hz)
        if "spin_s" not in changes and "spin_s" not in file_cfg.get("loop", {}):
            changes["spin_s"] = min(base.spin_s, 0.25 * period)
        if "phase_guard_s" not in changes and "phase_guard_s" not in file_cfg.get("loop", {}):
            changes["phase_guard_s"] = min(base.phase_guard_s, 0.3 * period)
        return dataclasses.replace(base, realtime=rt, budget=budget, **changes)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _us(value: float | None) -> float | None:
    return None if value is None else value * 1e-6


def build_spec(args) -> RunSpec:
    """The run's full specification from the command line (and --config)."""
    file_cfg = read_config_file(args.config)
    bus = bus_config(args, file_cfg)
    loop = loop_config(args, file_cfg)
    session = config_table(SessionConfig, file_cfg, "session", args.config)
    car = sim_cmd.load_car(args.car)
    try:
        controller_config = load_config(args.controller_config)
        controller_config.for_car(car)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    if args.duration_s is not None and not args.duration_s > 0:
        raise CliError(f"--duration-s must be positive, got {args.duration_s}")
    if args.maneuver == "human":
        maneuver, note = None, "human driver"
    else:
        speed, note = sim_cmd.resolve_speed(car, args.speed_kph, args.speed_basis)
        kwargs = {"direction": 1 if args.direction == "left" else -1, "handwheel_03g_rad": sim.delta_03g(car)}
        if args.duration_s is not None:
            kwargs["duration_s"] = args.duration_s
        maneuver = sim.build_maneuver(args.maneuver, car, speed, **kwargs)
    driven_source = getattr(args, "emulate_car", None) or file_cfg.get("emulator", {}).get("car")
    driven = sim_cmd.load_car(driven_source) if driven_source else None
    return RunSpec(bus=bus, car=car, maneuver=maneuver, controller=args.controller,
                   controller_config=controller_config, loop=loop, session=session, runs_dir=args.runs_dir,
                   speed_note=note, duration_s=args.duration_s, rerun_connect=args.rerun_connect,
                   rerun_serve_port=args.rerun_serve, car_source=args.car, driven_car=driven,
                   driven_car_source=driven_source)


@contextlib.contextmanager
def signals_to(stop: StopFlag):
    """SIGINT/SIGTERM ask the loop to stop and disarm, SIGQUIT to E-stop (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handlers = {signal.SIGINT: lambda *_: stop.set("interrupted (Ctrl-C)"),
                signal.SIGTERM: lambda *_: stop.set("terminated (SIGTERM)"),
                signal.SIGQUIT: lambda *_: stop.set("E-stop requested (SIGQUIT)", estop=True)}
    previous = {sig: signal.signal(sig, handler) for sig, handler in handlers.items()}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def execute(spec: RunSpec, stop: StopFlag | None = None, emulate: bool = False,
            emulator_speed_mps: float | None = None, firmware_core: str = "python") -> session_mod.Outcome:
    """Run one spec (with the emulated car beside it if asked), mapping bus errors to CliError."""
    stop = stop or StopFlag()
    try:
        outcome = harness.run_with_car(spec, stop, emulate=emulate, car_speed_mps=emulator_speed_mps,
                                       signals=lambda: signals_to(stop), firmware_core=firmware_core)
    except (BusOpenError, ConfigError) as exc:  # ConfigError: the emulated car's (e.g. no C compiler)
        raise CliError(str(exc)) from None
    if outcome.emulator_error is not None:
        print(f"the emulated car stopped: {type(outcome.emulator_error).__name__}: {outcome.emulator_error}")
    return outcome


def print_outcome(outcome: session_mod.Outcome) -> None:
    """Status, timing and where the run is."""
    r = outcome.result
    print(f"run {r.status}: {r.ticks} ticks at {outcome.metadata['config']['rate_hz']:g} Hz, car {r.car_state}")
    for line in describe(r.timing):
        print("  " + line)
    rejected = {k: v for k, v in r.frames["rejected"].items() if v}
    print(f"  frames rx {sum(r.frames['rx'].values())}, tx {sum(r.frames['tx'].values())}, "
          f"rejected {rejected or 'none'}")
    for event in r.safety:
        print(f"  safety: {event['event']}: {event['detail']}")
    print(f"run directory: {outcome.run_dir}")
    print(f"  rerun recording: {outcome.run_dir / 'run.rrd'}")


def main(args) -> int:
    spec = build_spec(args)
    speed = spec.maneuver.speed_mps if spec.maneuver is not None else 0.0
    outcome = execute(spec, emulate=args.emulate or spec.driven_car is not None, emulator_speed_mps=speed,
                      firmware_core=args.firmware)
    print_outcome(outcome)
    if args.report:
        validation_report([outcome.run_dir], outcome.run_dir / "report")
    return 0 if outcome.result.ok and outcome.result.timing["budget"]["within_budget"] else 1

