"""CAN bus load computed from the DBC: frame lengths with worst-case bit stuffing, times their rates.

A classic CAN data frame with an 11-bit ID and s data bytes takes at most
47 + 8 s + floor((34 + 8 s - 1) / 4) bit times including the 3-bit interframe space (Davis, Burns,
Bril and Lukkien, "Controller Area Network (CAN) schedulability analysis: refuted, revisited and
revised", Real-Time Systems 35, 2007). Cyclic frames count at 1/GenMsgCycleTime, event frames at
1/GenMsgDelayTime (their fastest allowed rate). Run `python -m firmware_proto.busload` for the table.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

from firmware_proto.codec import Codec

STANDARD_ID_OVERHEAD_BITS = 47  # SOF, ID, control, CRC, ACK, EOF and interframe space, unstuffed
STANDARD_ID_STUFFABLE_BITS = 34  # SOF through CRC, excluding data


def frame_bits(length: int, worst_case_stuffing: bool = True) -> int:
    """Bit times of one classic 11-bit-ID data frame of `length` bytes."""
    if not 0 <= length <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, got {length}")
    nominal = STANDARD_ID_OVERHEAD_BITS + 8 * length
    if not worst_case_stuffing:
        return nominal
    return nominal + (STANDARD_ID_STUFFABLE_BITS + 8 * length - 1) // 4


@dataclass(frozen=True)
class FrameLoad:
    """One frame's share of the bus."""

    name: str
    frame_id: int
    length: int
    rate_hz: float
    bits: int
    load: float  # fraction of the bus


@dataclass(frozen=True)
class BusLoad:
    """The bus load of a whole DBC at one bit rate."""

    bitrate_bps: int
    frames: tuple[FrameLoad, ...]

    @property
    def load(self) -> float:
        """Total fraction of the bus's bit times in use."""
        return sum(f.load for f in self.frames)


def bus_load(codec: Codec | None = None, bitrate_bps: int | None = None, rate_scale: float = 1.0,
             worst_case_stuffing: bool = True) -> BusLoad:
    """Bus load of every frame of the DBC at its (scaled) rate; bitrate defaults to the DBC's Baudrate."""
    codec = codec if codec is not None else Codec()
    if bitrate_bps is None:
        buses = codec.db.buses
        if not buses or not buses[0].baudrate:
            raise ValueError("the DBC has no Baudrate attribute; pass bitrate_bps")
        bitrate_bps = int(buses[0].baudrate)
    loads = []
    for spec in codec.specs:
        rate = spec.max_rate_hz * rate_scale
        bits = frame_bits(spec.length, worst_case_stuffing)
        loads.append(FrameLoad(spec.name, spec.frame_id, spec.length, rate, bits, rate * bits / bitrate_bps))
    return BusLoad(bitrate_bps, tuple(loads))


def format_table(load: BusLoad) -> str:
    """A plain-text table of a bus load."""
    lines = [f"{'frame':<14} {'ID':>5} {'DLC':>3} {'rate Hz':>8} {'bits':>5} {'load %':>7}"]
    for f in load.frames:
        lines.append(f"{f.name:<14} 0x{f.frame_id:03X} {f.length:>3} {f.rate_hz:>8.1f} {f.bits:>5} {100 * f.load:>7.2f}")
    lines.append(f"{'total':<14} {'':>5} {'':>3} {'':>8} {'':>5} {100 * load.load:>7.2f}  "
                 f"at {load.bitrate_bps / 1e6:g} Mbit/s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print the bus load table, worst case and without stuffing."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bitrate", type=int, default=None, help="bit/s (default: the DBC's Baudrate)")
    args = parser.parse_args(argv)
    print("worst-case bit stuffing:")
    print(format_table(bus_load(bitrate_bps=args.bitrate)))
    print(f"no stuffing: {100 * bus_load(bitrate_bps=args.bitrate, worst_case_stuffing=False).load:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
