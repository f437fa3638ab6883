"""The car firmware logic: boot, arming, watchdogs, E-stop, and never acting on a bad frame."""
from __future__ import annotations

import can
import pytest

from firmware_proto.codec import CarState, Codec, RigCommand, Transmitter
from firmware_proto.firmware import RELEASED, Firmware, FirmwareConfig
from rollover.settings import ConfigError, from_mapping


CODEC = Codec()


class Rig:
    """A scripted rig feeding one Firmware with frames at chosen times."""

    def __init__(self, fw: Firmware):
        self.fw = fw
        self.tx = Transmitter(CODEC)

    def send(self, name, values, t_s):
        return self.fw.receive(self.tx.message(name, self.echo(name, values)), t_s)

    def echo(self, name, values):
        """A BRAKE_CMD echoes the car's newest challenge, as the rig reads it from IMU_ACCEL."""
        return {**values, "challenge": self.fw.challenge} if name == "BRAKE_CMD" and "challenge" not in values \
            else values

    def heartbeat(self, t_s, estop=0):
        return self.send("RIG_HEARTBEAT", {"rig_state": 1, "estop": estop}, t_s)

    def brake(self, t_s, duty=(0.0, 0.0, 0.0, 0.0)):
        return self.send("BRAKE_CMD", dict(zip(("brake_duty_fl", "brake_duty_fr", "brake_duty_rl",
                                                "brake_duty_rr"), duty)), t_s)

    def drive(self, t_s, steer=0.0, throttle=0.0):
        return self.send("DRIVE_CMD", {"steer_cmd_rad": steer, "throttle": throttle}, t_s)

    def command(self, t_s, command, token=None):
        """A RIG_COMMAND echoing the car's current session token (as the rig reads it from CAR_STATUS)."""
        token = self.fw.token if token is None else token
        return self.send("RIG_COMMAND", {"command": int(command), "session_token": token}, t_s)

    def at_rest(self, t_s, wheel_radps=0.0, duty=(0.0, 0.0, 0.0, 0.0), throttle=0.0):
        """The car's wheels measured at `wheel_radps` (the WHEEL_SPEED it sends), then BRAKE_CMD and DRIVE_CMD
        demanding `duty` and `throttle`: by default what CLEAR needs to leave E-stop."""
        self.fw.sensor_values("WHEEL_SPEED", {f"wheel_speed_{w}_radps": wheel_radps for w in ("fl", "fr", "rl", "rr")})
        self.brake(t_s, duty)
        self.drive(t_s, 0.0, throttle)

    def streams(self, t_s, duty=(0.0, 0.0, 0.0, 0.0), frames=3):
        """Heartbeat, brake and drive commands: `frames` of each (3 take a supervision from NODATA to VALID)."""
        for k in range(frames):
            t = t_s - (frames - 1 - k) * 1e-4
            self.heartbeat(t)
            self.brake(t, duty)
            self.drive(t, 0.1, 0.2)


def booted(config=FirmwareConfig()) -> tuple[Firmware, Rig]:
    fw = Firmware(config, CODEC, start_s=0.0)
    fw.update(config.boot_time_s)
    return fw, Rig(fw)


def armed(config=FirmwareConfig(), t_s=0.1):
    fw, rig = booted(config)
    rig.streams(t_s)
    rig.command(t_s, RigCommand.ARM)
    assert fw.state == CarState.ARMED, fw.arm_refused
    return fw, rig


def test_boots_then_disarmed_with_everything_released():
    fw = Firmware(FirmwareConfig(boot_time_s=0.05), CODEC, start_s=1.0)
    assert fw.update(1.03) == RELEASED and fw.state == CarState.BOOT
    fw.update(1.05)
    assert fw.state == CarState.DISARMED
    assert fw.transitions[-1].reason == "boot complete"


def test_arm_needs_a_rig_heartbeat():
    fw, rig = booted()
    rig.brake(0.1)
    rig.drive(0.1)
    rig.command(0.1, RigCommand.ARM)
    assert fw.state == CarState.DISARMED
    assert "RIG_HEARTBEAT" in fw.arm_refused and fw.faults(0.1)["fault_arm_refused"]


def test_arm_needs_fresh_commands():
    fw, rig = booted()
    rig.streams(0.1)
    rig.heartbeat(0.2)
    rig.command(0.2, RigCommand.ARM)  # brake and drive commands are 100 ms old
    assert fw.state == CarState.DISARMED and "BRAKE_CMD" in fw.arm_refused


def test_arm_refused_during_boot():
    fw = Firmware(FirmwareConfig(boot_time_s=0.5), CODEC)
    rig = Rig(fw)
    rig.streams(0.1)
    rig.command(0.1, RigCommand.ARM)
    assert fw.state == CarState.BOOT and "BOOT" in fw.arm_refused


def test_armed_demand_follows_the_commands():
    fw, rig = armed()
    rig.brake(0.101, (0.5, 0.0, 0.25, 1.0))
    demand = fw.update(0.101)
    assert demand.brake_duty == pytest.approx((0.5, 0.0, 0.25, 1.0))
    assert demand.steer_rad == pytest.approx(0.1) and demand.throttle == pytest.approx(0.2)
    assert not fw.faults(0.101)["fault_arm_refused"]


def test_refuses_to_brake_when_disarmed():
    fw, rig = booted()
    for k in range(20):
        t = 0.1 + k * 0.001
        rig.streams(t, duty=(1.0, 1.0, 1.0, 1.0))
        assert fw.update(t) == RELEASED
    assert fw.state == CarState.DISARMED
    rig.command(0.12, RigCommand.ARM)
    rig.brake(0.121, (1.0, 1.0, 1.0, 1.0))
    assert fw.update(0.121).brake_duty == (1.0, 1.0, 1.0, 1.0)
    rig.command(0.122, RigCommand.DISARM)
    rig.brake(0.123, (1.0, 1.0, 1.0, 1.0))
    assert fw.state == CarState.DISARMED and fw.update(0.123) == RELEASED


@pytest.mark.parametrize("timeout_s", [0.020, 0.005])
def test_watchdog_releases_the_brakes_within_its_timeout(timeout_s):
    fw, rig = armed(FirmwareConfig(brake_timeout_s=timeout_s))
    t_last = 0.2
    for k in range(101):  # brake commands at 1 kHz, with heartbeat and drive kept alive
        t = 0.1 + k * 0.001
        rig.brake(t, (0.8, 0.8, 0.0, 0.0))
        if k % 5 == 0:
            rig.drive(t, 0.0, 0.0)
        if k % 10 == 0:
            rig.heartbeat(t)
        fw.update(t)
    assert fw.update(t_last + timeout_s - 0.0005).brake_duty == (0.8, 0.8, 0.0, 0.0)
    assert fw.state == CarState.ARMED
    assert fw.update(t_last + timeout_s + 0.0005) == RELEASED
    assert fw.state == CarState.FAILSAFE
    assert fw.transitions[-1].reason == "timeout of BRAKE_CMD"
    for dt in (0.028, 0.029, 0.03):  # commands resume (NODATA -> INIT -> VALID): still fail-safe, cause latched
        rig.brake(t_last + dt, (0.8, 0.8, 0.0, 0.0))
    assert fw.update(t_last + 0.03) == RELEASED
    assert fw.faults(t_last + 0.03)["fault_brake_cmd_timeout"]
    rig.command(t_last + 0.031, RigCommand.ARM)
    assert fw.state == CarState.FAILSAFE and "FAILSAFE" in fw.arm_refused
    rig.command(t_last + 0.032, RigCommand.DISARM)
    assert fw.state == CarState.DISARMED and not fw.faults(t_last + 0.032)["fault_brake_cmd_timeout"]


@pytest.mark.parametrize("lost, timeout_s", [("RIG_HEARTBEAT", 0.100), ("DRIVE_CMD", 0.050)])
def test_heartbeat_or_drive_loss_goes_fail_safe(lost, timeout_s):
    fw, rig = armed()  # every stream last sent at 0.1 s
    for k in range(1, 121):
        t = 0.1 + k * 0.001
        rig.brake(t)
        if lost != "DRIVE_CMD" and k % 5 == 0:
            rig.drive(t)
        if lost != "RIG_HEARTBEAT" and k % 10 == 0:
            rig.heartbeat(t)
        fw.update(t)
    assert fw.state == CarState.FAILSAFE
    last = fw.transitions[-1]
    assert last.reason == f"timeout of {lost}"
    assert 0.1 + timeout_s - 1e-9 <= last.t_s <= 0.1 + timeout_s + 0.0011
    flag = {"RIG_HEARTBEAT": "fault_rig_heartbeat_timeout", "DRIVE_CMD": "fault_drive_cmd_timeout"}[lost]
    faults = fw.faults(0.22)
    assert faults[flag] and not faults["fault_brake_cmd_timeout"]


def _corrupt(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[0] ^= 0x5A
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=msg.dlc, data=bytes(data))


def test_bad_crc_command_is_rejected_counted_never_acted_on():
    fw, rig = armed()
    fw.status_values(0.1, 7.4)
    bad = _corrupt(rig.tx.message("BRAKE_CMD", {"challenge": fw.challenge, "brake_duty_fl": 1.0, "brake_duty_fr": 1.0,
                                                "brake_duty_rl": 1.0, "brake_duty_rr": 1.0}))
    assert not fw.receive(bad, 0.101).ok
    assert fw.update(0.101).brake_duty == (0.0, 0.0, 0.0, 0.0)
    assert fw.diag_values()["rejected_crc"] == 1
    status = fw.status_values(0.101, 7.4)
    assert status["fault_frame_rejected"] == 1.0
    assert fw.status_values(0.102, 7.4)["fault_frame_rejected"] == 0.0
    bad_cmd = _corrupt(rig.tx.message("RIG_COMMAND", {"command": int(RigCommand.DISARM), "session_token": 0}))
    fw.receive(bad_cmd, 0.102)
    assert fw.state == CarState.ARMED


def test_replayed_frame_is_rejected_never_acted_on():
    fw, rig = armed()
    rig.brake(0.101, (0.3, 0.3, 0.3, 0.3))
    stale = CODEC.encode("BRAKE_CMD", {"brake_duty_fl": 1.0, "brake_duty_fr": 1.0, "brake_duty_rl": 1.0,
                                       "brake_duty_rr": 1.0, "challenge": fw.challenge},
                         fw.rx.latest("BRAKE_CMD").counter)
    assert fw.receive(stale, 0.102).fault.value == "counter_repeated"
    assert fw.update(0.102).brake_duty == pytest.approx((0.3, 0.3, 0.3, 0.3))
    assert fw.diag_values()["rejected_counter"] == 1
    # an intact DISARM is acted on even when repeated (stopping is the safe side)
    disarm = CODEC.encode("RIG_COMMAND", {"command": int(RigCommand.DISARM), "session_token": 0}, 0)
    fw.receive(disarm, 0.103)
    assert fw.state == CarState.DISARMED


def test_estop_by_command_latches_until_clear():
    fw, rig = armed()
    rig.command(0.101, RigCommand.ESTOP)
    assert fw.state == CarState.ESTOP and fw.update(0.101) == RELEASED
    rig.streams(0.102)
    rig.command(0.102, RigCommand.ARM)
    rig.command(0.103, RigCommand.DISARM)
    assert fw.state == CarState.ESTOP
    rig.at_rest(0.104)
    rig.command(0.104, RigCommand.CLEAR)
    assert fw.state == CarState.DISARMED
    rig.streams(0.105)
    rig.command(0.105, RigCommand.ARM)
    assert fw.state == CarState.ARMED


def test_estop_by_heartbeat_bit_blocks_clear_while_set():
    fw, rig = armed()
    rig.heartbeat(0.101, estop=1)
    assert fw.state == CarState.ESTOP and fw.faults(0.101)["fault_estop_requested"]
    rig.at_rest(0.102)
    rig.command(0.102, RigCommand.CLEAR)
    assert fw.state == CarState.ESTOP and fw.clear_refused == "heartbeat requests E-stop"
    rig.heartbeat(0.103, estop=0)
    rig.command(0.104, RigCommand.CLEAR)
    assert fw.state == CarState.DISARMED


def test_estop_during_boot():
    fw = Firmware(FirmwareConfig(boot_time_s=0.5), CODEC)
    Rig(fw).command(0.1, RigCommand.ESTOP)
    fw.update(0.6)
    assert fw.state == CarState.ESTOP


def test_status_and_diag_encode_as_dbc_frames():
    fw, rig = armed(FirmwareConfig(version=(1, 2, 3), low_battery_V=6.6))
    status = CODEC.decode(CODEC.encode("CAR_STATUS", fw.status_values(0.1, 6.0), 0)).values
    assert status["state"] == CarState.ARMED and status["fault_low_battery"] == 1
    assert status["battery_V"] == pytest.approx(6.0)
    diag = CODEC.decode(CODEC.encode("CAR_DIAG", fw.diag_values(), 0)).values
    assert (diag["fw_major"], diag["fw_minor"], diag["fw_patch"]) == (1, 2, 3)


def test_diag_counters_saturate():
    fw, rig = booted()
    bad = _corrupt(rig.tx.message("BRAKE_CMD", {"challenge": fw.challenge, "brake_duty_fl": 0, "brake_duty_fr": 0, "brake_duty_rl": 0,
                                                "brake_duty_rr": 0}))
    for _k in range(4100):
        fw.receive(bad, 0.1)
    assert fw.diag_values()["rejected_crc"] == 4095


def test_config_is_validated():
    with pytest.raises(ConfigError, match=r"brake_timeout_s: expected 0.003..0.1 s \(at least 3 BRAKE_CMD"):
        FirmwareConfig(brake_timeout_s=0.0)
    with pytest.raises(ConfigError, match="version"):
        FirmwareConfig(version=(16, 0, 0))
    with pytest.raises(ConfigError, match=r"fw.toml: unknown key watchdog; expected one of .*brake_timeout_s"):
        from_mapping(FirmwareConfig, {"watchdog": 1.0}, "fw.toml")
    with pytest.raises(ConfigError, match="fw.toml: brake_timeout_s must be a number, got 'fast'"):
        from_mapping(FirmwareConfig, {"brake_timeout_s": "fast"}, "fw.toml")
    cfg = from_mapping(FirmwareConfig, {"brake_timeout_s": 0.03, "version": [1, 0, 0]}, "fw.toml")
    assert cfg.brake_timeout_s == 0.03 and cfg.version == (1, 0, 0)
    assert Firmware(cfg, CODEC, rate_scale=0.5).brake_timeout_s == pytest.approx(0.06)


@pytest.mark.parametrize("key, value, expected", [
    ("brake_timeout_s", float("inf"), r"brake_timeout_s must be a finite number, got inf"),
    ("brake_timeout_s", float("nan"), r"brake_timeout_s must be a finite number, got nan"),
    ("brake_timeout_s", 0.101, r"brake_timeout_s: expected 0.003..0.1 s .*got 0.101"),
    ("brake_timeout_s", 0.002, r"brake_timeout_s: .*got 0.002"),
    ("drive_timeout_s", 1.0, r"drive_timeout_s: expected 0.01..0.2 s .*got 1.0"),
    ("heartbeat_timeout_s", 1e9, r"heartbeat_timeout_s: expected 0.02..0.5 s .*got 1000000000.0"),
    ("boot_time_s", -1.0, r"boot_time_s: expected 0..5 s"),
    ("low_battery_V", 2.9, r"low_battery_V: expected 3..16.8 V \(1S to 4S LiPo"),
    ("low_battery_V", 17.0, r"low_battery_V: expected 3..16.8 V"),
    ("max_delta_counter", 8, r"max_delta_counter: expected an integer 1..3"),
    ("error_window", 1000, r"error_window: expected an integer 4..100 frames"),
    ("error_budget", 10, r"error_budget: expected an integer 0..9 frames \(under half the window of 20"),
    ("error_budget", -1, r"error_budget: expected an integer 0..9"),
    ("error_leak_frames", 16, r"error_leak_frames: expected an integer 17..96 frames \(each invalid BRAKE_CMD"),
    ("error_leak_frames", 97, r"error_leak_frames: expected an integer 17..96 frames .*drops 1 BRAKE_CMD in 100"),
    ("error_leak_budget", 1, r"error_leak_budget: expected an integer 2..16 \(invalid BRAKE_CMD beyond the drain"),
    ("error_leak_budget", 17, r"error_leak_budget: expected an integer 2..16 .*5-frame cycle fails safe"),
])
def test_every_firmware_setting_is_bounded_with_its_reason(key, value, expected, tmp_path):
    """`[firmware] brake_timeout_s = inf` would turn the watchdog off: every setting is refused out of its range."""
    with pytest.raises(ConfigError, match=expected):
        from_mapping(FirmwareConfig, {key: value}, "fw.toml")
    from firmware_proto.emulator import EmulatorConfig
    path = tmp_path / "car.toml"
    literal = {float("inf"): "inf", }.get(value, repr(value)) if not (isinstance(value, float) and value != value) \
        else "nan"
    path.write_text(f"[firmware]\n{key} = {literal}\n")
    with pytest.raises(ConfigError, match=f"car.toml.*{expected}"):
        EmulatorConfig.load(path)


def _keep_alive(rig: Rig, t_s: float, k: int) -> None:
    if k % 5 == 0:
        rig.drive(t_s)
    if k % 10 == 0:
        rig.heartbeat(t_s)


def test_finding_a_brake_cmd_repeated_every_1ms_cannot_keep_the_car_braking():
    """the same BRAKE_CMD re-sent every 1 ms (an adapter's cyclic buffer) kept the car ARMED at full
    brake for 2.7 s. Now the repeats are never new data: the watchdog fires brake_timeout_s after the last new one."""
    fw, rig = armed()
    full = (1.0, 1.0, 1.0, 1.0)
    rig.brake(0.101, full)
    frozen = rig.tx.codec.encode("BRAKE_CMD", dict(zip(("brake_duty_fl", "brake_duty_fr", "brake_duty_rl",
                                                        "brake_duty_rr"), full)) | {"challenge": fw.challenge},
                                 fw.rx.latest("BRAKE_CMD").counter)
    released_at = None
    for k in range(1, 2700):
        t = 0.101 + k * 0.001
        fw.receive(frozen, t)
        _keep_alive(rig, t, k)
        if fw.update(t) == RELEASED and released_at is None:
            released_at = t
    assert released_at is not None and released_at - 0.101 <= fw.brake_timeout_s + 0.001 + 1e-9
    assert fw.state == CarState.FAILSAFE and fw.faults(2.8)["fault_brake_cmd_timeout"]


def test_finding_an_armed_car_with_90_percent_bad_crc_brake_commands_fails_safe():
    """an armed car ignored its error budget (the same condition refuses ARM)."""
    fw, rig = armed()
    released_at = None
    for k in range(1, 200):
        t = 0.1 + k * 0.001
        msg = rig.tx.message("BRAKE_CMD", {"brake_duty_fl": 0.5, "brake_duty_fr": 0.5, "brake_duty_rl": 0.0,
                                           "brake_duty_rr": 0.0, "challenge": fw.challenge})
        fw.receive(msg if k % 10 == 0 else _corrupt(msg), t)
        _keep_alive(rig, t, k)
        if fw.update(t) == RELEASED and released_at is None:
            released_at = t
    assert fw.state == CarState.FAILSAFE
    assert released_at - 0.1 <= (fw.config.error_budget + 1) * 0.001 + 1e-9  # the 5th bad frame in the window
    assert "invalid BRAKE_CMD" in fw.transitions[-1].reason
    status = fw.status_values(0.3, 7.4)
    assert status["fault_brake_cmd_invalid"] == 1.0
    assert CODEC.decode(CODEC.encode("CAR_STATUS", status, 0)).values["fault_brake_cmd_invalid"] == 1


FULL = dict(zip(("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr"), (1.0,) * 4))


def _live_sender(core: str, frames: int, deliver, defines=()) -> tuple[Firmware, int | None]:
    """An armed car (the Python reference or the C core) and a live rig sending BRAKE_CMD at full duty every 1 ms
    for `frames` frames, heartbeat and DRIVE_CMD live; frame k (1..frames) reaches the car as deliver(k, msg)
    (None: lost, never received). Returns the car and the frame at which it released the brakes (None: never)."""
    fw, rig = _armed_core(core, defines)
    for k in range(1, frames + 1):
        t = 0.1 + k * 0.001
        msg = deliver(k, rig.tx.message("BRAKE_CMD", rig.echo("BRAKE_CMD", FULL)))
        if msg is not None:
            fw.receive(msg, t)
        _keep_alive(rig, t, k)
        if fw.update(t) == RELEASED:
            return fw, k
    return fw, None


def _corrupt_every(every: int, frames: int) -> tuple[Firmware, int | None]:
    """The reference, its BRAKE_CMD failing its CRC once every `every` frames (_live_sender)."""
    return _live_sender("python", frames, lambda k, msg: _corrupt(msg) if k % every == 0 else msg)


def test_error_budget_tolerates_isolated_bad_frames():
    # 1 frame in 10 hit: its CRC fails and the next one's counter jumps by 2 (max_delta_counter 1), so 4
    # errors in every window of 20 statuses: just within the window's budget of 4, for 40 frames
    fw, released = _corrupt_every(10, 40)
    assert released is None and fw.state == CarState.ARMED
    # the long-horizon score tolerates 1 corrupted frame in 200 (+2 x 64, 198 drained) for good: 10 s
    fw, released = _corrupt_every(200, 10_000)
    assert released is None and fw.state == CarState.ARMED and fw.brake_score <= 2 * 64


def test_a_link_corrupting_1_brake_cmd_in_10_for_long_fails_safe_on_the_error_score():
    """Within the window's budget for ever, but each hit costs 2 x 64 and 8 frames drain: released at frame 50."""
    fw, released = _corrupt_every(10, 2000)
    assert released == 50 and fw.latched == frozenset({"BRAKE_CMD error score"})
    assert fw.status_values(2.2, 7.4)["fault_brake_cmd_invalid"] == 1.0


def test_a_replayed_old_arm_never_arms_the_car():
    fw, rig = booted()
    rig.streams(0.1)
    token = fw.token
    rig.command(0.1, RigCommand.ARM)
    assert fw.state == CarState.ARMED
    rig.command(0.101, RigCommand.DISARM)
    rig.streams(0.2)
    for counter in range(16):  # the old ARM replayed with every counter: none is a repeat for long
        old = CODEC.encode("RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": token}, counter)
        fw.receive(old, 0.2)
        assert fw.state == CarState.DISARMED
    assert "session token" in fw.arm_refused or fw.arm_refused.startswith("locked out")
    rig.streams(0.46)
    rig.command(0.46, RigCommand.ARM)  # the rig's new ARM, with the current token, after the lockout: arms
    assert fw.state == CarState.ARMED


def test_a_new_rig_session_arms_a_car_left_running_without_resync():
    """the car left running dropped a new session's first command as a counter jump."""
    fw, rig = armed()
    for _c in range(7):  # the old session's commands moved the car's RIG_COMMAND counter reference
        rig.command(0.1, RigCommand.NONE)
    rig.command(0.101, RigCommand.DISARM)
    new = Rig(fw)  # a new rig process: its counters start at 0
    new.streams(0.3)
    new.command(0.3, RigCommand.ARM)
    assert fw.state == CarState.ARMED, fw.arm_refused


def test_a_stray_command_never_makes_the_car_drop_the_next_estop():
    """one stray RIG_COMMAND made the car drop the rig's next ESTOP (a counter jump)."""
    fw, rig = armed()
    stray = CODEC.encode("RIG_COMMAND", {"command": int(RigCommand.NONE), "session_token": 0}, 9)
    fw.receive(stray, 0.1005)
    rig.command(0.101, RigCommand.ESTOP)
    assert fw.state == CarState.ESTOP


def test_arm_and_clear_need_the_current_token_and_a_new_frame():
    fw, rig = booted()
    rig.streams(0.1)
    token = fw.token
    rig.command(0.1, RigCommand.ARM, token=token ^ 1)
    assert fw.state == CarState.DISARMED and "session token" in fw.arm_refused and fw.token != token
    repeated = CODEC.encode("RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": fw.token},
                            fw.rx._track("RIG_COMMAND").reference)
    fw.receive(repeated, 0.1)
    assert fw.state == CarState.DISARMED and fw.arm_refused == "repeated RIG_COMMAND"
    rig.command(0.1, RigCommand.ARM)  # the current token, but within the lockout of the wrong one
    assert fw.state == CarState.DISARMED and fw.arm_refused.startswith("locked out")
    rig.streams(0.36)
    rig.command(0.36, RigCommand.ARM)
    assert fw.state == CarState.ARMED
    rig.command(0.361, RigCommand.ESTOP)
    rig.at_rest(0.362)
    rig.command(0.362, RigCommand.CLEAR, token=0)
    assert fw.state == CarState.ESTOP
    rig.command(0.363 + fw.arm_lockout_s, RigCommand.CLEAR)
    assert fw.state == CarState.DISARMED


def test_token_changes_on_every_state_change_and_is_published():
    fw, rig = booted()
    seen = {fw.token}
    rig.streams(0.1)
    rig.command(0.1, RigCommand.ARM)
    seen.add(fw.token)
    rig.command(0.101, RigCommand.DISARM)
    seen.add(fw.token)
    assert len(seen) == 3 and 0 not in seen
    assert fw.status_values(0.2, 7.4)["session_token"] == fw.token


# ---- a replayed cycle of recorded BRAKE_CMD frames (a reviewer's attack on the watchdog) ----


def _armed_core(core: str, defines=()):
    """An armed car on the Python reference or the C core (same calls), and the scripted rig."""
    if core == "c":
        from firmware_proto.cfirmware import CFirmware, CompilerMissing
        try:
            fw = CFirmware(FirmwareConfig(), CODEC, start_s=0.0, defines=defines)
        except CompilerMissing as exc:
            pytest.skip(str(exc))
    else:
        fw = Firmware(FirmwareConfig(), CODEC, start_s=0.0)
    fw.update(FirmwareConfig().boot_time_s)
    rig = Rig(fw)
    rig.streams(0.1)
    rig.command(0.1, RigCommand.ARM)
    assert fw.state == CarState.ARMED, fw.arm_refused
    return fw, rig


def _replay_cycle(core: str, cycle: int, replay_s: float = 2.0, defines=()):
    """Record `cycle` consecutive live BRAKE_CMD at full duty, then send them again and again in order, one per
    1 ms (what a CAN adapter's multi-frame cyclic buffer, or a replayed recording, does); heartbeat and DRIVE_CMD
    stay live. Returns how long after the last live BRAKE_CMD the brakes were released (None: never), and the car."""
    fw, rig = _armed_core(core, defines)
    recorded, t = [], 0.1
    for k in range(cycle):
        t += 0.001
        recorded.append(rig.tx.message("BRAKE_CMD", rig.echo("BRAKE_CMD", FULL)))
        fw.receive(recorded[-1], t)
        _keep_alive(rig, t, k)
        assert fw.update(t).brake_duty == (1.0,) * 4
    last_live = t
    for k in range(int(round(replay_s / 0.001))):
        t += 0.001
        fw.receive(recorded[k % cycle], t)
        _keep_alive(rig, t, k)
        if fw.update(t) == RELEASED:
            return t - last_live, fw
    return None, fw


def replay_bound_s(config: FirmwareConfig = FirmwareConfig()) -> float:
    """How long after the last live BRAKE_CMD a replay may keep the brakes applied, at most: the watchdog, plus one
    challenge period (a recorded frame feeds the watchdog no later than when its challenge was superseded, and the
    newest challenge any recording holds is superseded at most one period after the last live frame), plus the
    update that releases (one tick)."""
    return config.brake_timeout_s + config.challenge_period_s + 0.001 + 1e-9


@pytest.mark.parametrize("core", ["python", "c"])
@pytest.mark.parametrize("cycle", [1, 2, 3, 4, 5, 8, 15, 16, 17, 31, 32, 33, 48, 63, 64, 65, 97, 200])
def test_a_replayed_cycle_of_any_length_fails_safe_within_the_freshness_bound(core, cycle):
    """A recording replayed in order, one frame per 1 ms (an adapter's multi-frame cyclic buffer, a replayed
    recording), 16 and its multiples included (byte for byte a live sender but for the challenge: the strict
    xfail of the 4-bit counter's known limit, now passing): once the car has drawn two challenges after the
    last live frame, every replayed frame echoes a retired one, is ERROR, and the window's budget releases the
    brakes at the 5th: within watchdog + one challenge period, whatever the cycle."""
    released_after, fw = _replay_cycle(core, cycle)
    assert released_after is not None, f"a replayed cycle of {cycle} kept the car braking for 2 s"
    assert released_after <= replay_bound_s()
    assert fw.state == CarState.FAILSAFE and "BRAKE_CMD invalid" in fw.latched
    counts = fw.rx.counts("BRAKE_CMD") if core == "c" else fw.rx.status("BRAKE_CMD", 1.0).counts
    assert counts.stale_challenge >= 1 or cycle <= 4  # short cycles: their counter errors come first


def test_a_broken_c_build_without_the_freshness_check_keeps_the_car_braking():
    """-DCAR_FW_BROKEN_NO_FRESHNESS accepts any echo: a replayed 16-cycle brakes the whole 2 s (what the replay
    test guards against; else it proves nothing)."""
    released_after, fw = _replay_cycle("c", 16, defines=("CAR_FW_BROKEN_NO_FRESHNESS",))
    assert released_after is None and fw.state == CarState.ARMED


def test_the_error_score_fail_safe_names_its_reason():
    fw, released = _corrupt_every(10, 2000)
    assert fw.transitions[-1].new == CarState.FAILSAFE
    assert "BRAKE_CMD error score" in fw.transitions[-1].reason and "above 8 x 64" in fw.transitions[-1].reason


def test_a_broken_c_build_without_the_leak_keeps_the_car_braking():
    """-DCAR_FW_BROKEN_NO_LEAK never adds to the score: the lossy-link test catches it (else it proves nothing)."""
    fw, released_at = _live_sender("c", 3000, lambda k, msg: None if k % 50 == 0 else msg,
                                   defines=("CAR_FW_BROKEN_NO_LEAK",))
    assert released_at is None and fw.state == CarState.ARMED


def _lossy_live_sender(core: str, lost, frames: int = 10_000) -> tuple[Firmware, int | None]:
    """A live sender (_live_sender, 10 s) whose frame k is lost when lost(k)."""
    return _live_sender(core, frames, lambda k, msg: None if lost(k) else msg)


@pytest.mark.parametrize("core", ["python", "c"])
@pytest.mark.parametrize("pattern", ["every 100th", pytest.param("1 % at random", marks=pytest.mark.slow)])
def test_a_live_sender_losing_1_frame_in_100_never_fails_safe(core, pattern):
    """Each lost frame costs one WRONGSEQUENCE (the next frame's counter jumps by 2) and that frame's data:
    +64 and 98 drained per 100 frames, so the score stays near 0 for good (10 s at 1 kHz)."""
    import random
    rng = random.Random(10)
    lost = (lambda k: k % 100 == 0) if pattern == "every 100th" else (lambda k: rng.random() < 0.01)
    fw, released_at = _lossy_live_sender(core, lost)
    assert released_at is None and fw.state == CarState.ARMED
    assert fw.brake_score <= 2 * fw.config.error_leak_frames


@pytest.mark.parametrize("core", ["python", "c"])
def test_a_link_losing_1_frame_in_50_fails_safe_on_the_error_score(core):
    """More than 1 in D + 2 = 66 lost (each costs an error of +64 and a frame that does not drain) fails safe."""
    fw, released_at = _lossy_live_sender(core, lambda k: k % 50 == 0)
    assert released_at is not None and fw.latched == frozenset({"BRAKE_CMD error score"})


# ---- leaving E-stop: CLEAR only when safe --------------------------------------------------------------------


def _in_estop():
    fw, rig = armed()
    rig.command(0.101, RigCommand.ESTOP)
    assert fw.state == CarState.ESTOP
    return fw, rig


@pytest.mark.parametrize("rest, reason", [(dict(wheel_radps=1.05), "wheels turning"),
                                          (dict(duty=(0.0, 0.2, 0.0, 0.0)), "brake demanded"),
                                          (dict(throttle=0.1), "throttle demanded"),
                                          (None, "wheels turning")])
def test_clear_leaves_estop_only_when_stopped_with_nothing_demanded(rest, reason):
    """CLEAR with the current token is refused (fault_clear_refused, a new token) while a wheel turns faster than
    1 rad/s (or no wheel speed was sent yet), a brake or the throttle is demanded; at rest it leaves E-stop."""
    fw, rig = _in_estop()
    if rest is not None:
        rig.at_rest(0.102, **rest)
    token = fw.token
    rig.command(0.102, RigCommand.CLEAR)
    assert fw.state == CarState.ESTOP and fw.clear_refused == reason and fw.token != token
    assert fw.status_values(0.102, 7.4)["fault_clear_refused"] == 1.0
    rig.at_rest(0.103, wheel_radps=-1.0)  # 1 rad/s either way counts as stopped
    rig.command(0.103, RigCommand.CLEAR)
    assert fw.state == CarState.DISARMED and fw.clear_refused == ""
    assert fw.status_values(0.104, 7.4)["fault_clear_refused"] == 0.0


class _ClearsAnyway(Firmware):
    """A deliberately broken firmware: CLEAR leaves E-stop whatever the car does."""

    def _unsafe_to_clear(self) -> str:
        return ""


def test_a_broken_firmware_clearing_a_moving_car_is_caught():
    fw, rig = booted()
    fw.__class__ = _ClearsAnyway
    rig.streams(0.1)
    rig.command(0.1, RigCommand.ESTOP)
    rig.at_rest(0.102, wheel_radps=5.0)
    rig.command(0.102, RigCommand.CLEAR)
    assert fw.state == CarState.DISARMED  # what the test above refuses


# ---- blind guessing of the session token: the lockout ---------------------------------------------------------


def _blind_arms(fw, rig, attempts: int, period_s: float = 0.001, t0: float = 0.1):
    """ARM every `period_s` with a token guessed at random (a sender that cannot read CAR_STATUS), streams live;
    returns how many guesses the car compared with its token (the others were locked out)."""
    import random
    rng = random.Random(4)
    compared = 0
    for k in range(attempts):
        t = t0 + k * period_s
        if k % 5 == 0:
            rig.streams(t, frames=1)
        rig.command(t, RigCommand.ARM, token=rng.randint(1, 0xFFFF))
        compared += fw.arm_refused.startswith("session token")
        if fw.state == CarState.ARMED:
            break
    return compared


@pytest.mark.parametrize("core", ["python", "c"])
def test_a_wrong_token_locks_arm_and_clear_out_so_blind_guessing_takes_hours(core):
    """After a wrong token the car ignores ARM and CLEAR for arm_lockout_s (250 ms) without comparing (or changing)
    its token: blind ARMs at 1 per ms get 4 guesses a second, each right with odds 1 in 65,535 (the token is
    redrawn after each wrong one), so guessing takes 65,535 x 0.25 s = 4.6 h on average (3.2 h median; without
    the lockout 65 s)."""
    fw, rig = _armed_core(core)
    rig.command(0.1, RigCommand.DISARM)
    compared = _blind_arms(fw, rig, 2000, t0=0.101)  # 2 s of blind ARMs
    assert fw.state == CarState.DISARMED
    assert compared == 8  # one guess per 250 ms
    expected_s = 0xFFFF * FirmwareConfig().arm_lockout_s
    assert expected_s > 4 * 3600


def test_a_broken_c_build_without_the_lockout_compares_every_guess():
    fw, rig = _armed_core("c", ("CAR_FW_BROKEN_NO_LOCKOUT",))
    rig.command(0.1, RigCommand.DISARM)
    assert _blind_arms(fw, rig, 200, t0=0.101) == 200


# ---- the clock: frozen or running away ------------------------------------------------------------------------


def _stepped_core(core: str):
    """An armed car (Firmware.step / car_fw_step: the board's tick with its clock check)."""
    fw, rig = _armed_core(core)
    return fw, rig


@pytest.mark.parametrize("core", ["python", "c"])
@pytest.mark.parametrize("clock", ["frozen", "runaway", "slow"])
def test_a_clock_that_stops_keeping_pace_with_the_ticks_fails_safe(core, clock):
    """From 0.2 s the clock freezes or runs at a third of its speed as the rig stops (a frozen clock stops every
    watchdog: the car held the brakes for the whole run), or it runs 3x fast with the rig still sending a frame
    a tick (no watchdog sees it). Every 16 ticks the clock must have advanced half to twice their nominal 1 ms
    each: armed, the car fails safe (cause clock) within 32 ticks, and refuses ARM while the clock is wrong."""
    fw, rig = _stepped_core(core)
    t, tick = 0.1, 0
    rate = {"frozen": 0.0, "runaway": 3.0, "slow": 1 / 3}[clock]
    for tick in range(1, 400):  # noqa: B007 (the tick it broke at is asserted after the loop)
        if t < 0.2:
            t += 0.001
            rig.streams(t, duty=(1.0,) * 4, frames=1)
        else:
            t += 0.001 * rate
            if clock == "runaway":
                rig.streams(t, duty=(1.0,) * 4, frames=1)
        fw.step(t)
        if fw.state != CarState.ARMED:
            break
    assert fw.state == CarState.FAILSAFE and "clock" in fw.latched
    assert tick <= 100 + 2 * 16 + 1
    assert not fw.clock_ok
    rig.command(t, RigCommand.DISARM)
    rig.streams(t)
    rig.command(t, RigCommand.ARM)
    assert fw.state == CarState.DISARMED and fw.arm_refused.startswith("clock")


@pytest.mark.parametrize("core", ["python", "c"])
def test_a_clock_keeping_pace_never_trips(core):
    fw, rig = _stepped_core(core)
    t = 0.1
    for _ in range(500):
        t += 0.001
        rig.streams(t, duty=(1.0,) * 4, frames=1)
        fw.step(t)
    assert fw.state == CarState.ARMED and fw.clock_ok


class _NoClockCheck(Firmware):
    """A deliberately broken firmware: its tick trusts the clock."""

    def step(self, t_s: float):
        return self.update(t_s)


def test_a_broken_firmware_trusting_a_frozen_clock_keeps_braking():
    """Without the check the frozen clock holds the brakes for good (what the test above guards against)."""
    fw, rig = _stepped_core("python")
    fw.__class__ = _NoClockCheck
    t = 0.1
    for _tick in range(1, 2000):
        if t < 0.2:
            t += 0.001
            rig.streams(t, duty=(1.0,) * 4, frames=1)
        fw.step(t)
    assert fw.state == CarState.ARMED and fw.update(t).brake_duty == (1.0,) * 4
