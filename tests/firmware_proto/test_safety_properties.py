"""Safety invariants of the car firmware over generated frame sequences (hypothesis), each with a deliberately
broken firmware that the same property catches.

Invariants, checked after every received frame and every 1 ms control tick, against an oracle that knows only
the frames on the wire (not the firmware's internals):
  1. A brake demand is never applied more than brake_timeout_s + one tick after the last *new* intact
     BRAKE_CMD (intact CRC, a counter different from the previous intact frame's).
  2. The car never arms without a new intact ARM carrying the car's current session token, and a new intact
     heartbeat within heartbeat_timeout_s.
  3. ESTOP is left only by a new intact CLEAR with the current token (to DISARMED), with the car at rest.
  4. Freshness: a brake demand is never applied more than brake_timeout_s + one challenge period + one tick after
     the live sender's last BRAKE_CMD, whatever recorded or buffered BRAKE_CMD follow it: replayed cycles of any
     length (1..80, multiples of 16 included) from any phase, at 1 frame per 1..19 ms, a lossy recording (every
     2nd frame), two buffers interleaved, the recording's tail after a pause (its frames echoing the newest
     challenge, delivered after the car superseded it), each under max_delta_counter 1, 2 and 3.

The Python reference runs every generated scenario; the C core (firmware_proto.cfirmware) runs the same
properties on fewer examples and the measured replays, each core with its own broken build.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import can
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from firmware_proto import cfirmware, e2e
from firmware_proto.cfirmware import CFirmware
from firmware_proto.codec import CarState, Codec, RigCommand
from firmware_proto.e2e import Status
from firmware_proto.firmware import Firmware, FirmwareConfig


CODEC = Codec()
TICK_S = 0.001
DUTIES = ("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr")
ACTIONS = ("brake", "brake", "brake", "brake_repeat", "brake_stuck", "brake_corrupt", "brake_jump", "drive",
           "beat", "beat", "beat_repeat", "beat_estop", "arm", "arm", "arm_old", "command_replay", "disarm",
           "estop", "clear", "clear_old", "silence", "keepalive", "keepalive", "at_rest", "moving",
           "brake_replay", "brake_replay_lossy", "brake_replay_interleaved", "brake_replay_tail")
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

    def saw(self, msg: can.Message, t_s: float, fresh_challenges: tuple[int, ...] = ()) -> tuple[bool, object]:
        """(new and intact, decoded or None) of a frame going to the car. A BRAKE_CMD echoing none of
        fresh_challenges (the two newest the car published in IMU_ACCEL) is not intact to the car: its counter
        is not taken, as a frame failing its CRC is not."""
        try:
            decoded = CODEC.decode(msg)
        except Exception:  # noqa: BLE001 - not intact
            return False, None
        if decoded.name == "BRAKE_CMD" and int(decoded.values["challenge"]) not in fresh_challenges:
            return False, decoded
        new = self.last_counter.get(decoded.name) != decoded.counter
        self.last_counter[decoded.name] = decoded.counter
        if new:
            self.last_new_s[decoded.name] = t_s
        return new, decoded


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
        self.live_brake_s: float | None = None  # the live sender's newest BRAKE_CMD (not a recorded one)
        self.wheel_radps = None  # what the car was told its wheels do (None: nothing yet)
        self.fresh_bound_s = firmware.brake_timeout_s + firmware.config.challenge_period_s + TICK_S + 1e-9
        self.published = [firmware.challenge]  # the challenges the car has put in IMU_ACCEL, newest last

    def frame(self, name: str, values: dict, skip: int = 0) -> can.Message:
        """The live sender's next frame `name`; a BRAKE_CMD echoes the car's current challenge."""
        if name == "BRAKE_CMD":
            values = {**values, "challenge": self.fw.challenge}
            self.live_brake_s = self.t
        self.counters[name] = (self.counters[name] + skip) % 16
        msg = CODEC.encode(name, values, self.counters[name])
        self.counters[name] = e2e.next_counter(self.counters[name])
        return msg

    def send(self, msg: can.Message, command_token: int | None = None) -> None:
        before, token_before = self.fw.state, self.fw.token
        new, decoded = self.oracle.saw(msg, self.t, tuple(self.published[-2:]))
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
            elif self.wheel_radps is None or abs(self.wheel_radps) > 1.0:
                self.violations.append(f"t={self.t:.3f}: left ESTOP with the wheels at {self.wheel_radps} rad/s")

    def tick(self):
        self.t = round(self.t + TICK_S, 9)
        demand = self.fw.update(self.t)
        if self.fw.challenge != self.published[-1]:
            self.published.append(self.fw.challenge)
        if any(d > 0 for d in demand.brake_duty):
            last = self.oracle.last_new_s.get("BRAKE_CMD")
            if last is None or self.t - last > self.fw.brake_timeout_s + TICK_S + 1e-9:
                self.violations.append(f"t={self.t:.3f}: braking {demand.brake_duty} "
                                       f"{'never' if last is None else f'{self.t - last:.4f} s after'} a new BRAKE_CMD")
            live = self.live_brake_s
            if live is None or self.t - live > self.fresh_bound_s:
                self.violations.append(f"t={self.t:.3f}: braking {self.t - live:.4f} s after the live sender's last "
                                       f"BRAKE_CMD (stale: recorded frames kept it)")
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

    def _record(self, n: int) -> list[can.Message]:
        """n live BRAKE_CMD at full duty, one a tick, each delivered (DRIVE_CMD and the heartbeat live)."""
        recorded = []
        for i in range(n):
            recorded.append(self.frame("BRAKE_CMD", dict.fromkeys(DUTIES, 1.0)))
            self.send(recorded[-1])
            self._live(i)
            self.tick()
        return recorded

    def _replay(self, frames: list[can.Message], phase: int, every_ticks: int, ticks: int = 60) -> None:
        """`frames` again and again in order from `phase`, one per `every_ticks` ticks, for `ticks` ticks (twice
        the freshness bound) or until the car is no longer armed: the tick check (invariant 4) sees any brake
        held past the live sender's last frame + the bound."""
        for i in range(ticks):
            if i % every_ticks == 0:
                self.send(frames[(phase + i // every_ticks) % len(frames)])
            self._live(i)
            self.tick()
            if self.fw.state != CarState.ARMED:
                return

    def do_brake_replay(self, p):
        """An adapter's multi-frame cyclic buffer or a replayed recording: k (1..80, 16 and its multiples
        included) live BRAKE_CMD recorded, then replayed in order from phase p at 1 frame per 1..19 ms."""
        k = 1 + p % 80
        self._replay(self._record(k), p, 1 + (p // 80) % 19)

    def do_brake_replay_lossy(self, p):
        """A lossy recording: every 2nd of 2k live frames (counter steps of 2: new data under max_delta_counter
        2 or 3), replayed at 1 frame per ms."""
        k = 2 + p % 20
        self._replay(self._record(2 * k)[::2], p, 1)

    def do_brake_replay_interleaved(self, p):
        """Two 8-frame buffers recorded apart, replayed alternately frame by frame."""
        a, b = self._record(8), self._record(8)
        self._replay([f for pair in zip(a, b) for f in pair], p, 1)

    def do_brake_replay_tail(self, p):
        """The recording's last 2..4 frames (those echoing the newest challenges), in order, after a pause of
        0..7 ms: the first jumps the counter back (WRONGSEQUENCE moves the reference), the rest are in sequence
        and may arrive after the car superseded their challenge, still accepted as the previous one."""
        frames = self._record(2 + p % 30)
        for i in range((p // 30) % 8):
            self._live(i)
            self.tick()
        self._replay(frames[-(2 + (p // 240) % 3):], 0, 1, ticks=2 + (p // 240) % 3)
        for i in range(30):  # then silence of BRAKE_CMD: the tick check sees any hold past the bound
            self._live(i)
            self.tick()
            if self.fw.state != CarState.ARMED:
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

    def do_at_rest(self, p):
        """The car's WHEEL_SPEED says it stands (within 1 rad/s), the live frames release everything."""
        self.wheel_radps = (p % 21 - 10) / 10
        self.fw.sensor_values("WHEEL_SPEED", {f"wheel_speed_{w}_radps": self.wheel_radps for w in ("fl", "fr", "rl", "rr")})
        self.keepalive(0.0)

    def do_moving(self, p):
        self.wheel_radps = 1.05 + p / 100
        self.fw.sensor_values("WHEEL_SPEED", {f"wheel_speed_{w}_radps": self.wheel_radps for w in ("fl", "fr", "rl", "rr")})


class CCar(CFirmware):
    """The C core with the two calls of the reference's interface the scenarios make that it names otherwise."""

    def sensor_values(self, name: str, values: dict) -> None:
        self.frame(name, 0.0, values)  # packing WHEEL_SPEED notes its largest speed, as Firmware.sensor_values


NO_CC = cfirmware.shutil.which("cc") is None and cfirmware.shutil.which("gcc") is None
CORES = ["python", pytest.param("c", marks=pytest.mark.skipif(NO_CC, reason="no C compiler"))]


def healthy(max_delta_counter: int = 1, core: str = "python", defines: tuple[str, ...] = ()) -> Firmware:
    config = FirmwareConfig(max_delta_counter=max_delta_counter)
    fw = Firmware(config, CODEC, token_seed=1) if core == "python" else CCar(config, CODEC, token_seed=1,
                                                                               defines=defines)
    fw.update(fw.config.boot_time_s)
    return fw


PROPERTY = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("max_delta_counter", [pytest.param(1, marks=pytest.mark.slow), 2,
                                               pytest.param(3, marks=pytest.mark.slow)])
@PROPERTY
@given(actions=SCENARIOS)
def test_property_the_firmware_keeps_its_four_safety_invariants(max_delta_counter, actions):
    assert Scenario(healthy(max_delta_counter)).run(actions) == []


@pytest.mark.parametrize("max_delta_counter", [pytest.param(1, marks=pytest.mark.slow), 2,
                                               pytest.param(3, marks=pytest.mark.slow)])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(actions=SCENARIOS)
@pytest.mark.skipif(NO_CC, reason="no C compiler")
def test_property_the_c_core_keeps_its_four_safety_invariants(max_delta_counter, actions):
    assert Scenario(healthy(max_delta_counter, "c")).run(actions) == []


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("max_delta_counter", [1, 2, 3])
@pytest.mark.parametrize("action, p", [("brake_replay", k - 1 + 80 * (rate - 1)) for k in (1, 5, 15, 16, 31, 32, 48, 64)
                                       for rate in (1, 2, 7, 19)]
                         + [("brake_replay_lossy", p) for p in range(0, 20, 3)]
                         + [("brake_replay_interleaved", p) for p in range(0, 16, 5)])
def test_every_replay_of_the_measured_problems_fails_safe_within_the_freshness_bound(core, max_delta_counter, action,
                                                                                      p):
    """The cases that kept the 4-bit counter's car braking (a lossy recording under max_delta_counter 2 or 3, two
    alternating 8-frame buffers, a slowed replay, a cycle of 16 or a multiple): armed and braking, each now fails
    safe within watchdog + one challenge period of the live sender's last frame."""
    s = Scenario(healthy(max_delta_counter, core))
    s.run([("keepalive", 900)] * 3 + [("arm", 0), (action, p)])
    assert s.violations == [] and s.fw.state == CarState.FAILSAFE


def tail_replay(fw, pause_ms: int) -> Scenario:
    """The sharpest replay of the freshness bound, built on purpose: armed and braking, the live sender stops one
    tick after the car drew a challenge (its last two frames echo it), then after `pause_ms` its last two frames
    again: the first jumps the counter back (WRONGSEQUENCE, the reference moves), the second is in sequence and,
    from 3 ms after the live sender's last frame, echoes a challenge the car has superseded but still accepts as
    the previous one. It may feed the watchdog only as of that superseding (last live frame + 3 ms): released by
    watchdog + 3 ms + one tick = 24 ms, within the bound of 25 ms. At pause 4 it arrives 6 ms after the last live
    frame: counted from its arrival it would hold the brakes 26 ms (from pause 5 the challenge is retired, the
    frame stale)."""
    s = Scenario(fw)
    s.run([("keepalive", 900)] * 3 + [("arm", 0)])
    echo = []
    frames: list[can.Message] = []
    while len(echo) < 3 or not (echo[-1] == echo[-2] != echo[-3]):
        frames += s._record(1)
        echo.append(int(CODEC.decode(frames[-1]).values[e2e.CHALLENGE_SIGNAL]))
    for i in range(pause_ms):
        s._live(i)
        s.tick()
    s._replay(frames[-2:], 0, 1, ticks=2)
    for i in range(40):
        s._live(i)
        s.tick()
    return s


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("pause_ms", range(0, 8))
def test_the_recordings_tail_after_the_challenge_was_superseded_fails_safe_within_the_bound(core, pause_ms):
    s = tail_replay(healthy(1, core), pause_ms)
    assert s.violations == [] and s.fw.state == CarState.FAILSAFE


@pytest.mark.parametrize("core", CORES)
@pytest.mark.parametrize("pause_ms", [4])
def test_broken_variant_previous_challenge_fresh_on_arrival_is_caught_by_the_freshness_invariant(core, pause_ms):
    """A car that feeds the watchdog with an echo of the previous challenge as of its arrival (the rule before the
    bound was one period: it then held for 2 periods) brakes past watchdog + one period + one tick on the tail
    replay: the bound is sharp, not slack. Python: PreviousFreshOnArrival; C: -DCAR_FW_BROKEN_PREVIOUS_FRESH_NOW."""
    fw = _broken(PreviousFreshOnArrival) if core == "python" else healthy(
        1, "c", defines=("CAR_FW_BROKEN_PREVIOUS_FRESH_NOW",))
    s = tail_replay(fw, pause_ms)
    assert any("stale" in v for v in s.violations), s.violations


def test_the_scenarios_reach_the_interesting_states():
    """The generator is not vacuous: scripted from its own actions, the car arms, brakes, fails safe, E-stops."""
    s = Scenario(healthy())
    again = [("keepalive", 0)] * 20 + [("disarm", 0)] + [("keepalive", 0)] * 3 + [("arm", 0)]
    s.run([("keepalive", 0)] * 3 + [("arm", 0)] + [("brake", 800)] * 5 + [("brake_repeat", 0)] * 30
          + again + [("silence", 30)] + again + [("estop", 0), ("moving", 0), ("clear", 0), ("at_rest", 0)]
          + [("silence", 249)] + [("at_rest", 0), ("clear", 0)])
    s.run([("keepalive", 0)] * 20 + [("disarm", 0)] + [("keepalive", 0)] * 3 + [("arm", 0), ("brake_replay", 0)])
    reasons = [tr.reason for tr in s.fw.transitions]
    assert reasons.count("ARM command") == 4 and "CLEAR command" in reasons
    assert any("invalid BRAKE_CMD" in r for r in reasons) and any("timeout of BRAKE_CMD" in r for r in reasons)
    assert "invalid BRAKE_CMD" in reasons[-1]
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


class FreshnessIgnored(Firmware):
    """Takes any echoed challenge (the counter and CRC alone): what the car was before the challenge."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.rx.freshness.clear()


class PreviousFreshOnArrival(Firmware):
    """Takes an echo of the previous challenge as fresh when it arrives, not when that challenge was superseded."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.challenges.fresh_as_of = lambda echo, t_s: t_s


class ClearsWhileMoving(Firmware):
    """CLEAR leaves E-stop whatever the wheels do."""

    def _unsafe_to_clear(self):
        return ""


def _broken(cls, max_delta_counter: int = 1) -> Firmware:
    fw = cls(FirmwareConfig(max_delta_counter=max_delta_counter), CODEC, token_seed=1)
    fw.update(fw.config.boot_time_s)
    return fw


class Caught(Exception):
    """A generated scenario on which a broken firmware violated the property."""


def search(make_firmware, violation: str, context=contextlib.nullcontext) -> list:
    """The first generated scenario (no shrinking: the search only has to show one exists) that violates;
    derandomized and long (a broken variant shows within a few hundred examples; 5000 leave a margin whatever
    else the session imported, which changes the derandomized draws)."""
    found = []

    @settings(max_examples=5000, deadline=None, database=None, phases=[Phase.generate], derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(SCENARIOS)
    def run(actions):
        if any(violation in v for v in Scenario(make_firmware()).run(actions)):
            found.append(actions)
            raise Caught(actions)

    with context(), pytest.raises(Caught):
        run()
    return found[0]


@pytest.mark.slow
def test_broken_variant_repeats_accepted_is_caught_by_the_brake_invariant():
    """With the longest challenge period (10 ms) repeats accepted as new data outlive the watchdog + one tick (with
    4 ms the challenge retires them first: the freshness check is the second line of defence)."""
    def slow_challenge():
        fw = Firmware(FirmwareConfig(challenge_period_s=0.010), CODEC, token_seed=1)
        fw.update(fw.config.boot_time_s)
        return fw
    found = search(slow_challenge, "braking", repeats_accepted)
    assert any(action in ("brake_repeat", "brake_stuck") for action, _ in found)


def test_broken_variant_token_ignored_is_caught_by_the_arm_invariant():
    found = search(lambda: _broken(TokenIgnored), "current token")
    assert any(action in ("arm_old", "command_replay") for action, _ in found)


def test_broken_variant_disarm_leaving_estop_is_caught_by_the_estop_invariant():
    found = search(lambda: _broken(DisarmLeavesEstop), "left ESTOP")
    assert any(action == "disarm" for action, _ in found)


@pytest.mark.parametrize("max_delta_counter", [1, 2, 3])
def test_broken_variant_freshness_ignored_is_caught_by_the_freshness_invariant(max_delta_counter):
    found = search(lambda: _broken(FreshnessIgnored, max_delta_counter), "stale")
    assert any(action.startswith("brake_replay") for action, _ in found)


def test_broken_variant_freshness_ignored_keeps_braking_on_the_measured_replays():
    """Each measured case, on the car without the challenge: braking past the bound (the test above is not vacuous).
    Two 8-frame buffers replayed alternately are no such case: their counters jump by 8-9 at every frame, so the
    window's budget fails safe even without the challenge (every max_delta_counter 1..3, phases 0, 5, 10)."""
    for max_delta, action, p in [(1, "brake_replay", 15), (2, "brake_replay_lossy", 6), (3, "brake_replay_lossy", 6),
                                 (1, "brake_replay", 4 + 80 * 3)]:
        s = Scenario(_broken(FreshnessIgnored, max_delta))
        s.run([("keepalive", 900)] * 3 + [("arm", 0), (action, p)])
        assert any("stale" in v for v in s.violations), (max_delta, action, p)


def test_broken_variant_clearing_while_moving_is_caught_by_the_estop_invariant():
    found = search(lambda: _broken(ClearsWhileMoving), "wheels")
    assert any(action == "clear" for action, _ in found)


@pytest.mark.parametrize("action", ["brake_repeat", "brake_corrupt", "brake_jump"])
def test_a_stream_of_one_bad_kind_after_arming_never_holds_the_brakes(action):
    s = Scenario(healthy())
    s.run([("keepalive", 900)] * 3 + [("arm", 0), ("keepalive", 900)] + [(action, 900)] * 200)
    assert s.violations == [] and s.fw.state == CarState.FAILSAFE
