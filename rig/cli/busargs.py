"""CAN bus options in python-can's own dialect (can.cli.add_bus_arguments), checked, for run, emulate and demo.

    -i/--interface NAME  -c/--channel NAME  -b/--bitrate BIT/S  --filter CAN_ID:MASK ...  --bus-kwargs KEY=VALUE ...
    --bus INTERFACE:CHANNEL      the rig's short form of -i INTERFACE -c CHANNEL (e.g. socketcan:vcan0)

Same option names, destinations and value syntax as can.cli (filters in hex, as python-can's tools
read them; keyword values through can.util.cast_from_string), so `python -m can.logger` and `rig run`
are driven alike; a test holds the names to the installed python-can's. Why not can.cli's parser
functions themselves: their filter action prints to stdout and dies with a traceback on a bad hex
digit, create_bus_from_namespace answers any failure with the whole namespace, and nothing bounds the
bit rate or the 11-bit IDs. Here every value is checked where it is typed, and the bus becomes a
rig.hil.busconfig.BusConfig (recorded in run.json, opened with an error naming interface and channel).
Classic CAN only: the DBC's frames are classic, so can.cli's --fd, --data-bitrate and --timing are left out.
"""
from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import can
from can.util import cast_from_string

from rig.hil.busconfig import MAX_BITRATE, MIN_BITRATE, BusConfig, BusConfigError
from rig.cli.options import number

BITRATE = number(MIN_BITRATE, MAX_BITRATE, "bit/s", "classic CAN's bit rates", integer=True)
OMITTED = ("--fd", "--data-bitrate", "--timing")  # can.cli's CAN FD and bit-timing options


def can_filter(text: str) -> tuple[int, int]:
    """CAN_ID:MASK in hex (python-can's tools: `--filter 100:7FC`), both standard 11-bit IDs (0..7FF)."""
    can_id, sep, mask = text.partition(":")
    try:
        pair = (int(can_id, 16), int(mask, 16)) if sep else None
    except ValueError:
        pair = None
    if pair is None or not all(0 <= v <= 0x7FF for v in pair):
        raise argparse.ArgumentTypeError(f"expected CAN_ID:MASK in hex, both 0..7FF (e.g. 100:7FC), got {text!r}")
    return pair


def bus_kwarg(text: str) -> tuple[str, Any]:
    """KEY=VALUE, the value read as python-can's tools read it (can.util.cast_from_string)."""
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE with KEY a Python name (e.g. sleep_after_open=0), "
                                         f"got {text!r}")
    return key, cast_from_string(value)


def add_bus_arguments(p: argparse.ArgumentParser, default: str = "virtual:rig") -> None:
    """python-can's bus options (can.cli.add_bus_arguments, classic CAN) and the --bus short form."""
    g = p.add_argument_group("CAN bus (python-can's can.cli options)")
    g.add_argument("--bus", metavar="INTERFACE:CHANNEL", default=None,
                   help=f"short for -i INTERFACE -c CHANNEL, e.g. socketcan:can0, socketcan:vcan0, "
                        f"slcan:/dev/ttyACM0@115200, virtual:rig (default {default}, or the --config file's [bus])")
    g.add_argument("-i", "--interface", dest="interface", default=None, choices=sorted(can.VALID_INTERFACES),
                   metavar="INTERFACE", help=f"python-can interface ({', '.join(sorted(can.VALID_INTERFACES))})")
    g.add_argument("-c", "--channel", dest="channel", default=None, metavar="CHANNEL",
                   help="python-can channel, e.g. can0, vcan0, /dev/ttyACM0@115200 (with -i)")
    g.add_argument("-b", "--bitrate", dest="bitrate", type=BITRATE, default=None, metavar="BITRATE",
                   help="bit/s, 10000 to 1000000, for interfaces that set it (default: untouched)")
    g.add_argument("--filter", dest="can_filters", nargs="+", action="extend", type=can_filter, default=None,
                   metavar="CAN_ID:MASK", help="receive filters in hex, e.g. --filter 100:7FC 200:7F0 "
                                               "(default: every frame)")
    g.add_argument("--bus-kwargs", dest="bus_kwargs", nargs="+", action="extend", type=bus_kwarg, default=None,
                   metavar="KEY=VALUE", help="more python-can interface arguments, e.g. sleep_after_open=0")


def bus_config(args: argparse.Namespace, base: BusConfig | None = None, default: str = "virtual:rig") -> BusConfig:
    """The BusConfig the options name: --bus or -i/-c (else base, else default), then bit rate, filters, kwargs."""
    from rig.cli import CliError
    if args.bus is not None and (args.interface is not None or args.channel is not None):
        raise CliError(f"--bus {args.bus}: expected either --bus INTERFACE:CHANNEL or -i/--interface with "
                       f"-c/--channel, not both")
    if (args.interface is None) != (args.channel is None):
        given, missing = ("-i/--interface", "-c/--channel") if args.channel is None else ("-c/--channel",
                                                                                            "-i/--interface")
        raise CliError(f"{given} {args.interface or args.channel}: expected {missing} with it (or --bus "
                       f"INTERFACE:CHANNEL)")
    try:
        if args.bus is not None:
            config = BusConfig.parse(args.bus)
        elif args.interface is not None:
            config = BusConfig(interface=args.interface, channel=args.channel)
        elif base is not None:
            config = base
        else:
            config = BusConfig.parse(default)
        options = {**dict(config.options), **dict(args.bus_kwargs or ())}
        return dataclasses.replace(
            config, bitrate=args.bitrate if args.bitrate is not None else config.bitrate,
            filters=(*config.filters, *(args.can_filters or ())), options=tuple(sorted(options.items())))
    except BusConfigError as exc:
        raise CliError(str(exc).replace("bus.options:", "--bus-kwargs:")) from None


def no_bus(args: argparse.Namespace) -> bool:
    """True if no bus option was given."""
    return all(getattr(args, k) is None for k in ("bus", "interface", "channel", "bitrate", "can_filters",
                                                  "bus_kwargs"))
