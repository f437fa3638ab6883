"""A CAN link between the rig and a car in another process on this machine, through python-can's own
interfaces: `socketcan` on vcan where the kernel has SocketCAN, else python-can `serial` over a pty pair.

    bus, car_channel = open_pty_bus("serial")     # the rig's end: python-can serial on a fresh /dev/ptmx (lean)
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

`lean_serial(bus)` takes pyserial's per-call overhead out of a SerialBus's reads and writes: pyserial's
`write` follows every os.write with a select() for writability and `read` puts a select() and a Timeout
object before every os.read, and SerialBus reads a frame in six reads. Measured here with a reader in
another process (load 2.7): SerialBus.send 22 us at the median, pyserial's write 18 us, os.write of the
same 18 bytes 7 us. The lean calls try os.write / os.read once on the non-blocking descriptor and hand
anything short (a full pty, bytes not there yet, an error, a closed port) to pyserial's own call for the
rest, so the bytes on the wire, the blocking and the errors stay pyserial's; no bytes are buffered on
the side (a select() on the descriptor still sees every unread byte).
"""
from __future__ import annotations

import fcntl
import os
import struct

import can

from rig.hil.busconfig import BusConfig

TIOCGPTN = 0x80045430  # <asm-generic/ioctls.h>: the pty's number
TIOCSPTLCK = 0x40045431  # lock / unlock the slave
PTY_INTERFACES = ("serial", "slcan")


# A car that stops reading fills the pty (about 0.2 s of the loop's frames) and pyserial's write, with no
# timeout, then blocks the loop for good: no car-lost check, no E-stop, no closed record. With one, the send
# raises python-can's CanTimeoutError and the loop ends the run as a bus error (its record closed).
# 0.25 s: the loop's car_lost_s at full rate; a write blocked that long is a car that is not there.
WRITE_TIMEOUT_S = 0.25


def open_pty_bus(interface: str = "serial", write_timeout_s: float = WRITE_TIMEOUT_S) -> tuple[can.BusABC, str]:
    """The rig's end of a new pty pair as a python-can bus, and the channel of the car's end (a send that
    cannot be written within write_timeout_s raises can.CanTimeoutError)."""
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
    ser = getattr(bus, "_ser", None)
    if ser is not None:
        ser.write_timeout = write_timeout_s
    lean_serial(bus)
    return bus, f"/dev/pts/{number}"


def lean_serial(bus: can.BusABC) -> bool:
    """Give a python-can SerialBus on a POSIX descriptor the lean reads and writes (see the module
    docstring); False (nothing changed) for any other bus."""
    ser = getattr(bus, "_ser", None)
    if ser is None or not isinstance(getattr(ser, "fd", None), int) or getattr(bus, "_lean", False):
        return False
    write, read = ser.write, ser.read

    def lean_write(data) -> int:
        fd = ser.fd
        if fd is None:
            return write(data)  # pyserial's PortNotOpenError
        try:
            n = os.write(fd, data)
        except OSError:  # EAGAIN (full), EBADF, EIO...: pyserial waits or names the error
            return write(data)
        return n if n == len(data) else n + write(data[n:])

    def lean_read(size: int = 1) -> bytes:
        fd = ser.fd
        if fd is None:
            return read(size)
        try:
            got = os.read(fd, size)
        except OSError:  # EAGAIN (nothing yet), EIO...: pyserial waits its timeout or names the error
            return read(size)
        if len(got) == size:
            return got
        return got + read(size - len(got)) if got else read(size)

    ser.write, ser.read = lean_write, lean_read
    bus._lean = True
    return True
