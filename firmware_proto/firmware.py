"""The car firmware's behaviour: state machine, arming, watchdogs, error budget, session token (pure logic).

Driven by a clock value passed in (seconds, monotonic), never the wall clock:

    fw = Firmware(FirmwareConfig(), start_s=0.0)
    fw.receive(msg, t_s)            # every received frame; only new valid data is acted on
    demand = fw.update(t_s)         # once per control tick: what the actuators must do now
    fw.status_values(t_s, battery_V), fw.diag_values(), fw.ident_values()   # CAR_STATUS, CAR_DIAG, FW_IDENT

Frames go through rx_check.RxChecker (the E2E machine of firmware_proto.e2e): a frame is new valid
data only when intact, its counter new (never a repeat) and its supervision VALID. The watchdogs
are fed by new valid data only.

States (CAR_STATUS.state): BOOT -> DISARMED after boot_time_s. DISARMED -> ARMED on a new valid
ARM carrying the current session token while the rig heartbeat, BRAKE_CMD and DRIVE_CMD are all
valid and no E-stop is requested (otherwise the ARM is refused, fault_arm_refused set and the token
changed). ARMED -> FAILSAFE when BRAKE_CMD has had no new valid frame for brake_timeout_s (the
watchdog), DRIVE_CMD for drive_timeout_s, the heartbeat for heartbeat_timeout_s, when more than
error_budget of the last error_window BRAKE_CMD frames were invalid, or when BRAKE_CMD's error score
is above error_leak_budget x error_leak_frames (both fault_brake_cmd_invalid); the causes stay latched
until the state is left. FAILSAFE -> DISARMED on DISARM or CLEAR. Any state ->
ESTOP on an ESTOP command or a heartbeat with estop = 1 (any intact frame, a repeat included:
stopping is the safe side); ESTOP -> DISARMED only on CLEAR (new, current token) while no heartbeat
requests E-stop. Outside ARMED every brake is released, throttle is zero and the steering is centred.

The error score is a long-horizon budget for BRAKE_CMD (a leaky bucket, integers only, the same in the
C core): every BRAKE_CMD that is not new valid data (ERROR for length, CRC or range, REPEATED,
WRONGSEQUENCE, or not VALID) adds D = error_leak_frames (64), every new valid one drains 1 (not below
0); it saturates at (B + 1) x D and restarts at 0 on arming. It closes what the window cannot see on a
live link: 1 corrupted BRAKE_CMD in 10 stays within the window's budget for ever and fails safe at frame 50.
The price: a link that drops more than 1 BRAKE_CMD in
D + 2 = 66 (each drop costs an error and the next frame's data), or corrupts more than 1 in
2 x D + 2 = 130 (a CRC error and the next frame's counter jump), fails safe too; 1 lost in 100 never
does (1 in 50: after 1.5 s).

Freshness: the car draws a challenge every challenge_period_s (4 ms; e2e.Challenge, from the token's random
source) and sends it in IMU_ACCEL; a BRAKE_CMD is intact only if it echoes the current challenge or the one
before it; one echoing only the previous challenge feeds the watchdog as of the moment that challenge was
superseded (e2e.Challenge.fresh_as_of). A recorded or buffered BRAKE_CMD echoes a challenge drawn before the live
sender stopped, superseded at most one period after it, retired one period later and not redrawn for 64
periods: whatever its order, rate or loss pattern, and whatever max_delta_counter, a replay is ERROR from then
on, and the brakes are released within watchdog + one period + one tick (25 ms) of the live sender's last frame
(docs/safety.md, Freshness). It replaces the error score against replayed cycles (a
cycle of 16 recorded frames was byte for byte a live sender).

The session token (CAR_STATUS.session_token, 1..65535) changes on every state change and every
refused ARM or CLEAR, so a rig session learns it from CAR_STATUS and an old ARM replayed later
(by an adapter's cyclic buffer, a stale process, a log replay) never arms the car; a new rig
session needs no counter resync with the car. After a wrong token, ARM and CLEAR are ignored for
arm_lockout_s (250 ms): blind guessing takes 65,535 x 0.25 s = 4.6 h on average. CLEAR leaves ESTOP only
with every wheel at most 1 rad/s (the latest WHEEL_SPEED sent), no brake or throttle demanded and no
E-stop bit in the heartbeat. `step` (the board's tick) checks that the clock keeps pace with the ticks.
"""
from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import can

from firmware_proto import e2e
from firmware_proto.codec import CarState, Codec, RigCommand, round_half_away
from firmware_proto.e2e import SMState, SupervisionConfig
from firmware_proto.rx_check import RxChecker, RxResult
from rollover.settings import require

COMMAND_FRAMES = ("BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT")
DIAG_MAX = 4095  # the 12-bit counters of CAR_DIAG saturate here
TOKEN_MAX = 0xFFFF
# The firmware version (major.minor.patch), set in one place: firmware_proto/c/VERSION, which the board build
# (board/stm32f4/Makefile: fw_ident.h) and the C core's host settings (cfirmware.c_config) read too.
VERSION: tuple[int, int, int] = tuple(int(v) for v in (Path(__file__).resolve().parent / "c" / "VERSION")
                                      .read_text().strip().split("."))  # type: ignore[assignment]
BRAKE_INVALID = "BRAKE_CMD invalid"  # the latched cause of an error-budget fail-safe
BRAKE_SCORE = "BRAKE_CMD error score"  # the latched cause of a long-horizon error-score fail-safe
CLOCK = "clock"  # the latched cause of a clock that did not advance with the ticks
CLOCK_WINDOW_TICKS = 16  # the clock is checked over this many ticks: it must advance 1/2..2x their nominal time
CLEAR_WHEEL_RAW = 20  # CLEAR leaves E-stop only with every wheel at most this raw speed (x 0.05 = 1 rad/s)


@dataclass(frozen=True)
class FirmwareConfig:
    """Watchdog times, error budget, boot time, battery threshold and version of the car firmware.

    Times are at rate scale 1 (the contract's rates); Firmware stretches them by 1 / rate_scale.
    Every value is bounded, each bound with its physical reason (see __post_init__).
    """

    brake_timeout_s: float = 0.020
    drive_timeout_s: float = 0.050
    heartbeat_timeout_s: float = 0.100
    boot_time_s: float = 0.050
    low_battery_V: float = 6.6  # 2S LiPo at 3.3 V per cell
    max_delta_counter: int = 1
    error_window: int = 20  # BRAKE_CMD frames in the supervision window (20 ms at 1 kHz)
    error_budget: int = 4  # more invalid BRAKE_CMD frames than this in the window: fail-safe
    error_leak_frames: int = 64  # D: an invalid BRAKE_CMD adds D to the error score, a new valid one drains 1
    error_leak_budget: int = 8  # B: an error score above B * D while armed: fail-safe
    challenge_period_s: float = 0.004  # P: a new freshness challenge this often; BRAKE_CMD echoes it
    arm_lockout_s: float = 0.250  # after an ARM or CLEAR with a wrong token, ARM and CLEAR are ignored this long
    tick_s: float = 0.001  # the nominal tick (Firmware.step); the clock must keep pace with it
    version: tuple[int, ...] = VERSION
    source_hash: int = 0  # FW_IDENT's build identity: 32 bits of the sources' SHA-256 (0: a build without one)
    # the steering servo's map: the road-wheel angle DRIVE_CMD asks for (> 0 left) -> the normalised servo
    # command (-1..1) that holds it on the ground, piecewise linear; the first and last angles are the lock
    # (an angle beyond them is held there). The car file's [steering] map, inverted (sim.SteeringParams).
    servo_angle_points_rad: tuple[float, ...] = (-0.6, 0.0, 0.6)
    servo_command_points: tuple[float, ...] = (-1.0, 0.0, 1.0)
    # the PWM pulses (50 Hz): servo neutral_us + command x travel_us, ESC neutral_us + throttle x travel_us
    servo_neutral_us: int = 1500
    servo_travel_us: int = 500
    esc_neutral_us: int = 1500
    esc_travel_us: int = 500

    def __post_init__(self):
        _bounded(self.brake_timeout_s, "brake_timeout_s", 0.003, 0.100, "s",
                 "at least 3 BRAKE_CMD periods (1 ms), so one late frame does not trip it; at most 100 ms, a fifth "
                 "of the 1/10 car's roll-up time (peak roll ~0.5 s after steer onset)")
        _bounded(self.drive_timeout_s, "drive_timeout_s", 0.010, 0.200, "s",
                 "at least 2 DRIVE_CMD periods (5 ms); at most 200 ms, about 1 m of travel at the car's top speed")
        _bounded(self.heartbeat_timeout_s, "heartbeat_timeout_s", 0.020, 0.500, "s",
                 "at least 2 RIG_HEARTBEAT periods (10 ms); at most 500 ms, the longest a dead rig may go unnoticed")
        _bounded(self.boot_time_s, "boot_time_s", 0.0, 5.0, "s", "a microcontroller boots in well under 5 s")
        _bounded(self.low_battery_V, "low_battery_V", 3.0, 16.8, "V",
                 "1S to 4S LiPo packs: 3.0 V per cell is a cell's damage limit, 4.2 V per cell is full (16.8 V "
                 "for 4S); a 2S pack's 6.6 V is the default")
        _bounded(self.max_delta_counter, "max_delta_counter", 1, 3, "",
                 "BRAKE_CMD at 1 kHz: beyond 3, more than 2 ms of lost brake commands would pass as new data",
                 integer=True)
        _bounded(self.error_window, "error_window", 4, 100, "frames",
                 "at least 4 statuses to judge; at most 100 BRAKE_CMD frames = 100 ms, the watchdog's upper bound",
                 integer=True)
        _bounded(self.error_budget, "error_budget", 0, (self.error_window - 1) // 2, "frames",
                 f"under half the window of {self.error_window}: a sender alternating two frames makes every other "
                 f"status an error", integer=True)
        _bounded(self.error_leak_frames, "error_leak_frames", 17, 96, "frames",
                 "each invalid BRAKE_CMD costs this many new valid ones: at least 17, so a replayed cycle of up to "
                 "17 recorded frames (one past the 4-bit counter's period) fails safe; at most 96, so a live link "
                 "that drops 1 BRAKE_CMD in 100 never does", integer=True)
        _bounded(self.error_leak_budget, "error_leak_budget", 2, 16, "",
                 "invalid BRAKE_CMD beyond the drain, in units of error_leak_frames: at least 2, as one corrupted "
                 "frame costs two errors (its CRC, then the next frame's counter jump); at most 16, so a replayed "
                 "5-frame cycle fails safe within about 0.1 s", integer=True)
        _bounded(self.challenge_period_s, "challenge_period_s", 0.002, 0.010, "s",
                 "at least 2 BRAKE_CMD periods, so the rig's round trip (IMU_ACCEL in, BRAKE_CMD out) fits in one; "
                 "at most 10 ms, as a replay may hold the brakes up to one period past the watchdog", )
        _bounded(self.arm_lockout_s, "arm_lockout_s", 0.050, 2.0, "s",
                 "at least 50 ms, so blind guessing of the 16-bit token takes at least 55 min on average; at most "
                 "2 s, the wait a rig with a stale token pays")
        _bounded(self.tick_s, "tick_s", 0.0005, 0.005, "s",
                 "the firmware tick: 0.5..5 ms (the BRAKE_CMD period is 1 ms, the fastest watchdog 3 ms)")
        require(len(self.version) == 3 and 0 <= self.version[0] <= 15
                and all(0 <= v <= 63 for v in self.version[1:]), "version",
                "[major 0..15, minor 0..63, patch 0..63]", self.version)
        require(isinstance(self.source_hash, int) and 0 <= self.source_hash <= 0xFFFFFFFF, "source_hash",
                "an integer 0..2^32-1", self.source_hash)
        angles, commands = tuple(self.servo_angle_points_rad), tuple(self.servo_command_points)
        require(2 <= len(angles) <= MAP_POINTS and len(commands) == len(angles), "servo_command_points",
                f"as many points as servo_angle_points_rad, 2..{MAP_POINTS}", commands)
        require(all(isinstance(a, (int, float)) and -1.2 <= a <= 1.2 for a in angles)
                and all(b - a >= 0.001 for a, b in zip(angles, angles[1:])), "servo_angle_points_rad",
                "road-wheel angles within +-1.2 rad (a steering lock), increasing by at least 1 mrad", angles)
        require(all(isinstance(c, (int, float)) and -1.0 <= c <= 1.0 for c in commands)
                and all(b >= a for a, b in zip(commands, commands[1:])), "servo_command_points",
                "normalised servo commands within -1..1, not decreasing", commands)
        for name in ("servo", "esc"):
            neutral, travel = getattr(self, f"{name}_neutral_us"), getattr(self, f"{name}_travel_us")
            _bounded(neutral, f"{name}_neutral_us", 1000, 2000, "us", "a hobby servo's or ESC's neutral pulse",
                     integer=True)
            _bounded(travel, f"{name}_travel_us", 100, 1000, "us", "the pulse's swing either side of neutral at "
                     "full command", integer=True)
            require(500 <= neutral - travel and neutral + travel <= 2500, f"{name}_travel_us",
                    f"neutral +- travel within 500..2500 us (a 50 Hz servo pulse), with neutral {neutral} us", travel)

    def servo_map_raw(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The servo map in the C core's units: angles in 0.0001 rad (DRIVE_CMD's raw unit), commands per mille."""
        return (tuple(int(round_half_away(a * 1e4)) for a in self.servo_angle_points_rad),
                tuple(int(round_half_away(c * 1e3)) for c in self.servo_command_points))

    def supervision(self) -> SupervisionConfig:
        """The E2E supervision of the car's received frames: this window and budget, strict INIT."""
        return SupervisionConfig(max_delta_counter=self.max_delta_counter, window_size=self.error_window,
                                 min_ok_init=2, max_error_init=0, max_error_valid=self.error_budget,
                                 min_ok_invalid=max(1, self.error_window // 2),
                                 max_error_invalid=min(1, self.error_budget))


MAP_POINTS = 8  # the servo map's largest number of points (CAR_FW_MAP_POINTS)


def servo_command_permille(angles_raw, commands_permille, angle_raw: int) -> int:
    """The servo command (per mille) for a road-wheel angle (0.0001 rad) through the map, held at the lock; the
    integer arithmetic of car_fw.c (servo_command), rounded half up: every term is non-negative."""
    if angle_raw <= angles_raw[0]:
        return commands_permille[0]
    if angle_raw >= angles_raw[-1]:
        return commands_permille[-1]
    i = 1
    while i < len(angles_raw) - 1 and angle_raw > angles_raw[i]:
        i += 1
    a0, a1, c0, c1 = angles_raw[i - 1], angles_raw[i], commands_permille[i - 1], commands_permille[i]
    return c0 + ((c1 - c0) * (angle_raw - a0) + (a1 - a0) // 2) // (a1 - a0)


def pulse_us(neutral_us: int, travel_us: int, permille: int) -> int:
    """neutral + permille / 1000 x travel, rounded half away from zero (car_fw.c's pulse)."""
    offset = permille * travel_us
    return neutral_us + ((offset + 500) // 1000 if offset >= 0 else -((-offset + 500) // 1000))


def _bounded(value, key: str, low: float, high: float, unit: str, why: str, integer: bool = False) -> None:
    """ConfigError naming key, value and range (with its reason) unless low <= value <= high."""
    kind = "an integer " if integer else ""
    ok = (isinstance(value, int) and not isinstance(value, bool)) if integer else isinstance(value, (int, float))
    require(ok and low <= value <= high, key, f"{kind}{low:g}..{high:g}{' ' + unit if unit else ''} ({why})", value)


@dataclass(frozen=True)
class Demand:
    """What the firmware asks of the actuators this tick."""

    brake_duty: tuple[float, float, float, float]  # fl, fr, rl, rr, 0..1
    steer_rad: float
    throttle: float
    servo_pulse_us: int = 1500  # the steering servo's PWM pulse: steer_rad through the servo map
    esc_pulse_us: int = 1500  # the ESC's PWM pulse: throttle through its travel


RELEASED = Demand((0.0, 0.0, 0.0, 0.0), 0.0, 0.0)


@dataclass(frozen=True)
class Transition:
    """One state change, for logs and tests."""

    t_s: float
    old: CarState
    new: CarState
    reason: str


class Firmware:
    """The car's firmware logic over one RxChecker; call receive() per frame and update() per tick."""

    def __init__(self, config: FirmwareConfig = FirmwareConfig(), codec: Codec | None = None,
                 start_s: float = 0.0, *, rate_scale: float = 1.0, token_seed: int | None = None):
        """`rate_scale` stretches the watchdogs by its inverse; `token_seed` fixes the session tokens (tests)."""
        require(0 < rate_scale <= 1, "rate_scale", "0 < rate_scale <= 1", rate_scale)
        self.config = config
        self.codec = codec if codec is not None else Codec()
        self.brake_timeout_s = config.brake_timeout_s / rate_scale
        self.drive_timeout_s = config.drive_timeout_s / rate_scale
        self.heartbeat_timeout_s = config.heartbeat_timeout_s / rate_scale
        self.challenge_period_s = config.challenge_period_s / rate_scale
        self.arm_lockout_s = config.arm_lockout_s / rate_scale
        self.tick_s = config.tick_s / rate_scale
        # the session token and the challenge from a proper random source: os.urandom, a seed only in tests
        self._random = random.Random(token_seed) if token_seed is not None else random.SystemRandom()
        self.token = 0
        self._new_token()
        self.challenges = e2e.Challenge(self._draw, start_s)  # the freshness challenge BRAKE_CMD must echo
        self._challenge_next_s = start_s + self.challenge_period_s
        self.rx = RxChecker(self.codec, receiver="CAR", supervision=config.supervision(), rate_scale=rate_scale,
                            timeouts_s={"BRAKE_CMD": self.brake_timeout_s, "DRIVE_CMD": self.drive_timeout_s,
                                        "RIG_HEARTBEAT": self.heartbeat_timeout_s},
                            freshness={"BRAKE_CMD": self.challenges})
        self.start_s = start_s
        self.state = CarState.BOOT
        self.transitions: deque[Transition] = deque(maxlen=256)
        self.latched: frozenset[str] = frozenset()  # failsafe causes, kept until FAILSAFE is left
        self.arm_refused = ""  # why the latest ARM was refused ("" if it was not)
        self.clear_refused = ""  # why the latest CLEAR was refused ("" if it was not)
        self._lockout_until_s = float("-inf")  # ARM and CLEAR ignored before this (after a wrong token)
        self._wheel_raw_max: int | None = None  # the largest |wheel speed| of the latest WHEEL_SPEED sent, raw
        self._wheel_scale = self.codec.db.get_message_by_name("WHEEL_SPEED").signals[-1].scale
        self.clock_ok = True  # the latest clock window (CLOCK_WINDOW_TICKS ticks of step) was right
        self._clock_ticks = 0
        self._clock_ref_s: float | None = None  # the first step starts the first window
        self._rejected_at_status = 0
        self.brake_score = 0  # the long-horizon error score of BRAKE_CMD (a leaky bucket), reset on arming
        self._score_limit = config.error_leak_budget * config.error_leak_frames
        self._servo_map = config.servo_map_raw()
        # not ARMED: brakes released, throttle zero, the road wheels held straight (the map's command at 0 rad)
        self._released = Demand(RELEASED.brake_duty, 0.0, 0.0, *self._pulses(0, 0))

    @property
    def challenge(self) -> int:
        """The current freshness challenge (IMU_ACCEL.challenge)."""
        return self.challenges.current

    def _draw(self) -> int:
        """16 random bits, 1..65535 (the host HAL's car_hal_random16 is fed the same draws)."""
        return self._random.randint(1, TOKEN_MAX)

    def _new_token(self) -> None:
        """A session token 1..65535 other than the current one."""
        old = self.token
        while self.token in (0, old):
            self.token = self._draw()

    def _go(self, new: CarState, t_s: float, reason: str) -> None:
        if new != self.state:
            self.transitions.append(Transition(t_s, self.state, new, reason))
            self.latched = frozenset()
            self.state = new
            if new == CarState.ARMED:
                self.brake_score = 0
            self._new_token()

    def _estop_requested(self) -> bool:
        beat = self.rx.latest("RIG_HEARTBEAT")
        return beat is not None and int(beat.values["estop"]) == 1

    def _stale(self, t_s: float) -> list[str]:
        """Command frames without new valid data within their timeout at t_s."""
        return [name for name in COMMAND_FRAMES if self.rx.timed_out(name, t_s)]

    def receive(self, msg: can.Message, t_s: float) -> RxResult:
        """Check a received frame and act on it as its kind allows."""
        result = self.rx.check(msg, t_s)
        if result.name == "BRAKE_CMD":
            self._score(result.ok)
        intact = result.intact
        if intact is None:
            return result
        if result.name == "RIG_HEARTBEAT" and int(intact.values["estop"]) == 1:
            self._go(CarState.ESTOP, t_s, "heartbeat estop bit")
        elif result.name == "RIG_COMMAND":
            self._command(RigCommand(int(intact.values["command"])), int(intact.values["session_token"]),
                          result.ok, t_s)
        return result

    def _score(self, new_valid: bool) -> None:
        """A BRAKE_CMD frame into the error score: a new valid one drains 1 (not below 0), any other (ERROR,
        REPEATED, WRONGSEQUENCE, not VALID) adds error_leak_frames, saturating one step above the limit."""
        if new_valid:
            self.brake_score = max(0, self.brake_score - 1)
        else:
            self.brake_score = min(self.brake_score + self.config.error_leak_frames,
                                   self._score_limit + self.config.error_leak_frames)

    def _command(self, command: RigCommand, token: int, new: bool, t_s: float) -> None:
        """Apply one intact rig command: ESTOP and DISARM always, ARM and CLEAR if new with the current token."""
        if command == RigCommand.ESTOP:
            self._go(CarState.ESTOP, t_s, "ESTOP command")
        elif command == RigCommand.DISARM:
            if self.state in (CarState.ARMED, CarState.FAILSAFE):
                self._go(CarState.DISARMED, t_s, "DISARM command")
        elif command == RigCommand.CLEAR:
            if self.state in (CarState.ESTOP, CarState.FAILSAFE):
                self._clear(token, new, t_s)
        elif command == RigCommand.ARM:
            self._arm(token, new, t_s)

    def _token_refusal(self, token: int, new: bool, t_s: float) -> str:
        """Why an ARM or CLEAR is refused before its content counts ("" if it is not): repeated, locked out (no
        token compared, none changed), or a wrong token (which starts the lockout)."""
        if not new:
            return "repeated RIG_COMMAND"
        if t_s < self._lockout_until_s:
            return "locked out after a wrong session token"
        if token != self.token:
            self._lockout_until_s = t_s + self.arm_lockout_s
            return f"session token {token}, expected the car's current {self.token}"
        return ""

    def _unsafe_to_clear(self) -> str:
        """Why E-stop may not be left now ("" if it may): the heartbeat's E-stop bit, wheels turning (or no
        wheel speed known), a brake or throttle demanded by the newest BRAKE_CMD or DRIVE_CMD."""
        brake, drive = self.rx.latest("BRAKE_CMD"), self.rx.latest("DRIVE_CMD")
        if self._estop_requested():
            return "heartbeat requests E-stop"
        if self._wheel_raw_max is None or self._wheel_raw_max > CLEAR_WHEEL_RAW:
            return "wheels turning"
        if brake is not None and any(brake.values[f"brake_duty_{w}"] != 0 for w in ("fl", "fr", "rl", "rr")):
            return "brake demanded"
        if drive is not None and drive.values["throttle"] != 0:
            return "throttle demanded"
        return ""

    def _clear(self, token: int, new: bool, t_s: float) -> None:
        """FAILSAFE or ESTOP -> DISARMED on a new CLEAR with the current token; E-stop only when safe."""
        why = self._token_refusal(token, new, t_s)
        if not why and self.state == CarState.ESTOP:
            why = self._unsafe_to_clear()
        self.clear_refused = why
        if not why:
            self._go(CarState.DISARMED, t_s, "CLEAR command")
        elif not why.startswith("locked out"):
            self._new_token()

    def _arm(self, token: int, new: bool, t_s: float) -> None:
        """Arm if allowed, else record why not and change the token (not while locked out)."""
        if self.state == CarState.ARMED:
            return
        invalid = [name for name in COMMAND_FRAMES if not self.rx.valid(name, t_s)]
        refused = self._token_refusal(token, new, t_s)
        if refused:
            self.arm_refused = refused
            if refused.startswith("locked out"):
                return
        elif not self.clock_ok:
            self.arm_refused = "clock did not keep pace with the ticks"
        elif self.state != CarState.DISARMED:
            self.arm_refused = f"state is {self.state.name}, expected DISARMED"
        elif self._estop_requested():
            self.arm_refused = "heartbeat requests E-stop"
        elif invalid:
            self.arm_refused = f"no valid {', '.join(invalid)}"
        else:
            self.arm_refused = ""
            self._go(CarState.ARMED, t_s, "ARM command")
            return
        self._new_token()

    def step(self, t_s: float) -> Demand:
        """One tick of the board (car_fw_step): the clock check, then update. Every CLOCK_WINDOW_TICKS calls the
        clock must have advanced half to twice their nominal time (tick_s each), else the clock is wrong (frozen,
        slowed or running away): armed, the car fails safe (cause CLOCK), and ARM is refused until a window is
        right again. A frozen clock would otherwise stop every watchdog."""
        self._clock_ticks += 1
        if self._clock_ref_s is None:
            self._clock_ticks, self._clock_ref_s = 0, t_s
        elif self._clock_ticks >= CLOCK_WINDOW_TICKS:
            elapsed = t_s - self._clock_ref_s
            nominal = CLOCK_WINDOW_TICKS * self.tick_s
            self.clock_ok = nominal / 2 <= elapsed <= 2 * nominal
            self._clock_ticks, self._clock_ref_s = 0, t_s
        if not self.clock_ok and self.state == CarState.ARMED:
            self._go(CarState.FAILSAFE, t_s, f"clock advanced wrongly over {CLOCK_WINDOW_TICKS} ticks")
            self.latched = frozenset({CLOCK})
        return self.update(t_s)

    def _rotate_challenge(self, t_s: float) -> None:
        """A new challenge once per challenge period (one draw however late the tick)."""
        if t_s >= self._challenge_next_s:
            self.challenges.issue(t_s)
            late = t_s - self._challenge_next_s
            self._challenge_next_s = (self._challenge_next_s if late < self.challenge_period_s else t_s) \
                + self.challenge_period_s

    def sensor_values(self, name: str, values: dict[str, float]) -> dict[str, float]:
        """The application values of sensor frame `name` as the car sends them: IMU_ACCEL carries the current
        challenge; WHEEL_SPEED's speeds are noted (CLEAR needs the car stopped)."""
        values = dict(values)
        if name == "IMU_ACCEL":
            values[e2e.CHALLENGE_SIGNAL] = self.challenges.current
        elif name == "WHEEL_SPEED":
            lo, hi = self.codec.limits("WHEEL_SPEED", "wheel_speed_fl_radps")
            self._wheel_raw_max = max(int(round_half_away(abs(min(max(v, lo), hi)) / self._wheel_scale))
                                      for v in values.values())
        return values

    def update(self, t_s: float) -> Demand:
        """Run the boot timer, watchdogs, error budget and challenge at t_s and return the actuator demand."""
        self._rotate_challenge(t_s)
        if self.state == CarState.BOOT and t_s - self.start_s >= self.config.boot_time_s:
            self._go(CarState.DISARMED, t_s, "boot complete")
        if self.state == CarState.ARMED:
            causes = self._stale(t_s)
            reason = f"timeout of {', '.join(causes)}" if causes else ""
            if self.rx.state("BRAKE_CMD") == SMState.INVALID:
                counts = self.rx.status("BRAKE_CMD", t_s).counts
                reason = "; ".join(filter(None, [reason, f"more than {self.config.error_budget} invalid BRAKE_CMD in "
                                                 f"{self.config.error_window} frames ({counts.rejected} rejected)"]))
                causes.append(BRAKE_INVALID)
            if self.brake_score > self._score_limit:
                reason = "; ".join(filter(None, [reason, f"BRAKE_CMD error score {self.brake_score} above "
                                                 f"{self.config.error_leak_budget} x {self.config.error_leak_frames} "
                                                 f"(each invalid BRAKE_CMD adds {self.config.error_leak_frames}, "
                                                 f"each new valid one drains 1)"]))
                causes.append(BRAKE_SCORE)
            if causes:
                self._go(CarState.FAILSAFE, t_s, reason)
                self.latched = frozenset(causes)
        if self.state != CarState.ARMED:
            return self._released
        brake = self.rx.latest("BRAKE_CMD").values
        drive = self.rx.latest("DRIVE_CMD").values
        duty = tuple(float(brake[f"brake_duty_{w}"]) for w in ("fl", "fr", "rl", "rr"))
        steer_rad, throttle = float(drive["steer_cmd_rad"]), float(drive["throttle"])
        return Demand(duty, steer_rad, throttle, *self._pulses(int(round_half_away(steer_rad * 1e4)),
                                                               int(round_half_away(throttle * 1e3))))

    def _pulses(self, steer_raw: int, throttle_raw: int) -> tuple[int, int]:
        """The servo's and the ESC's pulses (us) for DRIVE_CMD's raw steer (0.0001 rad) and throttle (0.001)."""
        c = self.config
        return (pulse_us(c.servo_neutral_us, c.servo_travel_us,
                         servo_command_permille(*self._servo_map, steer_raw)),
                pulse_us(c.esc_neutral_us, c.esc_travel_us, throttle_raw))

    def faults(self, t_s: float) -> dict[str, bool]:
        """Fault flags of CAR_STATUS (except fault_frame_rejected): live conditions or latched causes."""
        stale = set(self._stale(t_s)) | self.latched
        return {
            "fault_brake_cmd_timeout": "BRAKE_CMD" in stale,
            "fault_drive_cmd_timeout": "DRIVE_CMD" in stale,
            "fault_rig_heartbeat_timeout": "RIG_HEARTBEAT" in stale,
            "fault_estop_requested": self._estop_requested() or self.state == CarState.ESTOP,
            "fault_arm_refused": bool(self.arm_refused),
            "fault_clear_refused": bool(self.clear_refused),
            "fault_clock": not self.clock_ok or CLOCK in self.latched,
            "fault_brake_cmd_invalid": bool({BRAKE_INVALID, BRAKE_SCORE} & stale)
                                       or self.rx.state("BRAKE_CMD") == SMState.INVALID,
        }

    def status_values(self, t_s: float, battery_V: float) -> dict[str, float]:
        """CAR_STATUS payload at t_s; marks the rejected-frame count as reported."""
        rejected = self.rx.totals().rejected
        values = {name: float(flag) for name, flag in self.faults(t_s).items()}
        values.update(state=int(self.state), battery_V=battery_V, session_token=self.token,
                      fault_frame_rejected=float(rejected > self._rejected_at_status),
                      fault_low_battery=float(battery_V < self.config.low_battery_V))
        self._rejected_at_status = rejected
        return values

    def ident_values(self) -> dict[str, float]:
        """FW_IDENT payload: the build identity (version, source hash)."""
        major, minor, patch = self.config.version
        return {"fw_major": major, "fw_minor": minor, "fw_patch": patch, "source_hash": self.config.source_hash}

    def diag_values(self) -> dict[str, float]:
        """CAR_DIAG payload: firmware version and saturating rejected-frame counters."""
        totals = self.rx.totals()
        major, minor, patch = self.config.version
        return {
            "fw_major": major, "fw_minor": minor, "fw_patch": patch,
            "rejected_crc": min(totals.bad_crc, DIAG_MAX),
            "rejected_counter": min(totals.counter_repeated + totals.counter_jump, DIAG_MAX),
            "rejected_other": min(totals.wrong_length + totals.unknown_id + totals.out_of_range + totals.not_valid
                                  + totals.stale_challenge, DIAG_MAX),
        }
