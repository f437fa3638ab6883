"""The rig's side of a bare bus for the real-time watchdog and replay tests: heartbeat, DRIVE_CMD and BRAKE_CMD
at their (scaled) rates, echoing the car's newest challenge, able to freeze or replay BRAKE_CMD
(tests/firmware_proto/test_repeated_frame_watchdog.py on the virtual bus, tests/rig/hil/test_hil_vcan.py on vcan)."""
from __future__ import annotations

import time

import can

from firmware_proto.codec import Codec, RigCommand, Transmitter

CODEC = Codec()
DUTIES = ("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr")


class Sender:
    """The rig's side: heartbeat, DRIVE_CMD and BRAKE_CMD at their (scaled) rates; can freeze BRAKE_CMD."""

    def __init__(self, bus: can.BusABC, rate_scale: float):
        self.bus, self.tx = bus, Transmitter(CODEC)
        self.t0 = time.monotonic()
        self.periods = {n: CODEC.spec(n).period_s / rate_scale for n in ("RIG_HEARTBEAT", "DRIVE_CMD", "BRAKE_CMD")}
        self.due = dict.fromkeys(self.periods, 0.0)
        self.brake = 0.0
        self.frozen: can.Message | None = None  # the BRAKE_CMD repeated as is
        self.cycle: list[can.Message] = []  # or the recorded BRAKE_CMDs replayed in order
        self.replayed = 0
        self.full_duty: list[can.Message] = []  # the latest BRAKE_CMDs sent at full duty (for a cycle)
        self.last_brake: can.Message | None = None
        self.challenge = 0  # the car's newest IMU_ACCEL challenge, echoed by every live BRAKE_CMD
        self.status = None
        self.states: list[tuple[float, int]] = []
        self.last_pump_s: float | None = None
        self.max_gap_s = 0.0  # the longest time between two pumps: how long the machine stalled the sender

    def now(self) -> float:
        return time.monotonic() - self.t0

    def pump(self) -> None:
        self.receive()  # first: a live BRAKE_CMD echoes the newest challenge (a starved thread's is old)
        t = self.now()
        if self.last_pump_s is not None:
            self.max_gap_s = max(self.max_gap_s, t - self.last_pump_s)
        self.last_pump_s = t
        for name, due in self.due.items():
            if t < due:
                continue
            self.due[name] = max(due + self.periods[name], t)
            if name == "BRAKE_CMD":
                if self.cycle:
                    msg = self.cycle[self.replayed % len(self.cycle)]
                    self.replayed += 1
                else:
                    msg = self.frozen or self.tx.message(name, {**dict.fromkeys(DUTIES, self.brake),
                                                                "challenge": self.challenge})
                if self.brake == 1.0 and not self.frozen and not self.cycle:
                    self.full_duty = (self.full_duty + [msg])[-64:]
                self.last_brake = msg
                self.bus.send(msg)
            else:
                values = {"RIG_HEARTBEAT": {"rig_state": 2, "estop": 0},
                          "DRIVE_CMD": {"steer_cmd_rad": 0.0, "throttle": 0.0}}[name]
                self.tx.send(self.bus, name, values)
        self.receive()

    def receive(self) -> None:
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            if msg.arbitration_id == CODEC.spec("IMU_ACCEL").frame_id:
                self.challenge = int(CODEC.decode(msg).values["challenge"])
            if msg.arbitration_id == CODEC.spec("CAR_STATUS").frame_id:
                self.status = CODEC.decode(msg).values
                self.states.append((self.now(), int(self.status["state"])))

    def wait(self, condition, timeout_s: float, what: str) -> float:
        end = self.now() + timeout_s
        while self.now() < end:
            self.pump()
            if condition():
                return self.now()
            time.sleep(0.0002)
        raise AssertionError(f"{what} not within {timeout_s:g} s; last CAR_STATUS {self.status}")

    def command(self, command: RigCommand) -> None:
        token = int(self.status["session_token"]) if self.status else 0
        self.tx.send(self.bus, "RIG_COMMAND", {"command": int(command), "session_token": token})
