"""The C firmware core's edges that the differential streams do not reach: the host API's inputs (NULL sensors,
indices out of range), a transmit period of 0, the sensor readings car_fw_step sends, settings bounds one at a
time, a random source that yields 0, frames whose integrity failed, the rejected-frame flag and the per-frame
counts. Each test names the fault (a mutant of car_fw.c or car_e2e.c, firmware_proto/c/tools/mutate.py) it
kills; the fast subset of the mutation run is this file plus the differential scenarios.
"""
from __future__ import annotations

import ctypes
import math
from fractions import Fraction

import can
import numpy as np
import pytest

from firmware_proto import cfirmware, e2e
from firmware_proto.cfirmware import CanFrame, CFirmware, Counts_t, Sensors_t
from firmware_proto.codec import CarState, Codec, RigCommand, Transmitter
from firmware_proto.firmware import Firmware, FirmwareConfig

pytestmark = pytest.mark.skipif(cfirmware.shutil.which("cc") is None and cfirmware.shutil.which("gcc") is None,
                                reason="no C compiler")

CODEC = Codec()
FULL = dict.fromkeys(("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr"), 1.0)


def _push(fw: CFirmware, msg) -> None:
    assert fw.lib.car_host_push_rx(fw.host, ctypes.byref(cfirmware.to_c_frame(msg))) == 0


def _sent(fw: CFirmware) -> list:
    out, frame = [], CanFrame()
    while fw.lib.car_host_pop_tx(fw.host, ctypes.byref(frame)):
        out.append(cfirmware.from_c_frame(frame))
    return out


def _armed(fw: CFirmware, tx: Transmitter, ms_to: int = 30) -> None:
    """Live rig frames every 1 ms through car_fw_step; ARM with the current token at 10 ms."""
    for ms in range(1, ms_to + 1):
        fw.lib.car_host_set_time(fw.host, ms * 1000)
        for name, values in (("BRAKE_CMD", {**FULL, "challenge": fw.challenge}), ("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0}),
                             ("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0})):
            _push(fw, tx.message(name, values))
        if ms == 10:
            _push(fw, tx.message("RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": fw.token}))
        fw.lib.car_fw_step(fw.state_buf)
        _sent(fw)
    assert fw.state == CarState.ARMED


@pytest.mark.parametrize("name", cfirmware.TX_FRAMES)
def test_a_frame_without_sensor_readings_packs_zeros(name):
    """car_fw_frame(..., sensors = NULL, ...) for a sensor frame read through the NULL pointer (a segfault): it packs
    zero readings, a frame the rig decodes."""
    fw = CFirmware(token_seed=1)
    decoded = CODEC.decode(fw.frame_raw(name, 1000))
    assert decoded.name == name
    if name in cfirmware.SENSOR_SIGNALS:
        assert all(decoded.values[s] == 0 for s in cfirmware.SENSOR_SIGNALS[name])


@pytest.mark.parametrize("index", [-1, 4, 1000, -2**31])
def test_accessors_ignore_an_index_out_of_range(index):
    """The exported accessors read nothing outside the arrays: NODATA, not valid, not timed out, zero counts."""
    fw = CFirmware(token_seed=1)
    lib, buf = fw.lib, fw.state_buf
    assert lib.car_fw_rx_state(buf, index) == 0
    assert not lib.car_fw_rx_valid(buf, index, 10**6) and not lib.car_fw_rx_timed_out(buf, index, 10**6)
    counts = Counts_t(accepted=7)
    lib.car_fw_counts(buf, index, ctypes.byref(counts))
    assert all(getattr(counts, f) == 0 for f, _ in Counts_t._fields_)


@pytest.mark.parametrize("index", [-1, 7, 99])
def test_frame_of_an_unknown_index_is_empty(index):
    fw = CFirmware(token_seed=1)
    out = CanFrame(id=5, dlc=3)
    fw.lib.car_fw_frame(fw.state_buf, index, 1000, None, ctypes.byref(out))
    assert (out.id, out.dlc, bytes(out.data)) == (0, 0, bytes(8))


def test_a_transmit_period_of_0_is_never_sent_and_never_divides():
    """tx_period 0 means car_fw_step never sends the frame (a slot computed from it would divide by zero)."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=1)
    gyro = cfirmware.TX_FRAMES.index("IMU_GYRO")
    fw.c_config.tx_period[gyro] = 0
    assert fw.lib.car_fw_init(fw.state_buf, ctypes.byref(fw.c_config), 0, fw.host) == 0
    ids = []
    for ms in range(1, 101):
        fw.lib.car_host_set_time(fw.host, ms * 1000)
        fw.lib.car_fw_step(fw.state_buf)
        ids += [m.arbitration_id for m in _sent(fw)]
    assert CODEC.spec("IMU_GYRO").frame_id not in ids
    assert ids.count(CODEC.spec("IMU_ACCEL").frame_id) == 100 and ids.count(CODEC.spec("CAR_STATUS").frame_id) == 10


def test_step_sends_the_hal_readings():
    """car_fw_step packs what the HAL read this tick, every field, each frame from its own reading."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=1)
    s = Sensors_t(steer=-1234, battery=400)
    s.accel[:] = [11, -22, 1962]
    s.gyro[:] = [-5, 6, -7]
    s.wheel_speed[:] = [100, 101, -102, 103]
    fw.lib.car_host_set_sensors(fw.host, ctypes.byref(s))
    got = {}
    for ms in range(1, 101):
        fw.lib.car_host_set_time(fw.host, ms * 1000)
        fw.lib.car_fw_step(fw.state_buf)
        for m in _sent(fw):
            d = CODEC.decode(m)
            got[d.name] = d.values
    def raw(name, sig):
        return round(got[name][sig] / CODEC.db.get_message_by_name(name).get_signal_by_name(sig).scale)
    assert [raw("IMU_ACCEL", f"accel_{a}_mps2") for a in "xyz"] == [11, -22, 1962]
    assert [raw("IMU_GYRO", f"gyro_{a}_radps") for a in "xyz"] == [-5, 6, -7]
    assert [raw("WHEEL_SPEED", f"wheel_speed_{w}_radps") for w in ("fl", "fr", "rl", "rr")] == [100, 101, -102, 103]
    assert raw("STEER_MEAS", "steer_angle_rad") == -1234 and raw("CAR_STATUS", "battery_V") == 400


@pytest.mark.parametrize("version, check", [((16, 0, 0), -5), ((0, 64, 0), -5), ((0, 0, 64), -5),
                                            ((15, 63, 63), 0), ((0, 0, 0), 0)])
def test_each_version_bound_alone(version, check):
    """Each of major, minor and patch is checked on its own (one bad part is enough)."""
    config = cfirmware.c_config(FirmwareConfig(), CODEC)
    config.version[:] = list(version)
    assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) == check


@pytest.mark.parametrize("field, low, high", [("error_leak_frames", 17, 96), ("error_leak_budget", 2, 16),
                                              ("error_window", 4, 100), ("max_delta_counter", 1, 3)])
def test_the_bounds_themselves_are_allowed(field, low, high):
    config = cfirmware.c_config(FirmwareConfig(error_budget=1), CODEC)
    for value in (low, high):
        setattr(config, field, value)
        assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) == 0, (field, value)


@pytest.mark.parametrize("field", ["drive_timeout", "heartbeat_timeout"])
def test_every_timeout_must_be_set(field):
    config = cfirmware.c_config(FirmwareConfig(), CODEC)
    setattr(config, field, 0)
    assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) == -1


def test_the_session_token_is_never_0_nor_the_old_one():
    """The core draws again while the random source yields 0 or the current token."""
    lib = cfirmware.library()
    host = ctypes.create_string_buffer(lib.car_host_sizeof())
    buf = ctypes.create_string_buffer(lib.car_fw_sizeof())
    lib.car_host_init(host)
    for value in (0, 0, 777, 777, 0, 778):
        lib.car_host_push_random(host, value)
    config = cfirmware.c_config(FirmwareConfig(), CODEC)
    assert lib.car_fw_init(buf, ctypes.byref(config), 0, host) == 0
    assert lib.car_fw_token(buf) == 777
    lib.car_fw_update(buf, 10**6, ctypes.byref(cfirmware.Demand_t()))  # BOOT -> DISARMED: a new token
    assert lib.car_fw_state(buf) == int(CarState.DISARMED) and lib.car_fw_token(buf) == 778
    assert lib.car_host_random_starved(host) == 0


def test_a_heartbeat_out_of_range_requesting_estop_is_not_acted_on():
    """A frame that failed its range check (here rig_state 4 with estop 1, CRC good) is counted, never acted on."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=2)
    tx = Transmitter(CODEC)
    _armed(fw, tx)
    bad = tx.message("RIG_HEARTBEAT", {"rig_state": 0, "estop": 1})
    data = bytearray(bad.data)
    data[1] = (data[1] & 0x8F) | (4 << 4)  # rig_state (bits 12..14) = 4, out of [0|3]; estop (bit 15) stays 1
    bad.data = e2e.apply_crc(bytes(data), CODEC.spec("RIG_HEARTBEAT").data_id)
    fault = fw.receive_frame(cfirmware.to_c_frame(bad), 31 * 1000)
    assert fault is not None and fault.name == "OUT_OF_RANGE"
    assert fw.state == CarState.ARMED


@pytest.mark.parametrize("name, values", [("RIG_HEARTBEAT", {"rig_state": 2, "estop": 1}),
                                          ("RIG_COMMAND", {"command": int(RigCommand.ESTOP), "session_token": 1}),
                                          ("RIG_COMMAND", {"command": int(RigCommand.DISARM), "session_token": 1})])
def test_a_frame_with_a_bad_crc_is_not_acted_on(name, values):
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=2)
    tx = Transmitter(CODEC)
    _armed(fw, tx)
    msg = tx.message(name, values)
    msg.data = bytearray([msg.data[0] ^ 0x5A]) + bytearray(msg.data[1:])
    assert fw.receive_frame(cfirmware.to_c_frame(msg), 31 * 1000).name == "BAD_CRC"
    assert fw.state == CarState.ARMED


def _status(fw: CFirmware, t: int) -> dict:
    return CODEC.decode(fw.frame_raw("CAR_STATUS", t)).values


def test_the_rejected_frame_flag_reports_each_rejection_once():
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=3)
    tx = Transmitter(CODEC)
    assert _status(fw, 1000)["fault_frame_rejected"] == 0
    msg = tx.message("BRAKE_CMD", {**FULL, "challenge": fw.challenge})
    msg.data = bytearray([msg.data[0] ^ 1]) + bytearray(msg.data[1:])
    fw.receive(msg, 0.002)
    assert _status(fw, 3000)["fault_frame_rejected"] == 1
    assert _status(fw, 4000)["fault_frame_rejected"] == 0  # reported: clear until the next rejection
    fw.receive(can_message(0x7FF), 0.005)  # an unknown ID counts as rejected too
    assert _status(fw, 6000)["fault_frame_rejected"] == 1 and fw.rx.totals().unknown_id == 1


def can_message(frame_id: int) -> can.Message:
    return can.Message(arbitration_id=frame_id, is_extended_id=False, data=bytes(2))


def test_counts_are_kept_per_frame_and_diag_sums_them():
    """Each frame's counters move only for that frame, as in the reference; CAR_DIAG sums them in three groups."""
    config = FirmwareConfig(boot_time_s=0.0)
    fw, py = CFirmware(config, token_seed=4), Firmware(config, CODEC, token_seed=4)
    tx = Transmitter(CODEC)
    t = [0.001]

    def feed(name, values, corrupt=None):
        msg = tx.message(name, values)
        if corrupt == "crc":
            msg.data = bytearray([msg.data[0] ^ 1]) + bytearray(msg.data[1:])
        elif corrupt == "dlc":
            msg.data, msg.dlc = bytearray(msg.data[:-1]), msg.dlc - 1
        for car in (fw, py):
            car.receive(msg, t[0])
        t[0] += 0.001
        return msg

    beat = {"rig_state": 1, "estop": 0}
    assert fw.challenge == py.challenge  # one seed: both cores draw the same challenge
    brake = {**FULL, "challenge": fw.challenge}
    feed("BRAKE_CMD", brake, "crc")
    for _ in range(2):
        feed("DRIVE_CMD", {"steer_cmd_rad": 0.1, "throttle": 0.0}, "dlc")
    last = feed("RIG_HEARTBEAT", beat)
    for car in (fw, py):
        car.receive(last, t[0])  # repeated counter
    for _ in range(3):
        feed("RIG_HEARTBEAT", beat)
        feed("BRAKE_CMD", brake)
    for name in cfirmware.RX_FRAMES:
        assert fw.rx.counts(name) == py.rx.status(name, t[0]).counts, name
    assert fw.rx.counts("BRAKE_CMD").bad_crc == 1 and fw.rx.counts("DRIVE_CMD").wrong_length == 2
    assert fw.rx.counts("RIG_HEARTBEAT").counter_repeated == 1
    assert fw.rx.counts("RIG_COMMAND") == cfirmware.RxCounts()
    diag = CODEC.decode(fw.frame_raw("CAR_DIAG", 20000)).values
    not_valid = fw.rx.totals().not_valid
    assert (diag["rejected_crc"], diag["rejected_counter"], diag["rejected_other"]) == (1, 1, 2 + not_valid)
    assert (diag["fw_major"], diag["fw_minor"], diag["fw_patch"]) == tuple(config.version)


@pytest.mark.parametrize("field, value, code", [("brake_timeout", 0, -1), ("max_delta_counter", 4, -2),
                                                ("error_window", 3, -3), ("error_budget", 10, -4),
                                                ("error_leak_frames", 97, -6), ("error_leak_budget", 1, -7)])
def test_config_check_names_the_first_bad_setting(field, value, code):
    """car_fw_config_check's code names the setting (car_fw.h): -1 timeouts .. -7 error_leak_budget."""
    config = cfirmware.c_config(FirmwareConfig(), CODEC)
    setattr(config, field, value)
    assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) == code


def test_the_first_tick_counts_from_the_start_time():
    """car_fw_step extends the HAL clock from the time car_fw_init was given: booted at HAL 10 s with a 50 ms boot
    time, the car is still in BOOT 1 ms later and DISARMED 50 ms later (a clock extended from 0 would jump 10 s)."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.050), token_seed=1, start_s=10.0)
    for ms, state in ((1, CarState.BOOT), (49, CarState.BOOT), (51, CarState.DISARMED)):
        fw.lib.car_host_set_time(fw.host, 10_000_000 + ms * 1000)
        fw.lib.car_fw_step(fw.state_buf)
        assert fw.state == state, ms


def test_init_starts_from_a_clean_state():
    """car_fw_init on a state already used (a restart without a reset) forgets every count, latch and frame."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=2)
    tx = Transmitter(CODEC)
    _armed(fw, tx)
    msg = tx.message("BRAKE_CMD", {**FULL, "challenge": fw.challenge})
    msg.data = bytearray([msg.data[0] ^ 1]) + bytearray(msg.data[1:])
    fw.receive(msg, 0.031)
    assert fw.lib.car_fw_init(fw.state_buf, ctypes.byref(fw.c_config), 40_000, fw.host) == 0
    assert fw.state == CarState.BOOT and fw.rx.totals() == cfirmware.RxCounts()
    assert fw.rx.state("BRAKE_CMD").name == "NODATA" and fw.brake_score == 0 and fw.latched_bits == 0


def test_fw_ident_reports_the_version_and_source_hash_once_a_second():
    """FW_IDENT (car.dbc, 1 Hz) carries the build identity: the version (firmware_proto/c/VERSION) and the
    source hash the board build puts in the settings; car_fw_step sends it at its period."""
    config = FirmwareConfig(boot_time_s=0.0, version=(3, 45, 6), source_hash=0x89ABCDEF)
    fw = CFirmware(config, token_seed=1)
    ident = CODEC.spec("FW_IDENT")
    sent = []
    for ms in range(1, 2501):
        fw.lib.car_host_set_time(fw.host, ms * 1000)
        fw.lib.car_fw_step(fw.state_buf)
        sent += [(ms, m) for m in _sent(fw) if m.arbitration_id == ident.frame_id]
    assert [ms for ms, _ in sent] == [1000, 2000]
    values = [CODEC.decode(m) for _, m in sent]
    assert [d.counter for d in values] == [0, 1]
    assert {k: int(v) for k, v in values[0].values.items()} == {"fw_major": 3, "fw_minor": 45, "fw_patch": 6,
                                                                "source_hash": 0x89ABCDEF}
    py = Firmware(config, CODEC)
    assert bytes(Transmitter(CODEC).message("FW_IDENT", py.ident_values()).data) == bytes(sent[0][1].data)


def test_frames_without_a_tx_slot_are_counted():
    """car_fw_step counts each frame the HAL could not queue (car_fw_send_errors), and only those."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=1)
    for ms in range(1, 51):  # the host's 256-slot queue drained every tick: every frame fits
        fw.lib.car_host_set_time(fw.host, ms * 1000)
        fw.lib.car_fw_step(fw.state_buf)
        _sent(fw)
    assert fw.lib.car_fw_send_errors(fw.state_buf) == 0
    for ms in range(51, 251):  # never drained: the queue fills, the rest are counted
        fw.lib.car_host_set_time(fw.host, ms * 1000)
        fw.lib.car_fw_step(fw.state_buf)
    queued = len(_sent(fw))
    due = 200 * 2 + 40 * 2 + 20 + 2  # IMU_ACCEL, IMU_GYRO every 1 ms, WHEEL_SPEED, STEER_MEAS every 5, STATUS 10, DIAG 100
    assert queued == 256 and fw.lib.car_fw_send_errors(fw.state_buf) == due - 256


def test_a_late_tick_sends_each_frame_once_in_its_period_slot():
    """After a tick exactly one period late and after a longer stall, car_fw_step's next due time is the first
    multiple of the period after now: CAR_STATUS (10 ms) at 10, 20, 30, then 50 (late by exactly its period) and 60,
    then 85 (a 25 ms stall) and 90, never twice in one slot (kills the next-due time's `+ 1u` set to `+ 0u` and
    the late-step rule `<` set to `<=`, each of which sends the frame again on the tick after the late one)."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=1)
    status = CODEC.spec("CAR_STATUS").frame_id
    sent = []
    for ms in [*range(1, 31), *range(50, 61), *range(85, 91)]:
        fw.lib.car_host_set_time(fw.host, ms * 1000)
        fw.lib.car_fw_step(fw.state_buf)
        sent += [ms for m in _sent(fw) if m.arbitration_id == status]
    assert sent == [10, 20, 30, 50, 60, 85, 90]


@pytest.mark.parametrize("core", ["python", "c"])
def test_a_challenge_drawn_exactly_one_period_late_restarts_the_period_from_then(core):
    """The first update 8 ms after start (its 4 ms challenge due at 4 ms: exactly one period late) draws once and
    the next challenge is due 4 ms later, at 12 ms, not at once (kills rotate_challenge's late-step rule `<` set to
    `<=`, which would draw again at 9 ms); both cores alike."""
    config = FirmwareConfig()
    fw = CFirmware(config, token_seed=3) if core == "c" else Firmware(config, CODEC, token_seed=3)
    changes, last = [], fw.challenge
    for ms in range(8, 21):
        fw.update(ms / 1000)
        if fw.challenge != last:
            changes.append(ms)
            last = fw.challenge
    assert changes == [8, 12, 16, 20]


@pytest.mark.parametrize("core", ["python", "c"])
@pytest.mark.parametrize("echo", ["current", "previous"])
def test_an_echo_of_the_previous_challenge_feeds_the_watchdog_as_of_its_superseding(core, echo):
    """A BRAKE_CMD that arrives 2 ms after the car drew a new challenge (at 4 ms) and echoes the one before is new
    valid data, but fresh only as of 4 ms: its watchdog (20 ms) runs out after 24 ms; one echoing the current
    challenge at the same moment is fresh until 26 ms (e2e.Challenge.fresh_as_of; kills a deleted or inverted
    rule in car_fw.c's receive check and a rotation that does not note its time)."""
    config = FirmwareConfig(boot_time_s=0.0)
    fw = CFirmware(config, token_seed=4) if core == "c" else Firmware(config, CODEC, token_seed=4)
    tx = Transmitter(CODEC)
    for ms in (1, 2, 3):
        fw.receive(tx.message("BRAKE_CMD", {**FULL, "challenge": fw.challenge}), ms / 1000)
        fw.update(ms / 1000)
    old = fw.challenge
    fw.update(0.004)
    assert fw.challenge != old  # drawn at 4 ms
    fw.update(0.005)
    result = fw.receive(tx.message("BRAKE_CMD", {**FULL, "challenge": old if echo == "previous" else fw.challenge}),
                        0.006)
    assert (result.fault if core == "python" else result) is None  # new valid data either way
    until_s = 0.024 if echo == "previous" else 0.026
    assert not fw.rx.timed_out("BRAKE_CMD", until_s - 0.0001) and fw.rx.timed_out("BRAKE_CMD", until_s + 0.0001)


# ---- the steering servo's map and the ESC's travel: from the settings, both cores alike ----------------------

SERVO_MAP = FirmwareConfig(boot_time_s=0.0, servo_angle_points_rad=(-0.42, -0.1, 0.0, 0.2, 0.45),
                           servo_command_points=(-1.0, -0.3, 0.05, 0.5, 1.0), servo_neutral_us=1520,
                           servo_travel_us=479, esc_neutral_us=1490, esc_travel_us=401)
# odd travels, prime to 1000: over the sweep's commands the offsets (command x travel / 1000) take every
# remainder, the rounding's edges (.499, .5, .501) included


def _armed_core(core: str, config: FirmwareConfig):
    """Either core, armed at 10 ms by live frames every 1 ms (the same frames and times for both)."""
    fw = CFirmware(config, token_seed=6) if core == "c" else Firmware(config, CODEC, token_seed=6)
    tx = Transmitter(CODEC)
    for ms in range(1, 21):
        t = ms / 1000
        _live(fw, tx, t, 0.0, 0.0)
        if ms == 10:
            fw.receive(tx.message("RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": fw.token}), t)
        fw.update(t)
    assert fw.state == CarState.ARMED
    return fw, tx


def _live(fw, tx: Transmitter, t: float, steer_rad: float, throttle: float) -> None:
    for name, values in (("BRAKE_CMD", {**dict.fromkeys(FULL, 0.0), "challenge": fw.challenge}),
                         ("DRIVE_CMD", {"steer_cmd_rad": steer_rad, "throttle": throttle}),
                         ("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0})):
        fw.receive(tx.message(name, values), t)


def _pulses_over_a_sweep(core: str, config: FirmwareConfig) -> list[tuple[float, float, int, int]]:
    fw, tx = _armed_core(core, config)
    out = []
    for k in range(2001):  # steer -0.6..0.6 rad (past both locks) in 0.6 mrad steps, throttle -1..1 in 0.001
        steer, throttle = round(-0.6 + 0.0006 * k, 4), round(-1.0 + 0.001 * k, 3)
        t = 0.021 + k / 1000
        _live(fw, tx, t, steer, throttle)
        d = fw.update(t)
        out.append((steer, throttle, d.servo_pulse_us, d.esc_pulse_us))
    assert fw.state == CarState.ARMED
    return out


def test_the_servo_and_esc_pulses_come_from_the_settings_and_both_cores_agree():
    """A non-linear servo map with trim (0.05 of travel at 0 rad), an asymmetric lock (-0.42 / +0.45 rad) and its
    own neutral and travel, an ESC with its own: the C core's pulses equal the reference's bit for bit over a sweep
    of steer -0.6..0.6 rad and throttle -1..1 (every raw throttle), and follow the map (within 1 us of its
    real-valued interpolation), held at the lock beyond it; the ESC's rounds half away from zero."""
    python, c = _pulses_over_a_sweep("python", SERVO_MAP), _pulses_over_a_sweep("c", SERVO_MAP)
    assert c == python
    for steer, throttle, servo_us, esc_us in c:
        clamped = min(max(steer, -0.42), 0.45)
        command = float(np.interp(clamped, SERVO_MAP.servo_angle_points_rad, SERVO_MAP.servo_command_points))
        assert abs(servo_us - (1520 + 479 * command)) <= 1.0, (steer, servo_us)
        exact = Fraction(round(throttle * 1000) * 401, 1000)
        assert esc_us == 1490 + (math.floor(exact + Fraction(1, 2)) if exact >= 0 else -math.floor(-exact + Fraction(1, 2)))
    assert c[0][2] == 1520 - 479 and c[-1][2] == 1520 + 479  # the locks
    assert (c[0][3], c[-1][3]) == (1089, 1891)


@pytest.mark.parametrize("core", ["python", "c"])
def test_not_armed_the_servo_holds_the_road_wheels_straight_and_the_esc_neutral(core):
    """Outside ARMED the servo's pulse is the map's command at 0 rad (the trim), not its neutral; the ESC's is
    neutral."""
    fw = CFirmware(SERVO_MAP, token_seed=1) if core == "c" else Firmware(SERVO_MAP, CODEC, token_seed=1)
    d = fw.update(0.001)
    assert (d.servo_pulse_us, d.esc_pulse_us) == (1520 + 24, 1490)  # 0.05 x 479 us = 23.95


def test_step_drives_the_hal_with_the_settings_pulses():
    """car_fw_step hands the HAL the pulses (car_hal_steer_drive): what a board writes to its timer."""
    fw, tx = _armed_core("c", SERVO_MAP)
    _live(fw, tx, 0.0215, 0.2, 0.5)
    fw.lib.car_host_set_time(fw.host, 21500)
    fw.lib.car_fw_step(fw.state_buf)
    brake = (ctypes.c_uint16 * 4)()
    servo_us, esc_us = ctypes.c_uint16(), ctypes.c_uint16()
    fw.lib.car_host_outputs(fw.host, brake, ctypes.byref(servo_us), ctypes.byref(esc_us))
    assert (servo_us.value, esc_us.value) == (1520 + 240, 1490 + 201)  # 239.5 and 200.5 us, away from 0


@pytest.mark.parametrize("changes, says", [
    ({"servo_angle_points_rad": (-0.6, 0.6), "servo_command_points": (-1.0, 0.0, 1.0)}, "as many points"),
    ({"servo_angle_points_rad": (0.1,), "servo_command_points": (0.0,)}, "as many points"),
    ({"servo_angle_points_rad": tuple(k / 10 - 0.45 for k in range(9)), "servo_command_points": tuple(
        k / 4 - 1 for k in range(9))}, "2..8"),
    ({"servo_angle_points_rad": (-1.3, 0.6), "servo_command_points": (-1.0, 1.0)}, r"within \+-1.2 rad"),
    ({"servo_angle_points_rad": (-0.6, -0.6, 0.6)}, "increasing"),
    ({"servo_command_points": (-1.0, 0.5, 0.4)}, "not decreasing"),
    ({"servo_command_points": (-1.1, 0.0, 1.0)}, "within -1..1"),
    ({"servo_neutral_us": 2100}, "servo_neutral_us"),
    ({"servo_travel_us": 50}, "servo_travel_us"),
    ({"esc_neutral_us": 1900, "esc_travel_us": 700}, r"neutral \+- travel within 500..2500 us"),
    ({"esc_neutral_us": 1500.5}, "esc_neutral_us"),
])
def test_a_servo_map_or_pulse_out_of_bounds_is_refused_in_one_line(changes, says):
    from rollover.settings import ConfigError
    base = dict(servo_angle_points_rad=(-0.6, 0.0, 0.6), servo_command_points=(-1.0, 0.0, 1.0))
    with pytest.raises(ConfigError, match=says) as info:
        FirmwareConfig(**{**base, **changes})
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("changes, code", [
    ({"servo_points": 1}, -9), ({"servo_points": 9}, -9), ({"servo_points": 2}, 0),
    ({"servo_points": 8, "servo_angle_raw": [-7000 + 2000 * k for k in range(8)], "servo_command": [
        -1000 + 250 * k for k in range(8)]}, 0),
    ({("servo_angle_raw", 0): -12001}, -9), ({("servo_angle_raw", 2): 12001}, -9),
    ({("servo_angle_raw", 1): -5991}, -9),  # 9 raw (0.9 mrad) above the point before it
    ({("servo_angle_raw", 1): -5990}, 0),
    ({("servo_command", 0): -1001}, -9), ({("servo_command", 2): 1001}, -9), ({("servo_command", 1): -1000}, 0),
    ({("servo_command", 1): 1001}, -9), ({("servo_command", 2): -1}, -9),
    ({"servo_neutral_us": 999}, -10), ({"servo_neutral_us": 2001}, -10),
    ({"servo_travel_us": 99}, -10), ({"servo_travel_us": 1001}, -10),
    ({"esc_neutral_us": 999}, -10), ({"esc_travel_us": 1001}, -10),
    ({"esc_neutral_us": 1000, "esc_travel_us": 501}, -10), ({"esc_neutral_us": 2000, "esc_travel_us": 501}, -10),
    ({"servo_neutral_us": 1000, "servo_travel_us": 500}, 0), ({"servo_neutral_us": 2000, "servo_travel_us": 500}, 0),
    ({"esc_neutral_us": 1500, "esc_travel_us": 1000}, 0), ({"esc_travel_us": 100}, 0),
])
def test_the_c_settings_check_bounds_the_servo_map_and_the_pulses(changes, code):
    """car_fw_config_check -9 (the servo map) and -10 (a pulse), each bound on its own, the bounds themselves
    allowed (a board's own settings table is checked as the reference checks FirmwareConfig)."""
    config = cfirmware.c_config(FirmwareConfig(), CODEC)
    for field, value in changes.items():
        if isinstance(field, tuple):
            getattr(config, field[0])[field[1]] = value
        elif isinstance(value, list):
            getattr(config, field)[:] = value
        else:
            setattr(config, field, value)
    assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) == code


def test_the_firmware_servo_map_is_the_car_files_turned_round():
    """firmware_proto.actuators.servo_map_settings: the car file's [steering] calibration (command -> angle) as the
    firmware's map (angle -> command); without one, linear to the lock; a map the firmware cannot hold refused."""
    import dataclasses

    import sim
    from firmware_proto.actuators import servo_map_settings
    from rollover.settings import ConfigError
    steering = sim.load_preset("scale10").steering
    assert servo_map_settings(steering) == {"servo_angle_points_rad": (-0.6, 0.0, 0.6),
                                            "servo_command_points": (-1.0, 0.0, 1.0)}
    measured = dataclasses.replace(steering, servo_command_points=(-1.0, 0.0, 1.0),
                                   servo_road_wheel_angle_points_rad=(-0.40, 0.02, 0.44))
    config = FirmwareConfig(**servo_map_settings(measured))
    fw = Firmware(config, CODEC, token_seed=1)
    # straight road wheels need the command at which the servo holds 0 rad: -0.02 / 0.42 of the left half
    assert fw.update(0.001).servo_pulse_us == 1500 - round(500 * 0.02 / 0.42)
    flat = dataclasses.replace(steering, servo_command_points=(-1.0, -0.1, 0.1, 1.0),
                               servo_road_wheel_angle_points_rad=(-0.5, 0.0, 0.0, 0.5))
    with pytest.raises(ConfigError, match="servo_road_wheel_angle_points_rad"):
        servo_map_settings(flat)


@pytest.mark.parametrize("core", ["python", "c"])
@pytest.mark.parametrize("wheel", ["fl", "fr", "rl", "rr", None])
def test_clear_leaves_estop_only_with_every_wheels_brake_released(core, wheel):
    """In E-stop with the car at rest, a CLEAR with the current token is refused while the newest BRAKE_CMD demands
    any one wheel's brake (each wheel alone: kills a `||` of the four duties set to `&&`) and leaves E-stop when all
    four are released; both cores alike."""
    config = FirmwareConfig(boot_time_s=0.0)
    fw = CFirmware(config, token_seed=7) if core == "c" else Firmware(config, CODEC, token_seed=7)
    tx = Transmitter(CODEC)
    still = {f"wheel_speed_{w}_radps": 0.0 for w in ("fl", "fr", "rl", "rr")}
    for ms in range(1, 6):
        _live(fw, tx, ms / 1000, 0.0, 0.0)
        fw.update(ms / 1000)
    fw.receive(tx.message("RIG_COMMAND", {"command": int(RigCommand.ESTOP), "session_token": 0}), 0.006)
    assert fw.state == CarState.ESTOP
    duties = {**dict.fromkeys(FULL, 0.0), **({f"brake_duty_{wheel}": 0.3} if wheel else {})}
    for ms in range(7, 12):
        t = ms / 1000
        fw.receive(tx.message("BRAKE_CMD", {**duties, "challenge": fw.challenge}), t)
        fw.receive(tx.message("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0}), t)
        fw.receive(tx.message("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0}), t)
        if core == "c":
            fw.frame("WHEEL_SPEED", t, still)
        else:
            fw.sensor_values("WHEEL_SPEED", still)
        fw.update(t)
    fw.receive(tx.message("RIG_COMMAND", {"command": int(RigCommand.CLEAR), "session_token": fw.token}), 0.012)
    if wheel is None:
        assert fw.state == CarState.DISARMED and fw.clear_refused == ""
    else:
        assert fw.state == CarState.ESTOP and "brake" in fw.clear_refused


@pytest.mark.parametrize("core", ["python", "c"])
def test_the_event_frames_validity_follows_its_latest_frame(core):
    """RIG_COMMAND (an event frame: no window, no timeout) is valid while its latest frame was ok: after a good
    one, not after a corrupt or a repeated one, again after the next good one (kills car_fw_rx_valid's status
    test inverted and rx_check's accepted status not noted); both cores alike."""
    fw = CFirmware(token_seed=8) if core == "c" else Firmware(FirmwareConfig(), CODEC, token_seed=8)
    tx = Transmitter(CODEC)
    command = {"command": int(RigCommand.DISARM), "session_token": 1}
    seen = []
    good = tx.message("RIG_COMMAND", command)
    fw.receive(good, 0.001)
    seen.append(fw.rx.valid("RIG_COMMAND", 0.001))
    fw.receive(good, 0.002)  # repeated
    seen.append(fw.rx.valid("RIG_COMMAND", 0.002))
    fw.receive(tx.message("RIG_COMMAND", command), 0.003)
    seen.append(fw.rx.valid("RIG_COMMAND", 0.003))
    bad = tx.message("RIG_COMMAND", command)
    bad.data = bytearray([bad.data[0] ^ 1]) + bytearray(bad.data[1:])
    fw.receive(bad, 0.004)  # corrupt
    seen.append(fw.rx.valid("RIG_COMMAND", 0.004))
    fw.receive(tx.message("RIG_COMMAND", command), 0.005)
    seen.append(fw.rx.valid("RIG_COMMAND", 0.005))
    assert seen == [True, False, True, False, True]


@pytest.mark.parametrize("core", ["python", "c"])
@pytest.mark.parametrize("tick_us, ok", [(500, True), (499, False), (2000, True), (2001, False)])
def test_the_first_clock_window_is_16_ticks_after_the_first_step(core, tick_us, ok):
    """The first step starts the clock check's first window; 16 steps later the clock must have advanced half to
    twice 16 nominal ticks: at exactly half (500 us a tick) and twice (2000 us) it is right, just beyond wrong
    (kills a first window counted from 1, which ends a tick early and judges 500 us a tick too slow)."""
    config = FirmwareConfig()
    fw = CFirmware(config, token_seed=1) if core == "c" else Firmware(config, CODEC, token_seed=1)
    for k in range(17):
        fw.step(k * tick_us * 1e-6)
    assert fw.clock_ok == ok
