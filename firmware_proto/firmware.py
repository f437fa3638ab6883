"""The car firmware's behaviour: state machine, arming, watchdogs, frame rejection (pure logic).

Driven by a clock value passed in (seconds, monotonic), never the wall clock:

    fw = Firmware(FirmwareConfig(), start_s=0.0)
    fw.receive(msg, t_s)            # every received frame; only accepted frames are acted on
    demand = fw.update(t_s)         # once per control tick: what the actuators must do now
    fw.status_values(t_s, battery_V), fw.diag_values()   # payloads of CAR_STATUS and CAR_DIAG

States (CAR_STATUS.state): BOOT -> DISARMED after boot_time_s. DISARMED -> ARMED on an ARM
command while the rig heartbeat, BRAKE_CMD and DRIVE_CMD are all valid (fresh, in sequence,
clean recent history: rx_check) and no E-stop is requested (otherwise the ARM is refused and fault_arm_refused set). ARMED -> FAILSAFE when
BRAKE_CMD is older than brake_timeout_s (the watchdog), DRIVE_CMD older than drive_timeout_s or
the heartbeat older than heartbeat_timeout_s; the causes stay latched until the state is left.
FAILSAFE -> DISARMED on DISARM or CLEAR. Any state -> ESTOP on an ESTOP command or a heartbeat
with estop = 1; ESTOP -> DISARMED only on CLEAR while no heartbeat requests E-stop. Outside
ARMED every brake is released, throttle is zero and the steering is centred.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import can

from firmware_proto.codec import CarState, Codec, RigCommand
from firmware_proto.rx_check import RxChecker, RxResult
from sim.config import require

COMMAND_FRAMES = ("BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT")
DIAG_MAX = 4095  # the 12-bit counters of CAR_DIAG saturate here


@dataclass(frozen=True)
class FirmwareConfig:
    """Watchdog times, boot time, battery threshold and version of the car firmware."""

    brake_timeout_s: float = 0.020
    drive_timeout_s: float = 0.050
    heartbeat_timeout_s: float = 0.100
    boot_time_s: float = 0.050
    low_battery_V: float = 6.6  # 2S LiPo at 3.3 V per cell
    max_delta_counter: int = 1
    version: tuple[int, ...] = (0, 1, 0)

    def __post_init__(self):
        for name in ("brake_timeout_s", "drive_timeout_s", "heartbeat_timeout_s"):
            require(getattr(self, name) > 0, name, "> 0 s", getattr(self, name))
        require(self.boot_time_s >= 0, "boot_time_s", ">= 0 s", self.boot_time_s)
        require(1 <= self.max_delta_counter <= 15, "max_delta_counter", "1..15", self.max_delta_counter)
        require(len(self.version) == 3 and 0 <= self.version[0] <= 15
                and all(0 <= v <= 63 for v in self.version[1:]), "version",
                "[major 0..15, minor 0..63, patch 0..63]", self.version)

    def scaled(self, rate_scale: float) -> FirmwareConfig:
        """The same firmware with its timeouts stretched for frame rates scaled by rate_scale."""
        return replace(self, brake_timeout_s=self.brake_timeout_s / rate_scale,
                       drive_timeout_s=self.drive_timeout_s / rate_scale,
                       heartbeat_timeout_s=self.heartbeat_timeout_s / rate_scale)


@dataclass(frozen=True)
class Demand:
    """What the firmware asks of the actuators this tick."""

    brake_duty: tuple[float, float, float, float]  # fl, fr, rl, rr, 0..1
    steer_rad: float
    throttle: float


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
                 start_s: float = 0.0):
        self.config = config
        self.codec = codec if codec is not None else Codec()
        self.rx = RxChecker(self.codec, receiver="CAR", max_delta_counter=config.max_delta_counter,
                            timeouts_s={"BRAKE_CMD": config.brake_timeout_s,
                                        "DRIVE_CMD": config.drive_timeout_s,
                                        "RIG_HEARTBEAT": config.heartbeat_timeout_s})
        self.start_s = start_s
        self.state = CarState.BOOT
        self.transitions: deque[Transition] = deque(maxlen=256)
        self.latched: frozenset[str] = frozenset()  # failsafe causes, kept until FAILSAFE is left
        self.arm_refused = ""  # why the latest ARM was refused ("" if it was not)
        self._rejected_at_status = 0

    def _go(self, new: CarState, t_s: float, reason: str) -> None:
        if new != self.state:
            self.transitions.append(Transition(t_s, self.state, new, reason))
            self.latched = frozenset()
            self.state = new

    def _estop_requested(self) -> bool:
        beat = self.rx.latest("RIG_HEARTBEAT")
        return beat is not None and int(beat.values["estop"]) == 1

    def _stale(self, t_s: float) -> list[str]:
        """Command frames that are not fresh at t_s."""
        return [name for name in COMMAND_FRAMES if self.rx.timed_out(name, t_s)]

    def receive(self, msg: can.Message, t_s: float) -> RxResult:
        """Check a received frame and act on it if it was accepted."""
        result = self.rx.check(msg, t_s)
        if not result.ok:
            return result
        if result.name == "RIG_HEARTBEAT" and int(result.decoded.values["estop"]) == 1:
            self._go(CarState.ESTOP, t_s, "heartbeat estop bit")
        elif result.name == "RIG_COMMAND":
            self._command(RigCommand(int(result.decoded.values["command"])), t_s)
        return result

    def _command(self, command: RigCommand, t_s: float) -> None:
        """Apply one accepted rig command."""
        if command == RigCommand.ESTOP:
            self._go(CarState.ESTOP, t_s, "ESTOP command")
        elif command == RigCommand.CLEAR:
            if self.state == CarState.ESTOP and not self._estop_requested():
                self._go(CarState.DISARMED, t_s, "CLEAR command")
            elif self.state == CarState.FAILSAFE:
                self._go(CarState.DISARMED, t_s, "CLEAR command")
        elif command == RigCommand.DISARM:
            if self.state in (CarState.ARMED, CarState.FAILSAFE):
                self._go(CarState.DISARMED, t_s, "DISARM command")
        elif command == RigCommand.ARM:
            self._arm(t_s)

    def _arm(self, t_s: float) -> None:
        """Arm if allowed, else record why not."""
        if self.state == CarState.ARMED:
            return
        invalid = [name for name in COMMAND_FRAMES if not self.rx.valid(name, t_s)]
        if self.state != CarState.DISARMED:
            self.arm_refused = f"state is {self.state.name}, expected DISARMED"
        elif self._estop_requested():
            self.arm_refused = "heartbeat requests E-stop"
        elif invalid:
            self.arm_refused = f"no valid {', '.join(invalid)}"
        else:
            self.arm_refused = ""
            self._go(CarState.ARMED, t_s, "ARM command")

    def update(self, t_s: float) -> Demand:
        """Run the boot timer and watchdogs at t_s and return the actuator demand."""
        if self.state == CarState.BOOT and t_s - self.start_s >= self.config.boot_time_s:
            self._go(CarState.DISARMED, t_s, "boot complete")
        if self.state == CarState.ARMED:
            stale = self._stale(t_s)
            if stale:
                self._go(CarState.FAILSAFE, t_s, f"timeout of {', '.join(stale)}")
                self.latched = frozenset(stale)
        if self.state != CarState.ARMED:
            return RELEASED
        brake = self.rx.latest("BRAKE_CMD").values
        drive = self.rx.latest("DRIVE_CMD").values
        duty = tuple(float(brake[f"brake_duty_{w}"]) for w in ("fl", "fr", "rl", "rr"))
        return Demand(duty, float(drive["steer_cmd_rad"]), float(drive["throttle"]))

    def faults(self, t_s: float) -> dict[str, bool]:
        """Fault flags of CAR_STATUS (except fault_frame_rejected): live conditions or latched causes."""
        stale = set(self._stale(t_s)) | self.latched
        return {
            "fault_brake_cmd_timeout": "BRAKE_CMD" in stale,
            "fault_drive_cmd_timeout": "DRIVE_CMD" in stale,
            "fault_rig_heartbeat_timeout": "RIG_HEARTBEAT" in stale,
            "fault_estop_requested": self._estop_requested() or self.state == CarState.ESTOP,
            "fault_arm_refused": bool(self.arm_refused),
        }

    def status_values(self, t_s: float, battery_V: float) -> dict[str, float]:
        """CAR_STATUS payload at t_s; marks the rejected-frame count as reported."""
        rejected = self.rx.totals().rejected
        values = {name: float(flag) for name, flag in self.faults(t_s).items()}
        values.update(state=int(self.state), battery_V=battery_V,
                      fault_frame_rejected=float(rejected > self._rejected_at_status),
                      fault_low_battery=float(battery_V < self.config.low_battery_V))
        self._rejected_at_status = rejected
        return values

    def diag_values(self) -> dict[str, float]:
        """CAR_DIAG payload: firmware version and saturating rejected-frame counters."""
        totals = self.rx.totals()
        major, minor, patch = self.config.version
        return {
            "fw_major": major, "fw_minor": minor, "fw_patch": patch,
            "rejected_crc": min(totals.bad_crc, DIAG_MAX),
            "rejected_counter": min(totals.counter_repeated + totals.counter_jump, DIAG_MAX),
            "rejected_other": min(totals.wrong_length + totals.unknown_id + totals.out_of_range, DIAG_MAX),
        }
