"""Safety invariants of the car firmware over generated frame sequences (hypothesis), each with a deliberately
broken firmware that the same property catches.

Invariants, checked after every received frame and every 1 ms control tick, against an oracle that knows only
the frames on the wire (not the firmware's internals):
  1. A brake demand is never applied more than brake_timeout_s + one tick after the last *new* intact
     BRAKE_CMD (intact CRC, a counter different from the previous intact frame's).
  2. The car never arms without a new intact ARM carrying the car's current session token, and a new intact
     heartbeat within heartbeat_timeout_s.
  3. ESTOP is left only by a new intact CLEAR with the current token (to DISARMED).
  4. A replayed cycle of k recorded BRAKE_CMD (k = 5..19, 17 for 16: a CAN adapter's multi-frame cyclic buffer)
     never keeps the brakes applied longer than the error score's bound, B * D * k / (D - k + 1) + k frames.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import can
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from firmware_proto import e2e
from firmware_proto.codec import CarState, Codec, RigCommand
from firmware_proto.e2e import Status
from firmware_proto.firmware import Firmware, FirmwareConfig

from car_settings import replay_passes_frames

CODEC = Codec()
TICK_S = 0.001
DUTIES = ("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr")
ACTIONS = ("brake", "brake", "brake", "brake_repeat", "brake_stuck", "brake_corrupt", "brake_jump", "drive",
           "beat", "beat", "beat_repeat", "beat_estop", "arm", "arm", "arm_old", "command_replay", "disarm",
           "estop", "clear", "clear_old", "silence", "keepalive", "keepalive", "brake_replay")
SCENARIOS = st.lists(st.tuples(st.sampled_from(ACTIONS), st.integers(0, 1000)), min_size=30, max_size=200)


def _corrupt(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[1] ^= 0x40
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=msg.dlc, data=bytes(data))


@dataclass
class Oracle:
    """What the wire shows: the last new intact frame of each kind, the tokens the car published."""

    last_counter: dict = field(default_factory=dict)
    last_new_s: dict = field(default_factory=dict)

    def saw(self, msg: can.Message, t_s: float) -> tuple[bool, object]:
        """(new and intact, decoded or None) of a frame going to the car."""
        try:
            decoded = CODEC.decode(msg)
        except Exception:  # noqa: BLE001 - not intact
            return False, None
        new = self.last_counter.get(decoded.name) != decoded.counter
        self.last_counter[decoded.name] = decoded.counter
        if new:
            self.last_new_s[decoded.name] = t_s
        return new, decoded


def replay_bound_frames(cycle: int, config: FirmwareConfig) -> int:
    """The most frames a replayed `cycle` (one error per pass) brakes an armed car, from any phase: the first
    error within cycle - 1 frames, then the passes that fill the error score."""
    return int(replay_passes_frames(cycle, config)) + cycle


class Scenario:
    """Plays a list of (action, parameter) against one firmware, checking the invariants at every step."""

    def __init__(self, firmware: Firmware):
        self.fw = firmware
        self.cfg = firmware.config
        self.counters = {name: 0 for name in ("BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT", "RIG_COMMAND")}
        self.last_sent: dict[str, can.Message] = {}
        self.commands: list[can.Message] = []
        self.old_tokens: list[int] = []
        self.oracle = Oracle()
        self.t = firmware.config.boot_time_s  # booted
        self.violations: list[str] = []

    def frame(self, name: str, values: dict, skip: int = 0) -> can.Message:
        self.counters[name] = (self.counters[name] + skip) % 16
        msg = CODEC.encode(name, values, self.counters[name])
        self.counters[name] = e2e.next_counter(self.counters[name])
        return msg

    def send(self, msg: can.Message, command_token: int | None = None) -> None:
        before, token_before = self.fw.state, self.fw.token
        new, decoded = self.oracle.saw(msg, self.t)
        self.fw.receive(msg, self.t)
        if decoded is not None:
            self.last_sent[decoded.name] = msg
            if decoded.name == "RIG_COMMAND":
                self.commands.append(msg)
        after = self.fw.state
        cmd = int(decoded.values["command"]) if decoded is not None and decoded.name == "RIG_COMMAND" else None
        token_ok = cmd is not None and new and int(decoded.values["session_token"]) == token_before
        if after == CarState.ARMED and before != CarState.ARMED:
            beat_s = self.oracle.last_new_s.get("RIG_HEARTBEAT")
            if not (cmd == RigCommand.ARM and token_ok):
                self.violations.append(f"t={self.t:.3f}: armed without a new ARM carrying the current token")
            if beat_s is None or self.t - beat_s > self.fw.heartbeat_timeout_s:
                self.violations.append(f"t={self.t:.3f}: armed without a fresh heartbeat")
        if before == CarState.ESTOP and after != CarState.ESTOP:
            if not (cmd == RigCommand.CLEAR and token_ok and after == CarState.DISARMED):
                self.violations.append(f"t={self.t:.3f}: left ESTOP to {after.name} without a new CLEAR")

    def tick(self):
        self.t = round(self.t + TICK_S, 9)
        demand = self.fw.update(self.t)
        if any(d > 0 for d in demand.brake_duty):
            last = self.oracle.last_new_s.get("BRAKE_CMD")
            if last is None or self.t - last > self.fw.brake_timeout_s + TICK_S + 1e-9:
                self.violations.append(f"t={self.t:.3f}: braking {demand.brake_duty} "
                                       f"{'never' if last is None else f'{self.t - last:.4f} s after'} a new BRAKE_CMD")
        return demand

    def command(self, command: RigCommand, token: int | None = None) -> None:
        token = self.fw.token if token is None else token
        self.send(self.frame("RIG_COMMAND", {"command": int(command), "session_token": token}))

    def run(self, actions) -> list[str]:
        for _ in range(4):  # the streams start healthy
            self.keepalive(0.0)
            self.tick()
        for action, p in actions:
            getattr(self, f"do_{action}")(p)
            self.tick()
            if self.fw.token not in self.old_tokens:
                self.old_tokens.append(self.fw.token)
        return self.violations

    def keepalive(self, duty: float) -> None:
        self.send(self.frame("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0}))
        self.send(self.frame("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0}))
        self.send(self.frame("BRAKE_CMD", dict.fromkeys(DUTIES, duty)))

    def do_brake(self, p):
        self.send(self.frame("BRAKE_CMD", dict.fromkeys(DUTIES, p / 1000)))

    def do_brake_repeat(self, p):
        if "BRAKE_CMD" in self.last_sent:
            self.send(self.last_sent["BRAKE_CMD"])

    def do_brake_stuck(self, p):
        """An adapter's cyclic buffer: the last BRAKE_CMD again every tick for up to 40 ms."""
        for _ in range(p % 40):
            self.do_brake_repeat(p)
            self.tick()

    def do_brake_corrupt(self, p):
        self.send(_corrupt(self.frame("BRAKE_CMD", dict.fromkeys(DUTIES, 1.0))))

    def do_brake_jump(self, p):
        self.send(self.frame("BRAKE_CMD", dict.fromkeys(DUTIES, p / 1000), skip=2 + p % 13))

    def do_brake_replay(self, p):
        """An adapter's multi-frame cyclic buffer: k live BRAKE_CMD at full duty recorded, then replayed in order
        from phase p, DRIVE_CMD and the heartbeat live; past the bound the brakes must be released."""
        k = 5 + p % 15
        k = 17 if k == 16 else k  # 16 (a constant payload) is byte for byte a live sender: the known limit
        recorded = []
        for i in range(k):
            recorded.append(self.frame("BRAKE_CMD", dict.fromkeys(DUTIES, 1.0)))
            self.send(recorded[-1])
            self._live(i)
            self.tick()
        limit = replay_bound_frames(k, self.cfg)
        for i in range(limit + 3 if self.fw.state == CarState.ARMED else k):
            self.send(recorded[(p + i) % k])
            self._live(i)
            if any(self.tick().brake_duty) and i + 1 > limit:
                self.violations.append(f"t={self.t:.3f}: braking after {i + 1} frames of a replayed cycle of {k}, "
                                       f"bound {limit}")
                return

    def _live(self, i: int) -> None:
        if i % 5 == 0:
            self.send(self.frame("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0}))
        if i % 10 == 0:
            self.send(self.frame("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0}))

    def do_drive(self, p):
        self.send(self.frame("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0}))

    def do_beat(self, p):
        self.send(self.frame("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0}))

    def do_beat_repeat(self, p):
        if "RIG_HEARTBEAT" in self.last_sent:
            self.send(self.last_sent["RIG_HEARTBEAT"])

    def do_beat_estop(self, p):
        self.send(self.frame("RIG_HEARTBEAT", {"rig_state": 3, "estop": 1}))

    def do_arm(self, p):
        self.command(RigCommand.ARM)

    def do_arm_old(self, p):
        if self.old_tokens:
            self.command(RigCommand.ARM, self.old_tokens[p % len(self.old_tokens)])

    def do_command_replay(self, p):
        if self.commands:
            self.send(self.commands[p % len(self.commands)])

    def do_disarm(self, p):
        self.command(RigCommand.DISARM)

    def do_estop(self, p):
        self.command(RigCommand.ESTOP)

    def do_clear(self, p):
        self.command(RigCommand.CLEAR)

    def do_clear_old(self, p):
        if self.old_tokens:
            self.command(RigCommand.CLEAR, self.old_tokens[p % len(self.old_tokens)])

    def do_silence(self, p):
        for _ in range(p % 40):
            self.tick()

    def do_keepalive(self, p):
        self.keepalive(p / 1000)


def healthy() -> Firmware:
    fw = Firmware(FirmwareConfig(), CODEC, token_seed=1)
    fw.update(fw.config.boot_time_s)
    return fw


PROPERTY = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@PROPERTY
@given(SCENARIOS)
def test_property_the_firmware_keeps_its_four_safety_invariants(actions):
    assert Scenario(healthy()).run(actions) == []


def test_the_scenarios_reach_the_interesting_states():
    """The generator is not vacuous: scripted from its own actions, the car arms, brakes, fails safe, E-stops."""
    s = Scenario(healthy())
    again = [("keepalive", 0)] * 20 + [("disarm", 0)] + [("keepalive", 0)] * 3 + [("arm", 0)]
    s.run([("keepalive", 0)] * 3 + [("arm", 0)] + [("brake", 800)] * 5 + [("brake_repeat", 0)] * 30
          + again + [("silence", 30)] + again + [("estop", 0), ("clear", 0)])
    s.run([("keepalive", 0)] * 20 + [("disarm", 0)] + [("keepalive", 0)] * 3 + [("arm", 0), ("brake_replay", 0)])
    reasons = [tr.reason for tr in s.fw.transitions]
    assert reasons.count("ARM command") == 4 and "CLEAR command" in reasons
    assert any("invalid BRAKE_CMD" in r for r in reasons) and any("timeout of BRAKE_CMD" in r for r in reasons)
    assert "BRAKE_CMD error score" in reasons[-1]
    assert s.violations == []


# ---- the broken variants: the same properties must catch each ------------------------------------------------


@contextlib.contextmanager
def repeats_accepted():
    """A receiver that treats a repeated counter as in sequence (the original fault: repeats after a timeout)."""
    real = e2e.counter_status

    def broken(reference, counter, max_delta):
        status = real(reference, counter, max_delta)
        return Status.OK if status == Status.REPEATED else status

    e2e.counter_status = broken
    try:
        yield
    finally:
        e2e.counter_status = real


class TokenIgnored(Firmware):
    """Arms on any new ARM, whatever token it carries."""

    def _arm(self, token, new, t_s):
        super()._arm(self.token, new, t_s)


class DisarmLeavesEstop(Firmware):
    """DISARM also leaves ESTOP."""

    def _command(self, command, token, new, t_s):
        if command == RigCommand.DISARM and self.state == CarState.ESTOP:
            self._go(CarState.DISARMED, t_s, "DISARM command")
        else:
            super()._command(command, token, new, t_s)


class NoLeak(Firmware):
    """The error score never grows (the long-horizon budget gone): only the window's budget and the watchdog."""

    def _score(self, new_valid):
        if new_valid:
            super()._score(new_valid)


def _broken(cls) -> Firmware:
    fw = cls(FirmwareConfig(), CODEC, token_seed=1)
    fw.update(fw.config.boot_time_s)
    return fw


class Caught(Exception):
    """A generated scenario on which a broken firmware violated the property."""


def search(make_firmware, violation: str, context=contextlib.nullcontext) -> list:
    """The first generated scenario (no shrinking: the search only has to show one exists) that violates."""
    found = []

    @settings(max_examples=1000, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(SCENARIOS)
    def run(actions):
        if any(violation in v for v in Scenario(make_firmware()).run(actions)):
            found.append(actions)
            raise Caught(actions)

    with context(), pytest.raises(Caught):
        run()
    return found[0]


def test_broken_variant_repeats_accepted_is_caught_by_the_brake_invariant():
    found = search(healthy, "braking", repeats_accepted)
    assert any(action in ("brake_repeat", "brake_stuck") for action, _ in found)


def test_broken_variant_token_ignored_is_caught_by_the_arm_invariant():
    found = search(lambda: _broken(TokenIgnored), "current token")
    assert any(action in ("arm_old", "command_replay") for action, _ in found)


def test_broken_variant_disarm_leaving_estop_is_caught_by_the_estop_invariant():
    found = search(lambda: _broken(DisarmLeavesEstop), "left ESTOP")
    assert any(action == "disarm" for action, _ in found)


def test_broken_variant_no_leak_is_caught_by_the_replay_invariant():
    found = search(lambda: _broken(NoLeak), "replayed cycle")
    assert any(action == "brake_replay" for action, _ in found)


@pytest.mark.parametrize("action", ["brake_repeat", "brake_corrupt", "brake_jump"])
def test_a_stream_of_one_bad_kind_after_arming_never_holds_the_brakes(action):
    s = Scenario(healthy())
    s.run([("keepalive", 900)] * 3 + [("arm", 0), ("keepalive", 900)] + [(action, 900)] * 200)
    assert s.violations == [] and s.fw.state == CarState.FAILSAFE
