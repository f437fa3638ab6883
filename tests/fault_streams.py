"""Generated CAN frame streams with every fault kind the E2E receiver must handle, for differential and property tests.

    msgs, kinds = fault_stream(["good", "crc", "stuck", "timeout", ...], seed=3)

Each operation appends a segment to a stream of IMU_GYRO (1 ms), WHEEL_SPEED (5 ms) and RIG_COMMAND
(event) frames, stamped in increasing time (at least 10 us apart, so a candump log keeps their order):
"""
from __future__ import annotations

import can
import numpy as np

from firmware_proto import e2e
from firmware_proto.codec import Codec

FAULT_KINDS = ("good", "crc", "repeat", "jump", "wrap", "stuck", "timeout", "dlc", "unknown", "extended", "error",
               "remote", "burst", "reorder", "event")
CYCLIC = ("IMU_GYRO", "WHEEL_SPEED")
CODEC = Codec()


class _Stream:
    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.msgs: list[can.Message] = []
        self.counter = {name: int(self.rng.integers(16)) for name in (*CYCLIC, "RIG_COMMAND")}

    def values(self, name: str) -> dict:
        spec = CODEC.spec(name)
        out = {}
        for sig in spec.signals:
            low, high = CODEC.limits(name, sig)
            out[sig] = float(self.rng.uniform(low, high))
        return out

    def frame(self, name: str, counter: int | None = None) -> can.Message:
        c = self.counter[name] if counter is None else counter
        if counter is None:
            self.counter[name] = e2e.next_counter(c)
        return CODEC.encode(name, self.values(name), c % 16)

    def emit(self, msg: can.Message, dt_s: float) -> None:
        self.t += max(dt_s, 1e-5)
        msg.timestamp = round(self.t, 6)
        msg.is_rx = True
        msg.channel = "vcan0"
        self.msgs.append(msg)

    def period(self, name: str) -> float:
        return CODEC.spec(name).period_s

    def good(self, name: str, n: int) -> None:
        for _ in range(n):
            self.emit(self.frame(name), self.period(name) * float(self.rng.uniform(0.8, 1.2)))


def _modified(msg: can.Message, **changes) -> can.Message:
    fields = dict(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, dlc=msg.dlc,
                  data=bytes(msg.data))
    fields.update(changes)
    return can.Message(**fields)


def fault_stream(ops, seed: int = 0) -> list[can.Message]:
    """The frames of a stream built by the operations `ops` (names from FAULT_KINDS)."""
    s = _Stream(seed)
    s.good("IMU_GYRO", 8)
    s.good("WHEEL_SPEED", 4)
    for op in ops:
        name = CYCLIC[int(s.rng.integers(len(CYCLIC)))]
        p = s.period(name)
        if op == "good":
            s.good(name, int(s.rng.integers(3, 25)))
        elif op == "crc":
            msg = s.frame(name)
            data = bytearray(msg.data)
            data[int(s.rng.integers(1, len(data)))] ^= 1 << int(s.rng.integers(8))
            s.emit(_modified(msg, data=bytes(data)), p)
        elif op == "repeat":
            msg = s.frame(name)
            s.emit(msg, p)
            s.emit(_modified(msg), p * 0.1)
        elif op == "jump":
            s.counter[name] = (s.counter[name] + int(s.rng.integers(1, 15))) % 16
            s.good(name, 2)
        elif op == "wrap":
            s.counter[name] = 14
            s.good(name, 4)
        elif op == "stuck":
            msg = s.frame(name)
            for _ in range(int(s.rng.integers(3, 40))):
                s.emit(_modified(msg), p)
        elif op == "timeout":
            s.t += p * float(s.rng.uniform(12, 120))
            if s.rng.random() < 0.5:  # a sender restarted; else it resumes where it stopped (or repeats)
                s.counter[name] = int(s.rng.integers(16))
            s.good(name, int(s.rng.integers(1, 6)))
        elif op == "dlc":
            msg = s.frame(name)
            n = int(s.rng.integers(0, 9))
            s.emit(_modified(msg, dlc=n, data=(bytes(msg.data) + bytes(8))[:n]), p)
        elif op == "unknown":
            s.emit(can.Message(arbitration_id=int(s.rng.choice([0x555, 0x7FF, 0x001])), is_extended_id=False,
                               data=bytes(int(s.rng.integers(0, 9)))), p)
        elif op == "extended":
            s.emit(_modified(s.frame(name, counter=s.counter[name]), is_extended_id=True), p)
        elif op == "error":
            s.emit(can.Message(is_error_frame=True, arbitration_id=0, is_extended_id=True, data=b""), p)
        elif op == "remote":
            spec = CODEC.spec(name)
            s.emit(can.Message(arbitration_id=spec.frame_id, is_extended_id=False, is_remote_frame=True,
                               dlc=spec.length), p)
        elif op == "burst":
            for _ in range(int(s.rng.integers(10, 60))):
                msg = s.frame(name)
                if s.rng.random() < 0.3:
                    data = bytearray(msg.data)
                    data[0] ^= 0xFF
                    msg = _modified(msg, data=bytes(data))
                s.emit(msg, 1e-5)
        elif op == "reorder":
            a, b = s.frame(name), s.frame(name)
            s.emit(b, p)
            s.emit(a, p)
        elif op == "event":
            c = s.counter["RIG_COMMAND"]
            s.counter["RIG_COMMAND"] = int(s.rng.choice([(c + 1) % 16, c, int(s.rng.integers(16))]))
            s.emit(CODEC.encode("RIG_COMMAND", {"command": int(s.rng.integers(5)),
                                                "session_token": int(s.rng.integers(65536))}, c), p)
        else:
            raise ValueError(f"unknown fault kind {op!r}; expected one of {FAULT_KINDS}")
    return s.msgs


def write_log(msgs, path) -> None:
    """A candump .log of the stream."""
    with can.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        for msg in msgs:
            writer.on_message_received(msg)
