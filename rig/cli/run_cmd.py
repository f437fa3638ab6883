"""`rig run`: one HIL run of the fixed-rate loop against the real car or an emulated car on a CAN bus."""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import signal
import threading
from pathlib import Path

import sim
from rollover.settings import ConfigError
from rig.hil.busconfig import BusConfig, BusConfigError, BusOpenError
from rig.hil.car_process import CarProcessError
from rig.cli import CliError, busargs, controller_args, sim_cmd
from rig.cli.controller_args import SPEC_HELP, controller_spec
from rig.cli.options import (available_cpu, from_field, input_file, maneuver_name, number, out_path,
                             preset_or_file)
from rig.hil.loop import LoopConfig, StopFlag
from rig.hil.session import RunSpec, SessionConfig
from runformat.run import RunMetadata
from rig.hil import harness, runspec, session as session_mod
from rig.campaign.demo import validation_report
from rig.hil.timing import describe
from rig.hil.bus_capacity import assess
from rig.hil.check_record import DEFAULT_CHECKS_DIR, require_check


def _maneuver_or_human(text: str) -> str:
    return text if text == "human" else maneuver_name(text)


HUMAN_NEEDS = ("--maneuver human: the car's firmware arms only while it receives valid DRIVE_CMD frames, and a "
               "human-driven run sends none (the rig would only brake); it needs a car firmware that takes steering "
               "and throttle from its radio receiver and arms without DRIVE_CMD, which firmware_proto does not have")
DEFAULT_RT_PRIORITY = runspec.DEFAULT_RT_PRIORITY
DURATION_S = number(0.0, 3600.0, "s", "a maneuver or a human-driven session of up to an hour", lo_open=True)
RERUN_SCHEMES = ("rerun", "rerun+http", "rerun+https")


def rerun_url(text: str) -> str:
    """--rerun-connect: a Rerun viewer's gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy."""
    from urllib.parse import urlsplit
    expected = f"expected a Rerun viewer URL like rerun+http://127.0.0.1:9876/proxy, got {text!r}"
    try:
        url = urlsplit(text)
        port = url.port
    except ValueError:
        raise argparse.ArgumentTypeError(expected) from None
    if url.scheme not in RERUN_SCHEMES or not url.hostname or " " in text:
        raise argparse.ArgumentTypeError(f"{expected} (scheme one of {', '.join(RERUN_SCHEMES)})")
    if port is not None and not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(expected)
    return text


def register(sub) -> None:
    p = sub.add_parser("run", help="run the HIL loop against a car on a CAN bus (real or emulated)",
                       description="Connect to the car, calibrate, arm, drive the maneuver at the scaled speed with "
                                   "the controller closed over CAN, disarm; everything recorded in a run directory. "
                                   "Ctrl-C or SIGTERM stops (disarm), SIGQUIT (Ctrl-\\) is an E-stop.")
    busargs.add_bus_arguments(p)
    sim_cmd.add_car_arguments(p)
    p.set_defaults(car="scale10")
    p.add_argument("--maneuver", type=_maneuver_or_human, default="fishhook", metavar="NAME|FILE.csv|human",
                   help=f"scripted maneuver ({', '.join(sim.catalog.NAMES)}) or a steering profile FILE.csv "
                        "(t_s,steer_rad); `human` (follow a human driver, only brake) is refused: the firmware "
                        "arms only with DRIVE_CMD")
    p.add_argument("--direction", choices=("left", "right"), default="left", help="first steer direction")
    p.add_argument("--duration-s", type=DURATION_S, default=None,
                   help="maneuver length (default: the maneuver's own; human: until Ctrl-C)")
    add_loop_arguments(p)
    p.add_argument("--emulate", action="store_true",
                   help="also run the emulated car (firmware_proto.emulator), in another process (see --car-mode)")
    add_emulate_car_argument(p)
    p.add_argument("--report", action="store_true", help="write the validation report of the run afterwards")
    add_arming_arguments(p)
    p.set_defaults(func=main)


def add_arming_arguments(p: argparse.ArgumentParser) -> None:
    """--yes, --checks-dir, --skip-check, --min-battery-v: what arming a real car asks (run, campaign)."""
    g = p.add_argument_group("arming a real car (not --emulate)")
    g.add_argument("--yes", action="store_true",
                   help="arm without asking (scripted use); without it a real car is armed only after the operator "
                        "answers y at the console, and never when stdin is not a terminal")
    g.add_argument("--checks-dir", type=out_path, default=DEFAULT_CHECKS_DIR,
                   help=f"where `rig check` wrote the car's check record (default {DEFAULT_CHECKS_DIR})")
    g.add_argument("--skip-check", action="store_true",
                   help="arm a real car without a passed check record newer than its car file (recorded in run.json)")
    g.add_argument("--min-battery-v", type=from_field(SessionConfig, "min_battery_V"), default=None,
                   help="refuse to arm below this battery voltage, 3 to 20 V for 1S-4S packs (default: the car's own "
                        "low-battery flag only)")


def add_emulate_car_argument(p: argparse.ArgumentParser, default: str | None = None) -> None:
    """--emulate-car: the emulated car's own parameter set, apart from the rig's model car (--car)."""
    p.add_argument("--emulate-car", metavar="FILE|PRESET", default=default, type=preset_or_file,
                   help="the parameter set the emulated car drives with (implies --emulate; default: the --config "
                        "file's [emulator] car, else the --car model itself); run.json records it as driven_car"
                        + (f" (default here: {default})" if default else ""))


def add_loop_arguments(p: argparse.ArgumentParser) -> None:
    """Controller, loop timing, realtime, record and telemetry options shared by run and demo."""
    p.add_argument("--controller", type=controller_spec, default="pid-ltr", metavar="SPEC",
                   help=f"the controller: {SPEC_HELP} (default pid-ltr); imported, built and called once "
                        "before the car is armed")
    p.add_argument("--firmware", choices=("python", "c"), default="python",
                   help="the emulated car's firmware: the Python reference or the C core (firmware_proto/c)")
    p.add_argument("--controller-config", type=input_file, default=None,
                   help="the controller's settings: for a built-in law a controller TOML (default: the shipped "
                        "settings, scaled to the car), for a plain-Python controller the table its class gets")
    p.add_argument("--car-mode", choices=("process", "thread"), default="process",
                   help="the emulated car in another process (default; on a pty link of its own, or on the "
                        "--bus if it is socketcan) or in a thread of this one (on a virtual bus)")
    p.add_argument("--config", type=input_file, default=None,
                   help="TOML with optional [bus], [loop] (with [loop.realtime], [loop.budget]), [session] and "
                        "[metadata] (site, surface, temperature_C, tires, notes: recorded in run.json) tables")
    g = p.add_argument_group("loop timing")
    g.add_argument("--rate-hz", type=from_field(LoopConfig, "rate_hz"), default=None,
                   help="loop rate, at least 250 x rate scale (default 1000 x rate scale)")
    g.add_argument("--rate-scale", type=from_field(LoopConfig, "rate_scale"), default=None,
                   help="the car's rate scale (frame rates x scale, timeouts / scale), e.g. 0.25 in a slow guest")
    g.add_argument("--spin-us", type=from_field(LoopConfig, "spin_s", 1e-6, "us"), default=None,
                   help="spin this long before each deadline (default 250)")
    g.add_argument("--phase-guard-us", type=from_field(LoopConfig, "phase_guard_s", 1e-6, "us"), default=None,
                   help="tick this long after (nearly) all of the car's IMU frames arrived (default 150)")
    g.add_argument("--no-phase-lock", action="store_true", help="free-running deadline grid")
    g.add_argument("--rt-priority", type=number(0, 99, "", "SCHED_FIFO's priorities", integer=True), default=None,
                   help=f"SCHED_FIFO priority 1..99 of the loop thread where permitted, 0: off "
                        f"(default {DEFAULT_RT_PRIORITY}; refused without the privilege, and recorded so)")
    g.add_argument("--cpu", type=available_cpu, default=None,
                   help="pin the loop thread to this CPU")
    budget_us = number(1.0, 1e6, "us", "a timing budget: 1 us to 1 s")
    g.add_argument("--max-p99-lateness-us", type=budget_us, default=None, help="timing budget (default half a period)")
    g.add_argument("--max-p99-latency-us", type=budget_us, default=None,
                   help="timing budget of the sensor-to-brake latency (default one period)")
    g.add_argument("--max-overrun-fraction", type=number(0.0, 1.0, "", "a fraction of the ticks"), default=None,
                   help="timing budget (default 0.01)")
    g = p.add_argument_group("record")
    g.add_argument("--runs-dir", type=out_path, default=Path("runs"), help="where run directories go (default runs/)")
    g.add_argument("--rerun-connect", metavar="URL", default=None, type=rerun_url,
                   help="also stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    g.add_argument("--rerun-serve", metavar="PORT", type=number(1, 65535, "", "a TCP port", integer=True), default=None,
                   help="host a gRPC server on 127.0.0.1:PORT for a viewer to connect to")
    g.add_argument("--log-format", type=log_formats, default=("blf",), metavar="FORMATS",
                   help="copies of frames.log (candump, always written) made when the run closes: blf, mf4 or "
                        "blf,mf4 (default blf)")
    g.add_argument("--no-twin", dest="twin", action="store_false",
                   help="do not run the model's twin alongside the run (run.rrd's /twin/; rig.hil.twin)")
    g.add_argument("--note", dest="notes", action="append", type=note_text, default=[], metavar="TEXT",
                   help="a note on the run, recorded in run.json's metadata.notes after the --config file's "
                        "[metadata] notes (repeatable)")


def log_formats(text: str) -> tuple[str, ...]:
    """--log-format: a comma-separated list of rig.hil.record.LOG_FORMATS (frames.log is always written)."""
    from rig.hil.record import LOG_FORMATS
    names = tuple(dict.fromkeys(n.strip().lower() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in LOG_FORMATS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"log format {(bad or [text])[0]!r}; expected a comma-separated list of "
                                         f"{', '.join(LOG_FORMATS)} (frames.log, candump, is always written)")
    return names


def note_text(text: str) -> str:
    """--note: one line of text (run.json's metadata.notes)."""
    if not text.strip() or any(ord(c) < 32 for c in text):
        raise argparse.ArgumentTypeError(f"expected a note of one line of text, got {text!r}")
    return text


def read_config_file(path: Path | None) -> dict:
    """The --config TOML as a dict (empty without a file)."""
    try:
        return runspec.read_run_config(path)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def config_table(cls, file_cfg: dict, name: str, source: Path | None):
    """The frozen dataclass cls from the --config file's [name] table (defaults without one), bad keys named."""
    try:
        return runspec.config_table(cls, file_cfg, name, source)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def bus_config(args, file_cfg: dict) -> BusConfig:
    """The bus from --bus or -i/-c (or the config file's [bus], or virtual:rig) and the other bus options."""
    try:
        base = runspec.file_bus(file_cfg, args.config)
    except BusConfigError as exc:
        raise CliError(str(exc)) from None
    return busargs.bus_config(args, base)


def loop_config(args, file_cfg: dict) -> LoopConfig:
    """LoopConfig: the config file's [loop], then the command-line overrides."""
    over = runspec.LoopOverrides(
        rate_scale=args.rate_scale, rate_hz=args.rate_hz, spin_s=_us(args.spin_us),
        phase_guard_s=_us(args.phase_guard_us), phase_lock=not args.no_phase_lock, rt_priority=args.rt_priority,
        cpu=args.cpu, max_p99_wake_lateness_s=_us(args.max_p99_lateness_us),
        max_p99_latency_s=_us(args.max_p99_latency_us), max_overrun_fraction=args.max_overrun_fraction)
    try:
        return runspec.loop_config(file_cfg, args.config, over)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def _us(value: float | None) -> float | None:
    return None if value is None else value * 1e-6


def build_spec(args) -> RunSpec:
    """The run's full specification from the command line (and --config): rig.hil.runspec.build_run_spec."""
    file_cfg = read_config_file(args.config)
    bus = bus_config(args, file_cfg)
    loop = loop_config(args, file_cfg)
    session = config_table(SessionConfig, file_cfg, "session", args.config)
    run_metadata = config_table(RunMetadata, file_cfg, "metadata", args.config)
    run_metadata = dataclasses.replace(run_metadata, notes=run_metadata.notes + tuple(getattr(args, "notes", ())))
    if getattr(args, "min_battery_v", None) is not None:
        session = dataclasses.replace(session, min_battery_V=args.min_battery_v)
    loaded = controller_args.load(args.controller, args.controller_config)
    if args.maneuver == "human":
        sim_cmd.load_car(args.car)
        raise CliError(HUMAN_NEEDS)
    driven_source = getattr(args, "emulate_car", None) or file_cfg.get("emulator", {}).get("car")
    request = runspec.RunRequest(
        car=args.car, maneuver=args.maneuver, speed_kph=args.speed_kph, controller=loaded,
        controller_settings_source=str(args.controller_config), speed_basis=args.speed_basis,
        direction=args.direction, duration_s=args.duration_s, bus=bus, loop=loop, session=session,
        runs_dir=args.runs_dir, emulate_car=driven_source, rerun_connect=args.rerun_connect,
        rerun_serve_port=args.rerun_serve, twin=args.twin, log_formats=args.log_format, run_metadata=run_metadata)
    try:
        return runspec.build_run_spec(request)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


car_speed_limit = runspec.car_speed_limit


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
            emulator_speed_mps: float | None = None, car_mode: str = "process",
            firmware_core: str = "python") -> session_mod.Outcome:
    """Run one spec (with the emulated car beside it if asked), mapping bus and car errors to CliError."""
    stop = stop or StopFlag()
    if emulate and car_mode == "thread" and spec.bus.interface != "virtual":
        raise CliError(f"--car-mode thread: the car in a thread needs a virtual bus, got --bus {spec.bus.name}")
    try:
        outcome = harness.run_with_car(spec, stop, emulate=emulate, car_speed_mps=emulator_speed_mps,
                                       signals=lambda: signals_to(stop), car_mode=car_mode,
                                       announce=lambda text: print("  " + text, flush=True),
                                       firmware_core=firmware_core)
    except (BusOpenError, CarProcessError, ConfigError) as exc:  # ConfigError: the emulated car's (no C compiler)
        raise CliError(str(exc)) from None
    return outcome  # an emulated car that stopped is logged by rig.hil.harness and kept in outcome.emulator_error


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
    twin = outcome.metadata.get("twin")
    if twin:
        why = f" ({twin['reason']})" if twin.get("reason") else ""
        print(f"  model's twin ({twin['model']}): {twin['status']}{why}, {twin['model_s']:.2f} s of the run in "
              f"{twin['compute_s'] * 1e3:.0f} ms of the record writer")
    others = [outcome.metadata["files"][k] for k in ("frames_blf", "frames_mf4") if outcome.metadata["files"].get(k)]
    if others:
        print(f"  frames also in: {', '.join(others)}")


def real_car(spec: RunSpec, emulate: bool) -> bool:
    """A run that arms a car the rig does not emulate: not --emulate, on a bus other processes reach (python-can
    `virtual` is this process's own: no car but one started here is on it)."""
    return not emulate and spec.driven_car is None and spec.bus.interface != "virtual"


def prepare_real_car(spec: RunSpec, args, what: str = "run") -> RunSpec:
    """Before arming a real car: its check record (or --skip-check), the bus's capacity, the operator's yes.
    Returns the spec with what was decided in run.json's settings."""
    if args.skip_check:
        check = "skipped (--skip-check)"
    else:
        check = require_check(spec.car, spec.car_source, args.checks_dir)  # CheckRefused: one line, exit 2
    print(f"  car check: {check}", flush=True)
    capacity = assess(spec.bus, spec.loop.rate_scale)
    if not capacity.ok:
        print(f"  WARNING: {capacity.message}", flush=True)
    confirm_arming(f"arm the real car {spec.car.name} on {spec.bus.name} and {what}", args.yes)
    return dataclasses.replace(spec, extra={**spec.extra, "arming": {"check": check, "confirmed": "--yes" if args.yes
                                                                     else "operator", "bus_capacity": capacity.message
                                                                     or "ok"}})


def confirm_arming(question: str, yes: bool) -> None:
    """The operator's y before a real car is armed; --yes answers it; no terminal on stdin is a refusal."""
    import sys
    if yes:
        return
    if not sys.stdin.isatty():
        raise CliError(f"not arming: {question} needs the operator's y at a terminal, and stdin is not one "
                       f"(pass --yes for scripted use)")
    try:
        answer = input(f"{question}? Clear the track, hand on the E-stop. [y/N] ").strip().lower()
    except EOFError:
        answer = ""
    if answer not in ("y", "yes"):
        raise CliError(f"not arming: the operator answered {answer or 'nothing'!r} (expected y)")


def main(args) -> int:
    spec = build_spec(args)
    emulate = args.emulate or spec.driven_car is not None
    if real_car(spec, emulate):
        spec = prepare_real_car(spec, args, f"drive a {spec.maneuver.name} at {spec.maneuver.speed_mps * 3.6:.1f} km/h")
    speed = spec.maneuver.speed_mps if spec.maneuver is not None else 0.0
    outcome = execute(spec, emulate=emulate, emulator_speed_mps=speed,
                      car_mode=args.car_mode,
                      firmware_core=args.firmware)
    print_outcome(outcome)
    if args.report:
        validation_report([outcome.run_dir], outcome.run_dir / "report")
    return 0 if outcome.result.ok and outcome.result.timing["budget"]["within_budget"] else 1

