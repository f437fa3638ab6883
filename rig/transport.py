"""A CAN link between the rig and a car in another process on this machine, through python-can's own
interfaces: `socketcan` on vcan where the kernel has SocketCAN, else python-can `serial` over a pty pair.

    bus, car_channel = open_pty_bus("serial")     # the rig's end: python-can serial on a fresh /dev/ptmx
    # the car process opens BusConfig("serial", car_channel)   (car_channel = "/dev/pts/N")

A pty is a kernel object private to the two processes that hold it: nothing leaves the machine, and two
runs at the same time each get their own pair, so they cannot cross talk. The rig's end opens the pty
master (`/dev/ptmx`) with python-can (pyserial underneath), unlocks it and names the slave for the car.

Why `serial` (python-can SerialBus, 18 bytes per frame, binary) and not the others, measured here with
bench/bench_transport.py (one-way latency at 1 kHz, CPU per frame, against python-can `virtual` in one
process in the same run): see that script's docstring and the README's loop section. `udp_multicast`
is not used: it needs msgpack, echoes every frame to its sender, and its datagrams leave through the
default route (`ip route get 239.74.163.2` -> dev eth0 here), which this project forbids.

Both ends wait with firmware_proto.busio.Receiver (select() on the descriptor: SerialBus ignores the
timeout of recv).
"""
from __future__ import annotations

import fcntl
import struct

import can

from rig.busconfig import BusConfig

TIOCGPTN = 0x80045430  # <asm-generic/ioctls.h>: the pty's number
TIOCSPTLCK = 0x40045431  # lock / unlock the slave
PTY_INTERFACES = ("serial", "slcan")


def open_pty_bus(interface: str = "serial") -> tuple[can.BusABC, str]:
    """The rig's end of a new pty pair as a python-can bus, and the channel of the car's end."""
    if interface not in PTY_INTERFACES:
        raise ValueError(f"pty transport: interface must be one of {PTY_INTERFACES}, got {interface!r}")
    options = {"sleep_after_open": 0} if interface == "slcan" else {}
    bus = BusConfig(interface=interface, channel="/dev/ptmx", options=tuple(options.items())).open()
    try:
        fd = bus.fileno()
        fcntl.ioctl(fd, TIOCSPTLCK, struct.pack("i", 0))
        number = struct.unpack("i", fcntl.ioctl(fd, TIOCGPTN, struct.pack("i", 0)))[0]
    except BaseException:
        bus.shutdown()
        raise
    return bus, f"/dev/pts/{number}"
