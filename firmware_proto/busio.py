"""Waiting for frames on any python-can bus with the timeout kept.

python-can's `serial` and `slcan` interfaces ignore the timeout of `recv` (they block for their serial
port's own timeout: 0.1 s and 1 ms), which would make a fixed-rate loop wake up to 100 ms late. On a bus
with a file descriptor (socketcan, serial, slcan) `Receiver.recv` select()s on it and calls `recv(0)`
only once bytes have arrived; other buses (`virtual`) get their own `recv(timeout)`. Used by the
emulated car and the rig's loop alike.
"""
from __future__ import annotations

import select

import can


def bus_fd(bus: can.BusABC) -> int | None:
    """The bus's file descriptor if select() can wait on it, else None."""
    try:
        fd = bus.fileno()
    except (NotImplementedError, can.CanOperationError, AttributeError, OSError, ValueError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


class Receiver:
    """`recv(timeout_s)` that returns within its timeout on every python-can bus (None: nothing yet)."""

    __slots__ = ("bus", "fd", "_recv", "_fds")

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.fd = bus_fd(bus)
        self._recv = bus.recv
        self._fds = (self.fd,)

    def recv(self, timeout_s: float) -> can.Message | None:
        if self.fd is None:
            return self._recv(timeout_s)
        if select.select(self._fds, (), (), timeout_s if timeout_s > 0 else 0.0)[0]:
            return self._recv(0.0)
        return None
