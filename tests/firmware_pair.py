"""The Python firmware reference and the C core side by side, fed the same frames and clock, compared after each step.

    pair = Pair(FirmwareConfig(...), seed=3)       # both draw the same session tokens
    for op in ops: pair.apply(op)                  # raises Mismatch (with the recent history) on any difference

Time is counted in units of 2^-20 s (~0.95 us): the C core takes the integer, the reference its value in
seconds, which is exact in binary floating point, so both compare the same times against the same timeouts.
An op is a tuple (see OPS): frames of the rig (good cycles, commands with the current, a stale or a random
session token, and every fault kind: CRC, DLC, range, repeated counter, counter jump, unknown ID,
extended/remote/error frames, a frame the car itself sends), clock steps (including to exactly a
watchdog's boundary), replayed cycles of recorded BRAKE_CMD, updates and the car's frames from raw sensor
readings. After every op the states, tokens, arm-refusal reasons, latched causes, BRAKE_CMD's error score,
supervision states and validity of each command frame agree;
after an update the brake, steer and throttle demands agree; every frame the car sends agrees byte for byte.
"""
from __future__ import annotations

import random
from collections import deque
from dataclasses import replace

import can

from firmware_proto import e2e
from firmware_proto.cfirmware import CLEAR_REFUSED, CFirmware, Sensors_t, to_c_frame
from firmware_proto.codec import Codec, RigCommand, Transmitter
from firmware_proto.firmware import Firmware, FirmwareConfig

UNIT_S = 2.0 ** -20
MS = 1 / (1000 * UNIT_S)  # units per millisecond (1048.576)
CODEC = Codec()
CYCLIC = ("BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT")
TX = ("IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED", "STEER_MEAS", "CAR_STATUS", "CAR_DIAG", "FW_IDENT")
FAULTS = ("crc", "dlc", "range", "repeat", "jump", "unknown", "extended", "remote", "error", "car_frame")
OUT_OF_RANGE = {"BRAKE_CMD": ("brake_duty_rl", 1001, 1023), "DRIVE_CMD": ("steer_cmd_rad", 15001, 32767),
                "RIG_HEARTBEAT": ("rig_state", 4, 7), "RIG_COMMAND": ("command", 5, 15)}
ARM_REASONS = ("", "repeated RIG_COMMAND", "session token", "state is", "heartbeat requests E-stop", "no valid",
               "locked out", "clock")


class Mismatch(AssertionError):
    """The reference and the C core disagree."""


def arm_reason_code(reason: str) -> int:
    """The C core's enum car_fw_arm_refused of a reference Firmware.arm_refused text."""
    return 0 if not reason else next(i for i, p in enumerate(ARM_REASONS) if i and reason.startswith(p))


def clear_reason_code(reason: str) -> int:
    """The C core's enum car_fw_clear_refused of a reference Firmware.clear_refused text."""
    return 0 if not reason else next(i for i, p in enumerate(CLEAR_REFUSED) if i and reason.startswith(p))


def units_of(seconds: float) -> int:
    return int(round(seconds / UNIT_S))


class Pair:
    """One reference Firmware and one CFirmware, and the rig that talks to both."""

    def __init__(self, config: FirmwareConfig = FirmwareConfig(), seed: int = 0, defines=(), rng_seed: int = 0,
                 compare_score: bool = True):
        """`compare_score=False` leaves out BRAKE_CMD's error score (a test that the behaviour alone shows it)."""
        self.config = config
        self.compare_score = compare_score
        self.py = Firmware(config, CODEC, start_s=0.0, token_seed=seed)
        self.c = CFirmware(config, CODEC, 0.0, token_seed=seed, time_unit_s=UNIT_S, defines=defines)
        self.rng = random.Random(rng_seed)
        self.t = 0
        self.counter = {name: self.rng.randrange(16) for name in (*CYCLIC, "RIG_COMMAND")}
        self.last = {}  # the latest good frame of each rig frame (for repeats)
        self.last_good_t = {}
        self.car_tx = Transmitter(CODEC)  # the reference car's transmit counters
        self.old_tokens: deque[int] = deque([self.py.token], maxlen=4)
        self.history: deque[str] = deque(maxlen=25)
        self.seen: set[str] = set()  # what happened, for coverage checks

    # ---- comparison ----------------------------------------------------------------------------------------
    def fail(self, what: str) -> None:
        raise Mismatch(f"{what}\n  after: " + "\n  ".join(self.history))

    def check(self) -> None:
        py, c, ts = self.py, self.c, self.t * UNIT_S
        if int(py.state) != int(c.state):
            self.fail(f"state: reference {py.state.name}, C {c.state.name}")
        if py.token != c.token:
            self.fail(f"token: reference {py.token}, C {c.token}")
        if arm_reason_code(py.arm_refused) != c.arm_refused_code:
            self.fail(f"arm refused: reference {py.arm_refused!r}, C {c.arm_refused!r}")
        if py.latched != c.latched:
            self.fail(f"latched: reference {sorted(py.latched)}, C {sorted(c.latched)}")
        if (py.challenge, clear_reason_code(py.clear_refused), py.clock_ok) != \
                (c.challenge, c.clear_refused_code, c.clock_ok):
            want = (py.challenge, py.clear_refused, py.clock_ok)
            self.fail(f"challenge, CLEAR refused, clock ok: reference {want}, C {c.challenge, c.clear_refused, c.clock_ok}")
        if self.compare_score and py.brake_score != c.brake_score:
            self.fail(f"BRAKE_CMD error score: reference {py.brake_score}, C {c.brake_score}")
        for name in CYCLIC:
            got = (c.rx.state(name), c.rx.valid(name, ts), c.rx.timed_out(name, ts))
            want = (py.rx.state(name), py.rx.valid(name, ts), py.rx.timed_out(name, ts))
            if got != want:
                self.fail(f"{name} (state, valid, timed out): reference {want}, C {got}")
        if self.old_tokens[-1] != py.token:
            self.old_tokens.append(py.token)
        self.seen.add(f"state {py.state.name}")
        if py.brake_score > py.config.error_leak_budget * py.config.error_leak_frames:
            self.seen.add("score above the limit")
        if py.arm_refused:
            self.seen.add(f"arm refused {arm_reason_code(py.arm_refused)}")
        if py.clear_refused:
            self.seen.add(f"clear refused {py.clear_refused.split()[0]}")
        for cause in py.latched:
            self.seen.add(f"latched {cause}")

    # ---- the rig's frames -------------------------------------------------------------------------------
    def values(self, name: str) -> dict:
        r = self.rng
        if name == "BRAKE_CMD":
            duty = {f"brake_duty_{w}": r.choice((0, 1000, r.randrange(1001))) / 1000 for w in ("fl", "fr", "rl", "rr")}
            return {**duty, "challenge": self.py.challenge}  # the rig echoes the car's newest challenge
        if name == "DRIVE_CMD":
            return {"steer_cmd_rad": r.randrange(-15000, 15001) / 1e4, "throttle": r.randrange(-1000, 1001) / 1e3}
        if name == "RIG_HEARTBEAT":
            return {"rig_state": r.randrange(4), "estop": 0}
        raise KeyError(name)

    def good(self, name: str, values: dict | None = None, step: int = 1) -> can.Message:
        counter = (self.counter[name] + step - 1) % 16
        msg = CODEC.encode(name, values if values is not None else self.values(name), counter)
        self.counter[name] = e2e.next_counter(counter)
        self.last[name] = msg
        return msg

    def feed(self, msg: can.Message, label: str) -> None:
        ts = self.t * UNIT_S
        self.history.append(f"t={self.t} ({ts * 1e3:.3f} ms) {label}: {bytes(msg.data).hex()}")
        want = self.py.receive(msg, ts)
        got = self.c.receive_frame(to_c_frame(msg), self.t)
        if want.fault != got:
            self.fail(f"receive {label}: reference fault {want.fault}, C {got}")
        self.seen.add(f"fault {want.fault.value if want.fault else 'none'}")
        if want.fault is None and want.name in CYCLIC:
            self.last_good_t[want.name] = self.t
        self.check()

    def advance(self, dt: int) -> None:
        self.t += max(0, int(dt))

    def update(self) -> None:
        ts = self.t * UNIT_S
        self.history.append(f"t={self.t} update")
        want = self.py.update(ts)
        got = self.c.update_raw(self.t)
        want_raw = ([round(v * 1000) for v in want.brake_duty], round(want.steer_rad * 1e4), round(want.throttle * 1e3),
                    want.servo_pulse_us, want.esc_pulse_us)
        got_raw = (list(got.brake_duty), got.steer_raw, got.throttle_raw, got.servo_pulse_us, got.esc_pulse_us)
        if want_raw != got_raw:
            self.fail(f"demand (brake per mille, steer 1e-4 rad, throttle 1e-3, servo and ESC pulses in us): "
                      f"reference {want_raw}, C {got_raw}")
        if any(want.brake_duty):
            self.seen.add("braking")
        self.check()

    def send(self, name: str, raw: dict) -> None:
        """The car's next frame `name` from raw sensor readings, from both; byte for byte."""
        ts = self.t * UNIT_S
        s = Sensors_t(battery=raw["battery"], steer=raw["steer"])
        s.accel[:], s.gyro[:], s.wheel_speed[:] = raw["accel"], raw["gyro"], raw["wheel_speed"]
        battery_scale = CODEC.db.get_message_by_name("CAR_STATUS").get_signal_by_name("battery_V").scale
        if name == "CAR_STATUS":
            values = self.py.status_values(ts, raw["battery"] * battery_scale)
        elif name == "CAR_DIAG":
            values = self.py.diag_values()
        elif name == "FW_IDENT":
            values = self.py.ident_values()
        else:
            signals = CODEC.db.get_message_by_name(name).signals
            source = {"IMU_ACCEL": raw["accel"], "IMU_GYRO": raw["gyro"], "WHEEL_SPEED": raw["wheel_speed"],
                      "STEER_MEAS": [raw["steer"]]}[name]
            app = [sig for sig in signals if sig.name not in ("crc", "counter")]
            values = self.py.sensor_values(name, {sig.name: v * sig.scale + sig.offset for sig, v in zip(app, source)})
        want = self.car_tx.message(name, values)
        got = self.c.frame_raw(name, self.t, s)
        self.history.append(f"t={self.t} send {name}: {bytes(want.data).hex()}")
        if (want.arbitration_id, bytes(want.data)) != (got.arbitration_id, bytes(got.data)):
            self.fail(f"sent {name}: reference {bytes(want.data).hex()}, C {bytes(got.data).hex()}")
        self.seen.add(f"sent {name}")
        self.check()

    # ---- ops ----------------------------------------------------------------------------------------
    def apply(self, op: tuple) -> None:
        kind, *args = op
        getattr(self, f"op_{kind}")(*args)

    def op_cycle(self, n: int, dt: int, mask: int) -> None:
        """n rounds of good frames (mask: which of BRAKE, DRIVE, HEARTBEAT), dt apart, each followed by an update."""
        for _ in range(n):
            self.advance(dt)
            for i, name in enumerate(CYCLIC):
                if mask & (1 << i):
                    self.feed(self.good(name), f"good {name}")
            self.update()

    def op_stopped(self, n: int) -> None:
        """The car at rest (a WHEEL_SPEED of zeros sent), then n rounds of released BRAKE_CMD and zero throttle,
        1 ms apart: what CLEAR needs to leave E-stop."""
        self.send("WHEEL_SPEED", {"accel": [0] * 3, "gyro": [0] * 3, "wheel_speed": [0] * 4, "steer": 0, "battery": 400})
        for _ in range(n):
            self.advance(1049)
            brake = {f"brake_duty_{w}": 0.0 for w in ("fl", "fr", "rl", "rr")}
            self.feed(self.good("BRAKE_CMD", {**brake, "challenge": self.py.challenge}), "released BRAKE_CMD")
            self.feed(self.good("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0}), "zero-throttle DRIVE_CMD")
            self.feed(self.good("RIG_HEARTBEAT"), "good RIG_HEARTBEAT")
            self.update()
        self.seen.add("stopped")

    def op_ahead(self, n: int, ahead: int, mask: int) -> None:
        """n rounds of good frames stamped `ahead` units after the update that follows them (a receive clock
        running ahead of the tick clock, as in the emulated car), one ms apart."""
        for _ in range(n):
            self.advance(1049)
            self.t += ahead
            for i, name in enumerate(CYCLIC):
                if mask & (1 << i):
                    self.feed(self.good(name), f"good {name} stamped {ahead} ahead")
            self.t -= ahead
            self.update()

    def op_command(self, command: int, token_kind: str, repeat: bool) -> None:
        if repeat and "RIG_COMMAND" in self.last:
            self.feed(self.last["RIG_COMMAND"], "repeated RIG_COMMAND")
            return
        token = {"current": self.py.token, "stale": self.old_tokens[0],
                 "random": self.rng.randrange(65536)}[token_kind]
        msg = self.good("RIG_COMMAND", {"command": command, "session_token": token})
        self.feed(msg, f"{RigCommand(command).name} with {token_kind} token {token}")

    def op_replay(self, k: int, n: int, dt: int) -> None:
        """k good BRAKE_CMD recorded, then replayed in order (an adapter's cyclic buffer) for n rounds, dt apart,
        DRIVE_CMD and the heartbeat live, each round followed by an update: one error per pass, within the
        window's budget for k >= 5; the error score fills."""
        recorded = []
        for _ in range(k):
            self.advance(dt)
            recorded.append(self.good("BRAKE_CMD"))
            self.feed(recorded[-1], "good BRAKE_CMD (recorded)")
            self.op_cycle(1, 0, 6)
        for i in range(n):
            self.advance(dt)
            self.feed(recorded[i % k], f"replayed BRAKE_CMD {i % k} of {k}")
            self.op_cycle(1, 0, 6)
        self.seen.add("replay")

    def op_estop_beat(self) -> None:
        self.feed(self.good("RIG_HEARTBEAT", {"rig_state": 3, "estop": 1}), "heartbeat estop=1")

    def op_fault(self, name: str, fault: str, k: int) -> None:
        """One bad frame of rig frame `name` (k picks the corrupted byte, jump size or the like)."""
        spec = CODEC.spec(name)
        if fault == "repeat":
            msg = self.last.get(name) or self.good(name, self.command_values() if name == "RIG_COMMAND" else None)
        elif fault == "jump":
            msg = self.good(name, self.command_values() if name == "RIG_COMMAND" else None, step=2 + k % 14)
        elif fault == "range":
            sig, low, high = OUT_OF_RANGE[name]
            raw = {s.name: 0 for s in CODEC.db.get_message_by_name(name).signals}
            raw.update({sig: low + k % (high - low + 1), "counter": self.counter[name]})
            self.counter[name] = e2e.next_counter(self.counter[name])
            data = CODEC.db.get_message_by_name(name).encode(raw, scaling=False, strict=False)
            msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=e2e.apply_crc(data, spec.data_id))
        elif fault == "car_frame":
            car = CODEC.spec(TX[k % len(TX)])
            msg = CODEC.encode(car.name, dict.fromkeys(car.signals, 0.0), k % 16)
        else:
            base = self.good(name, self.command_values() if name == "RIG_COMMAND" else None)
            data = bytearray(base.data)
            if fault == "crc":
                data[k % len(data)] ^= 1 << (k % 8)
                msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=bytes(data))
            elif fault == "dlc":
                data = (data + bytes(8))[:(spec.length + 1 + k % 7) % 9]
                msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=bytes(data))
            elif fault == "unknown":
                msg = can.Message(arbitration_id=0x7F0 + k % 16, is_extended_id=False, data=bytes(data))
            else:
                msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=fault == "extended",
                                  is_remote_frame=fault == "remote", is_error_frame=fault == "error",
                                  data=b"" if fault == "remote" else bytes(data), dlc=len(data))
        self.feed(msg, f"{fault} {name}")

    def command_values(self) -> dict:
        return {"command": self.rng.randrange(5), "session_token": self.py.token}

    def op_burst(self, fault: str, n: int, dt: int) -> None:
        """n rounds of one bad BRAKE_CMD then good frames of all three, dt apart: spends the error budget."""
        for i in range(n):
            self.advance(dt)
            self.op_fault("BRAKE_CMD", fault, i)
            self.op_cycle(1, 0, 7)

    def op_wait(self, dt: int) -> None:
        self.advance(dt)
        self.update()

    def op_wait_to(self, name: str, delta: int) -> None:
        """To exactly delta units from the watchdog boundary of `name` (its last good frame + timeout), update."""
        timeout = {"BRAKE_CMD": self.c.c_config.brake_timeout, "DRIVE_CMD": self.c.c_config.drive_timeout,
                   "RIG_HEARTBEAT": self.c.c_config.heartbeat_timeout}[name]
        if name in self.last_good_t:
            self.advance(self.last_good_t[name] + timeout + delta - self.t)
        self.update()

    def op_update(self) -> None:
        self.update()

    def op_send(self, name: str, seed: int) -> None:
        r = random.Random(seed)
        raw = {"accel": [r.randrange(-9000, 9000) for _ in range(3)], "gyro": [r.randrange(-9000, 9000) for _ in range(3)],
               "wheel_speed": [r.randrange(-4500, 4500) for _ in range(4)], "steer": r.randrange(-16000, 16000),
               "battery": r.choice((r.randrange(-5, 1100), self.c.c_config.low_battery_raw - 1,
                                    self.c.c_config.low_battery_raw))}
        self.send(name, raw)


def random_op(r: random.Random) -> tuple:
    """One op, weighted so that a stream arms the car and then breaks it in every way."""
    kind = r.choices(("cycle", "command", "fault", "burst", "wait", "wait_to", "send", "estop_beat", "update",
                      "ahead", "replay", "stopped"), weights=(30, 14, 20, 6, 4, 5, 10, 2, 3, 4, 2, 3))[0]
    if kind == "stopped":
        return ("stopped", r.randint(1, 300))
    if kind == "replay":
        return ("replay", r.randint(2, 24), r.choice((r.randint(1, 60), r.randint(60, 400))),
                r.choice((1049, 1049, 1000, r.randint(500, 2000))))
    if kind == "ahead":
        return ("ahead", r.randint(1, 30), r.randint(1, 2000), r.choice((7, 7, r.randrange(8))))
    if kind == "burst":
        return ("burst", r.choice(("crc", "repeat", "jump", "dlc", "range")), r.randint(3, 12), r.randint(500, 2000))
    if kind == "cycle":
        return ("cycle", r.randint(1, 25), r.choice((1049, 1049, 1000, 1100, 5243, r.randint(1, 30000))),
                r.choice((7, 7, 7, 7, 1, 3, 5, 6, r.randrange(8))))
    if kind == "command":
        return ("command", r.choices(range(5), weights=(1, 6, 2, 2, 4))[0],
                r.choices(("current", "stale", "random"), weights=(8, 1, 1))[0], r.random() < 0.1)
    if kind == "fault":
        return ("fault", r.choice((*CYCLIC, "BRAKE_CMD", "BRAKE_CMD", "RIG_COMMAND")), r.choice(FAULTS), r.randrange(64))
    if kind == "wait":
        return ("wait", r.choice((r.randint(0, 30000), r.randint(0, 600000))))
    if kind == "wait_to":
        return ("wait_to", r.choice(CYCLIC), r.choice((-1, 0, 1, r.randint(-3000, 3000))))
    if kind == "send":
        return ("send", r.choice(TX), r.randrange(1 << 30))
    return (kind,)


def random_config(r: random.Random) -> FirmwareConfig:
    """A FirmwareConfig inside its bounds whose times are whole units (exact in both)."""
    window = r.randint(4, 100)
    return FirmwareConfig(brake_timeout_s=r.randint(3146, 104857) * UNIT_S,
                          drive_timeout_s=r.randint(10486, 209715) * UNIT_S,
                          heartbeat_timeout_s=r.randint(20972, 524288) * UNIT_S,
                          boot_time_s=r.randint(0, 60000) * UNIT_S, low_battery_V=r.uniform(6.0, 8.4),
                          max_delta_counter=r.randint(1, 3), error_window=window,
                          error_budget=r.randint(0, (window - 1) // 2), error_leak_frames=r.randint(17, 96),
                          error_leak_budget=r.randint(2, 16), challenge_period_s=r.randint(2098, 10485) * UNIT_S,
                          arm_lockout_s=r.randint(52429, 262144) * UNIT_S, tick_s=1049 * UNIT_S,
                          version=(r.randint(0, 15), r.randint(0, 63), r.randint(0, 63)),
                          source_hash=(window * 2654435761) & 0xFFFFFFFF)  # no extra draw for the hash


def exact(config: FirmwareConfig) -> FirmwareConfig:
    """The config with its times rounded to whole units."""
    return replace(config, **{k: units_of(getattr(config, k)) * UNIT_S for k in
                              ("brake_timeout_s", "drive_timeout_s", "heartbeat_timeout_s", "boot_time_s",
                               "challenge_period_s", "arm_lockout_s", "tick_s")})


def run_stream(seed: int, ops: int, defines=(), config: FirmwareConfig | None = None) -> Pair:
    """A seeded random stream of ops through a Pair; returns it (raises Mismatch on a difference)."""
    r = random.Random(seed)
    pair = Pair(config if config is not None else (exact(FirmwareConfig()) if seed % 3 == 0 else random_config(r)),
                seed=seed, defines=defines, rng_seed=seed)
    for _ in range(ops):
        pair.apply(random_op(r))
    return pair
