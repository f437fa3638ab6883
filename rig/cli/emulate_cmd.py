"""`rig emulate`: the emulated car (firmware, 8-DOF plant, sensors) on a CAN bus, in real time."""
from __future__ import annotations

import argparse
import dataclasses
import signal
import threading
from pathlib import Path

import can

import sim
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, PlantDiverged, run
from rig.cli import CliError


def register(sub) -> None:
    p = sub.add_parser("emulate", help="run the emulated car on a CAN bus until stopped",
                       description="Stand in for the scale car: the car firmware reference, the 8-DOF plant and "
                                   "its sensors, in lockstep with a monotonic clock, on any python-can bus.")
    p.add_argument("--bus", metavar="INTERFACE:CHANNEL", help="e.g. virtual:rig, socketcan:vcan0")
    p.add_argument("--interface", help=f"python-can interface ({', '.join(sorted(can.VALID_INTERFACES))})")
    p.add_argument("--channel", help="python-can channel, with --interface")
    p.add_argument("--bitrate", type=int, default=None, help="bit/s, for interfaces that set it (default: untouched)")
    p.add_argument("--car", default="scale10", help=f"preset ({', '.join(sim.preset_names())}) or a car TOML file")
    p.add_argument("--config", type=Path, default=None,
                   help="emulator TOML: plant_rate_hz, rate_scale, ..., [firmware], [sensors] tables")
    p.add_argument("--rate-scale", type=float, default=None,
                   help="scale every rate (and stretch every timeout) by this factor, e.g. 0.1 in a slow guest")
    p.add_argument("--speed-kph", type=float, default=None, help="initial speed of the car itself (default 0)")
    p.add_argument("--firmware", choices=("python", "c"), default=None,
                   help="the car firmware: the Python reference or the C core that is flashed (default python)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this car time (default: until Ctrl-C)")
    p.set_defaults(func=main)


def bus_arguments(args: argparse.Namespace) -> dict:
    """python-can Bus keyword arguments from --bus or --interface/--channel (and --bitrate)."""
    if args.bus is not None:
        if args.interface is not None or args.channel is not None:
            raise CliError("give either --bus INTERFACE:CHANNEL or --interface and --channel, not both")
        interface, sep, channel = args.bus.partition(":")
        if not sep or not interface or not channel:
            raise CliError(f"--bus: expected INTERFACE:CHANNEL (e.g. virtual:rig), got {args.bus!r}")
    elif args.interface is not None and args.channel is not None:
        interface, channel = args.interface, args.channel
    else:
        raise CliError("expected --bus INTERFACE:CHANNEL, or both --interface and --channel")
    if interface not in can.VALID_INTERFACES:
        raise CliError(f"unknown CAN interface {interface!r}; expected one of {', '.join(sorted(can.VALID_INTERFACES))}")
    kwargs = {"interface": interface, "channel": channel}
    if args.bitrate is not None:
        kwargs["bitrate"] = args.bitrate
    return kwargs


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
    bus_kwargs = bus_arguments(args)
    config = emulator_config(args)
    try:
        params = sim.load_car(args.car)
    except sim.ConfigError as exc:
        raise CliError(str(exc)) from None
    try:
        car = EmulatedCar(params, config)
    except sim.ConfigError as exc:
        raise CliError(str(exc)) from None
    try:
        bus = can.Bus(**bus_kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise CliError(f"cannot open {bus_kwargs['interface']}:{bus_kwargs['channel']}: {exc}") from None
    stop = threading.Event()
    restore = _stop_on_signals(stop)
    where = f"{bus_kwargs['interface']}:{bus_kwargs['channel']}"
    print(f"emulating {params.name} on {where}: {config.firmware_core} firmware, {car.tick_rate_hz:g} Hz ticks, "
          f"rate scale {config.rate_scale:g}, "
          f"{'for %g s' % args.duration_s if args.duration_s else 'until Ctrl-C'}", flush=True)
    try:
        stats = run(bus, car, stop, duration_s=args.duration_s)
    except PlantDiverged as exc:
        raise CliError(str(exc)) from None
    finally:
        restore()
        bus.shutdown()
    print(f"stopped at {stats.sim_time_s:.3f} s car time, state {stats.state.name}: {stats.ticks} ticks, "
          f"{stats.frames_sent} frames sent, {stats.frames_received} received ({stats.frames_rejected} rejected), "
          f"{stats.send_errors} send errors, {stats.overruns} overruns, max lag {1000 * stats.max_lag_s:.2f} ms")
    return 0


def _stop_on_signals(stop: threading.Event):
    """Set `stop` on SIGINT/SIGTERM (main thread only); returns a function restoring the old handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    return lambda: [signal.signal(sig, handler) for sig, handler in previous.items()]
