"""`rig check`: bring up a car before its first run -- its frames against the DBC, the guided sign checks, battery
and bus -- and write the check record `rig run` and `rig campaign` require before arming a real car
(rig.hil.check, rig.hil.check_record). This module parses and prints."""
from __future__ import annotations

import sys
import time

import firmware_proto
from rig.hil.busconfig import BusOpenError
from rig.cli import CliError, busargs, sim_cmd
from rig.cli.options import from_field, number, out_path, output_dir, preset_or_file
from rig.hil import check as chk
from rig.hil.bus_capacity import assess
from rig.hil.check_record import DEFAULT_CHECKS_DIR, CheckRecord, car_sha256, firmware_identity, utc_now, write_record

EXIT_OK, EXIT_FAILED = 0, 1
EMULATED_RATE_SCALE = 0.25


def register(sub) -> None:
    p = sub.add_parser("check", help="bring up a car: frames against the DBC, guided sign checks, battery, bus; "
                                     "writes the check record that run and campaign require",
                       description="Listens to the car (nothing is sent: the car stays DISARMED), shows every "
                                   "frame's rate and values against the DBC, calibrates the IMU at rest, then walks "
                                   "you through guided checks (tilt right, turn left, roll forward, steer left, spin "
                                   "each wheel), each with the sign it expects. Ends with a verdict and a check "
                                   "record in --checks-dir; a real car is not armed by `rig run` or `rig campaign` "
                                   "without a passed record newer than its car file.")
    busargs.add_bus_arguments(p)
    p.add_argument("--car", default="scale10", type=preset_or_file,
                   help="the car's file (or a preset): its IMU mounting and its hash go into the record")
    p.add_argument("--emulate", action="store_true",
                   help="check the emulated car (in a thread of this process, on a virtual bus), moved by an "
                        "emulated hand: the whole check unattended")
    p.add_argument("--emulate-car", metavar="FILE|PRESET", default=None, type=preset_or_file,
                   help="the parameter set the emulated car drives with (implies --emulate; default: --car)")
    p.add_argument("--yes", action="store_true",
                   help="do not wait for Enter before each step (scripted use; each step still waits for the "
                        "motion up to --step-timeout-s)")
    p.add_argument("--checks-dir", type=out_path, default=DEFAULT_CHECKS_DIR,
                   help=f"where check records go (default {DEFAULT_CHECKS_DIR}; run and campaign read it)")
    p.add_argument("--watch-s", type=number(0.0, 3600.0, "s", "up to an hour of live frames"), default=0.0,
                   help="first show every frame's live rate and values against the DBC, once a second, this long "
                        "(e.g. while wiring the car)")
    p.add_argument("--min-battery-v", type=from_field(chk.CheckSettings, "min_battery_V"), default=None,
                   help="refuse a battery below this (default: only the car's own low-battery flag)")
    p.add_argument("--step-timeout-s", type=from_field(chk.CheckSettings, "step_timeout_s"), default=None,
                   help="how long a guided step waits for its motion (default 10)")
    p.add_argument("--rate-scale", type=from_field(chk.CheckSettings, "rate_scale"), default=None,
                   help=f"the car's rate scale (default 1; with --emulate {EMULATED_RATE_SCALE:g}: the emulated car "
                        f"shares this process's interpreter, and at 1 it fell to 590 of its 1000 IMU frames/s here)")
    p.set_defaults(func=main)


class ConsoleOperator:
    """The person at the rig: each step's instruction, Enter to go, s to skip, q to stop."""

    def __init__(self, wait: bool):
        self.wait = wait

    def begin(self, step) -> bool:
        print(f"\n>>> {step.instruction}\n    expected: {step.expect}", flush=True)
        if not self.wait:
            return True
        try:
            answer = input("    press Enter, then do it (s skips, q stops): ").strip().lower()
        except EOFError:
            raise CliError("rig check: stdin closed during a guided step (use --yes for scripted use)") from None
        if answer == "q":
            raise KeyboardInterrupt
        return answer != "s"

    def end(self, step) -> None:
        print("    done: put the car back down, level and still", flush=True)


def main(args) -> int:
    car = sim_cmd.load_car(args.car)
    emulate = args.emulate or args.emulate_car is not None
    if not emulate and not args.yes and not sys.stdin.isatty():
        raise CliError("rig check: the guided checks need a person at the console (stdin is not a terminal); "
                       "pass --yes to follow them without Enter, or --emulate for the emulated car")
    output_dir(args.checks_dir, "--checks-dir")
    scale = args.rate_scale if args.rate_scale is not None else (EMULATED_RATE_SCALE if emulate else 1.0)
    settings = chk.CheckSettings(rate_scale=scale, min_battery_V=args.min_battery_v,
                                 **({"step_timeout_s": args.step_timeout_s} if args.step_timeout_s else {}))
    default = "virtual:rig-check" if emulate else "virtual:rig"
    bus_config = busargs.bus_config(args, default=default)
    if emulate and bus_config.interface != "virtual":
        raise CliError(f"--emulate: the checked emulated car runs in this process on a virtual bus, got --bus "
                       f"{bus_config.name}")
    driven = sim_cmd.load_car(args.emulate_car) if args.emulate_car else car
    capacity = assess(bus_config, settings.rate_scale)
    if not capacity.ok:
        print(f"  WARNING: {capacity.message}", flush=True)
    print(f"rig check: car {car.name} ({args.car}) on {bus_config.name}" + (" (emulated)" if emulate else ""),
          flush=True)
    try:
        if emulate:
            outcome = _check_emulated(car, driven, bus_config, settings, args.watch_s)
        else:
            bus = bus_config.open()
            try:
                monitor = chk.Monitor(bus, car, rate_scale=settings.rate_scale)
                watch(monitor, args.watch_s)
                outcome = chk.run_check(monitor, ConsoleOperator(wait=not args.yes), settings, progress=_say)
            finally:
                bus.shutdown()
    except BusOpenError as exc:
        raise CliError(str(exc)) from None
    when, epoch = utc_now()
    record = CheckRecord(car_name=car.name, car_source=args.car, car_sha256=car_sha256(car), checked_utc=when,
                         checked_epoch_s=epoch, bus=bus_config.name, emulated=emulate,
                         firmware_version=outcome.firmware_version,
                         firmware_sha256=firmware_identity(outcome.firmware_version, firmware_proto.dbc_text()),
                         battery_V=outcome.battery_V, items=tuple(outcome.items))
    path = write_record(record, args.checks_dir, car)
    failed = record.failures
    print(f"verdict: {record.verdict.upper()} ({len(record.items) - len(failed)} of {len(record.items)} checks "
          f"passed" + (f"; failed: {', '.join(i.name for i in failed)}" if failed else "") + ")")
    print(f"check record: {path}")
    return EXIT_OK if record.passed else EXIT_FAILED


def watch(monitor, seconds: float) -> None:
    """The frames' live rates and values, a table a second, for `seconds`."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        monitor.reset_rates()
        monitor.listen(min(1.0, end - time.monotonic()))
        print(f"--- {time.strftime('%H:%M:%S')} ---", flush=True)
        for line in monitor.table():
            print("  " + line, flush=True)


def _say(line: str) -> None:
    print(line, flush=True)


def _check_emulated(car, driven, bus_config, settings, watch_s: float = 0.0):
    from rig.hil import harness
    from rig.hil.check_emulated import EmulatedHand
    with harness.emulated_car(driven, bus_config, settings.rate_scale) as worker:
        bus = bus_config.open()
        hand = EmulatedHand(worker.car)
        try:
            monitor = chk.Monitor(bus, car, rate_scale=settings.rate_scale)
            watch(monitor, watch_s)
            return chk.run_check(monitor, _Announcing(hand), settings, progress=_say)
        finally:
            hand.close()
            bus.shutdown()


class _Announcing:
    """The emulated hand, with each step's instruction printed as a person would read it."""

    def __init__(self, hand):
        self.hand = hand

    def begin(self, step) -> bool:
        print(f">>> {step.instruction} (the emulated hand does it)\n    expected: {step.expect}", flush=True)
        return self.hand.begin(step)

    def end(self, step) -> None:
        self.hand.end(step)
