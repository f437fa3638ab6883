"""The loop's transmit side: BRAKE_CMD every tick, DRIVE_CMD and RIG_HEARTBEAT at their DBC rates (in
whole ticks), RIG_COMMAND on request no more often than its minimum interval. Frames are written with
their rolling counters into one reused message per frame (firmware_proto.codec.FrameWriter: the signals
are packed again only when their values change; ~2 us a frame against ~8 us for a fresh
Codec.encode) and handed to the bus, which copies or writes them at once (every python-can interface
does: serial and socketcan write the bytes, virtual deep-copies); their frames.log lines are written
after the tick's last command frame (`log_sent`), before the next tick reuses the messages, so logging
never delays a command.
"""
from __future__ import annotations

from typing import NamedTuple

import can

from firmware_proto.codec import Codec
from rig.hil.scheduler import now_ns


SIGNALS = {"BRAKE_CMD": ("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr", "challenge"),
           "DRIVE_CMD": ("steer_cmd_rad", "throttle"), "RIG_COMMAND": ("command", "session_token"),
           "RIG_HEARTBEAT": ("rig_state", "estop")}


class Sent(NamedTuple):
    """What one tick sent: the BRAKE_CMD's send time and the duty it carried (clipped to 0..1)."""

    brake_ns: int
    duty: tuple[float, float, float, float]


class TransmitSide:
    """Frames out (see the module docstring)."""

    def __init__(self, bus: can.BusABC, codec: Codec, rate_hz: float, rate_scale: float, recorder=None):
        self.bus = bus
        self.writers = {spec.name: codec.writer(spec.name) for spec in codec.sent_by("RIG")}
        for name, signals in SIGNALS.items():  # the positional values below follow the DBC's signal order
            if self.writers[name].signals != signals:
                raise ValueError(f"frame {name}: the DBC's signals {self.writers[name].signals} are not the "
                                 f"transmit side's {signals}")
        self._send_frame = bus.send
        self._log = recorder.log_frame if recorder is not None else None
        self.every_drive = self._every(codec, "DRIVE_CMD", rate_hz, rate_scale)
        self.every_heartbeat = self._every(codec, "RIG_HEARTBEAT", rate_hz, rate_scale)
        self.command_interval_ns = round(codec.spec("RIG_COMMAND").min_interval_s / rate_scale * 1e9)
        self.pending_command: int | None = None
        self.last_command_ns = -(1 << 62)
        self.counts: dict[str, int] = {}
        self._unlogged: list[tuple[can.Message, int]] = []

    @staticmethod
    def _every(codec: Codec, name: str, rate_hz: float, rate_scale: float) -> int:
        """A frame's DBC period (scaled) in whole ticks, at least 1."""
        return max(1, round(codec.spec(name).period_s / rate_scale * rate_hz))

    def send(self, name: str, values: tuple) -> int:
        """Write and send one frame (application signals in DBC order); returns the monotonic time it was
        handed to the bus."""
        msg = self.writers[name].write(values)
        self._send_frame(msg)
        t = now_ns()
        self.counts[name] = self.counts.get(name, 0) + 1
        if self._log is not None:
            self._unlogged.append((msg, t))
        return t

    def tick(self, tick: int, wake_ns: int, duty, command: int | None, send_drive: bool,
             steer_rad: float, throttle: float, rig_state: int, estop: bool, session_token: int = 0,
             challenge: int = 0) -> Sent:
        """One tick's frames: brakes first (`duty`: four numbers, fl fr rl rr, clipped to 0..1 here), then drive, a pending command and the heartbeat when due.
        A RIG_COMMAND echoes `session_token`, the car's newest CAR_STATUS token (ARM and CLEAR need it:
        see firmware_proto.firmware); the BRAKE_CMD echoes `challenge`, the newest IMU_ACCEL challenge (0 before
        any: the car takes a BRAKE_CMD only with its current or previous one, firmware_proto.e2e.Challenge)."""
        fl, fr, rl, rr = duty
        d = (0.0 if fl < 0.0 else 1.0 if fl > 1.0 else float(fl), 0.0 if fr < 0.0 else 1.0 if fr > 1.0 else float(fr),
             0.0 if rl < 0.0 else 1.0 if rl > 1.0 else float(rl), 0.0 if rr < 0.0 else 1.0 if rr > 1.0 else float(rr))
        t_brake = self.send("BRAKE_CMD", (*d, challenge))
        if command is not None:
            self.pending_command = int(command)
        if send_drive and tick % self.every_drive == 0:
            self.send("DRIVE_CMD", (steer_rad, throttle))
        if self.pending_command is not None and wake_ns - self.last_command_ns >= self.command_interval_ns:
            self.last_command_ns = self.send("RIG_COMMAND", (self.pending_command, session_token))
            self.pending_command = None
        if tick % self.every_heartbeat == 0:
            self.send("RIG_HEARTBEAT", (int(rig_state), float(estop)))
        return Sent(t_brake, d)

    def log_sent(self) -> None:
        """Write the frames.log lines of the frames sent since the last call."""
        if self._unlogged:
            for msg, t in self._unlogged:
                self._log(msg, t, False)
            self._unlogged.clear()
