"""`rig emulate`: the emulated car (firmware, 8-DOF plant, sensors) on a CAN bus, in real time."""
from __future__ import annotations

import argparse
import dataclasses
import signal
import threading

import sim
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run
from rig.hil.busconfig import BusConfig
from rig.cli import CliError, busargs, sim_cmd
from rig.cli.options import from_field, input_file, number, preset_or_file
from rig.cli.run_cmd import DURATION_S
from rig.hil.loop import LoopConfig


def register(sub) -> None:
    p = sub.add_parser("emulate", help="run the emulated car on a CAN bus until stopped",
                       description="Stand in for the scale car: the car firmware reference, the 8-DOF plant and "
                                   "its sensors, in lockstep with a monotonic clock, on any python-can bus.")
    busargs.add_bus_arguments(p, default="none: give one")
    p.add_argument("--car", default="scale10", type=preset_or_file,
                   help=f"preset ({', '.join(sim.preset_names())}) or a car TOML file")
    p.add_argument("--config", type=input_file, default=None,
                   help="emulator TOML: plant_rate_hz, rate_scale, ..., [firmware], [sensors] tables")
    p.add_argument("--rate-scale", type=from_field(LoopConfig, "rate_scale"), default=None,
                   help="scale every rate (and stretch every timeout) by this factor, e.g. 0.1 in a slow guest")
    p.add_argument("--speed-kph", type=number(0.0, 360.0, "km/h", "the car's own initial speed"), default=None,
                   help="initial speed of the car itself, 0 to 360 km/h (default 0)")
    p.add_argument("--firmware", choices=("python", "c"), default=None,
                   help="the car firmware: the Python reference or the C core that is flashed (default python)")
    p.add_argument("--duration-s", type=DURATION_S, default=None, help="stop after this car time (default: until Ctrl-C)")
    p.set_defaults(func=main)


def bus_config(args: argparse.Namespace) -> BusConfig:
    """The bus from --bus or -i/-c (required: the car must be told where the rig is) and the other bus options."""
    if args.bus is None and args.interface is None and args.channel is None:
        raise CliError("expected a bus: --bus INTERFACE:CHANNEL (e.g. virtual:rig), or -i/--interface with "
                       "-c/--channel")
    return busargs.bus_config(args)


def emulator_config(args: argparse.Namespace) -> EmulatorConfig:
    """The emulator configuration: --config file (or defaults), then the command-line overrides."""
    try:
        config = EmulatorConfig.load(args.config) if args.config is not None else EmulatorConfig()
        overrides = {}
        if args.rate_scale is not None:
            overrides["rate_scale"] = args.rate_scale
        if args.firmware is not None:
            overrides["firmware_core"] = args.firmware
        if args.speed_kph is not None:
            overrides["initial_speed_mps"] = args.speed_kph / 3.6
        return dataclasses.replace(config, **overrides)
    except sim.ConfigError as exc:
        raise CliError(str(exc)) from None


def main(args: argparse.Namespace) -> int:
    bus_cfg = bus_config(args)
    config = emulator_config(args)
    params = sim_cmd.load_car(args.car)
    # not held to the car's WHEEL_SPEED limit as rig run's entry speed is: a test car may start beyond what
    # its frames report (tests/firmware_proto/test_emulator.py's watchdog test on vcan starts scale10 at 28.8 km/h)
    car = EmulatedCar(params, config)  # a bad combination of settings is a ConfigError: rig.cli answers it
    bus = bus_cfg.open()  # a BusOpenError names interface and channel: bad input, exit 2
    stop = threading.Event()
    restore = _stop_on_signals(stop)
    where = bus_cfg.name
    print(f"emulating {params.name} on {where}: {config.firmware_core} firmware, {car.tick_rate_hz:g} Hz ticks, "
          f"rate scale {config.rate_scale:g}, "
          f"{'for %g s' % args.duration_s if args.duration_s else 'until Ctrl-C'}", flush=True)
    try:
        stats = run(bus, car, stop, duration_s=args.duration_s)  # PlantDiverged is a RunFailed: exit 1
    finally:
        restore()
        bus.shutdown()
    print(f"stopped at {stats.sim_time_s:.3f} s car time, state {stats.state.name}: {stats.ticks} ticks in "
          f"{stats.plant_steps} steps, {stats.frames_sent} frames sent, {stats.frames_received} received ({stats.frames_rejected} rejected), "
          f"{stats.send_errors} send errors, {stats.overruns} overruns, max lag {1000 * stats.max_lag_s:.2f} ms, "
          f"gave up {1000 * stats.given_up_s:.1f} ms of real time at the overruns")
    return 0


def _stop_on_signals(stop: threading.Event):
    """Set `stop` on SIGINT/SIGTERM (main thread only); returns a function restoring the old handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    return lambda: [signal.signal(sig, handler) for sig, handler in previous.items()]
