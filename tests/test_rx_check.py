"""Per-frame receive checks: counters, CRC, lengths, unknown IDs, timeouts and validity."""
from __future__ import annotations

import can
import pytest

from firmware_proto.codec import Codec, Fault
from firmware_proto.rx_check import RxChecker

CODEC = Codec()
BRAKE = {"brake_duty_fl": 0.25, "brake_duty_fr": 0.5, "brake_duty_rl": 0.0, "brake_duty_rr": 1.0}
PERIOD = 0.001  # BRAKE_CMD


def brake(counter: int) -> can.Message:
    return CODEC.encode("BRAKE_CMD", BRAKE, counter % 16)


def car_rx(**kwargs) -> RxChecker:
    return RxChecker(CODEC, receiver="CAR", **kwargs)


def feed(rx: RxChecker, counters, t0: float = 0.0):
    return [rx.check(brake(c), t0 + i * PERIOD) for i, c in enumerate(counters)]


def test_tracks_what_the_receiver_receives():
    assert set(car_rx().frames) == {"BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT", "RIG_COMMAND"}
    assert set(RxChecker(CODEC, receiver="RIG").frames) == {
        "IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED", "STEER_MEAS", "CAR_STATUS", "CAR_DIAG"}


def test_in_sequence_frames_are_accepted_and_valid_across_the_wrap():
    rx = car_rx()
    results = feed(rx, range(5, 40))
    assert all(r.ok for r in results)
    assert results[-1].decoded.values["brake_duty_rr"] == pytest.approx(1.0)
    assert rx.valid("BRAKE_CMD", 34 * PERIOD)
    assert rx.status("BRAKE_CMD", 34 * PERIOD).counts.accepted == 35


def test_not_valid_before_any_frame():
    rx = car_rx()
    assert not rx.valid("BRAKE_CMD", 0.0)
    assert rx.fresh("BRAKE_CMD", 0.0) is None and rx.latest("BRAKE_CMD") is None


def test_skipped_counter_is_rejected_then_resynchronised():
    rx = car_rx()
    results = feed(rx, [0, 1, 3, 4, 5])
    assert [r.fault for r in results] == [None, None, Fault.COUNTER_JUMP, None, None]
    assert not results[2].ok and results[2].decoded is None
    assert rx.status("BRAKE_CMD", 0.005).counts.counter_jump == 1


def test_repeated_counter_is_rejected():
    rx = car_rx()
    results = feed(rx, [0, 1, 1])
    assert [r.fault for r in results] == [None, None, Fault.COUNTER_REPEATED]
    assert not rx.valid("BRAKE_CMD", 0.002)
    assert rx.check(brake(2), 0.003).ok and rx.valid("BRAKE_CMD", 0.003)


def test_stuck_counter_makes_the_frame_invalid_until_history_clears():
    rx = RxChecker(CODEC, receiver="CAR", max_errors=3)
    feed(rx, [7] * 6)
    t = 0.006
    assert not rx.valid("BRAKE_CMD", t)
    assert rx.status("BRAKE_CMD", t).counts.counter_repeated == 5
    assert rx.check(brake(8), t).ok  # errors saturate at 3; a good frame takes one off
    assert rx.valid("BRAKE_CMD", t)
    feed(rx, [8, 8], t0=t + PERIOD)  # two more repeats: back to the limit
    assert not rx.valid("BRAKE_CMD", t + 2 * PERIOD)


def test_wrong_crc_is_rejected_counted_and_latest_frame_invalidates():
    rx = car_rx()
    feed(rx, [0, 1])
    bad = brake(2)
    data = bytearray(bad.data)
    data[3] ^= 0x10
    result = rx.check(can.Message(arbitration_id=bad.arbitration_id, is_extended_id=False, dlc=7,
                                  data=bytes(data)), 0.002)
    assert result.fault is Fault.BAD_CRC and result.name == "BRAKE_CMD"
    assert not rx.valid("BRAKE_CMD", 0.002)
    assert rx.check(brake(2), 0.003).ok  # the bad frame did not advance the counter
    assert rx.valid("BRAKE_CMD", 0.003)
    assert rx.totals().bad_crc == 1


def test_wrong_length_unknown_id_and_unexpected_sender_are_counted():
    rx = car_rx()
    msg = brake(0)
    short = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=3, data=bytes(msg.data)[:3])
    assert rx.check(short, 0.0).fault is Fault.WRONG_LENGTH
    unknown = can.Message(arbitration_id=0x555, is_extended_id=False, dlc=2, data=b"\x00\x00")
    assert rx.check(unknown, 0.0).fault is Fault.UNKNOWN_ID
    imu = CODEC.encode("IMU_ACCEL", {"accel_x_mps2": 0, "accel_y_mps2": 0, "accel_z_mps2": 9.8}, 0)
    result = rx.check(imu, 0.0)  # a CAR frame arriving at the car: someone else is sending it
    assert result.fault is Fault.UNKNOWN_ID and "not received by this node" in result.detail
    totals = rx.totals()
    assert (totals.wrong_length, totals.unknown_id, totals.rejected) == (1, 2, 3)


def test_timeout_after_its_periods_then_any_counter_is_accepted():
    rx = car_rx(timeout_periods=10)
    assert rx.timeout_s("BRAKE_CMD") == pytest.approx(0.010)
    feed(rx, [0, 1, 2])
    assert rx.valid("BRAKE_CMD", 0.002 + 0.0099)
    assert not rx.valid("BRAKE_CMD", 0.002 + 0.0101)
    assert rx.status("BRAKE_CMD", 0.013).timed_out
    result = rx.check(brake(9), 0.050)  # counter far from 3: accepted as a fresh start
    assert result.ok and rx.valid("BRAKE_CMD", 0.050)
    assert rx.status("BRAKE_CMD", 0.050).counts.timeouts == 1


def test_timeouts_overridden_and_scaled():
    rx = car_rx(timeouts_s={"BRAKE_CMD": 0.020}, rate_scale=0.1)
    assert rx.timeout_s("BRAKE_CMD") == pytest.approx(0.020)
    assert rx.timeout_s("DRIVE_CMD") == pytest.approx(10 * 0.005 / 0.1)
    assert rx.timeout_s("RIG_COMMAND") is None  # an event frame never times out
    with pytest.raises(ValueError, match="not tracked"):
        car_rx(timeouts_s={"IMU_ACCEL": 0.1})


def test_event_frame_stays_valid_without_repetition():
    rx = car_rx()
    cmd = CODEC.encode("RIG_COMMAND", {"command": 1}, 0)
    assert rx.check(cmd, 0.0).ok
    assert rx.valid("RIG_COMMAND", 100.0)


def test_tolerated_counter_jump_counts_lost_frames():
    rx = car_rx(max_delta_counter=3)
    results = feed(rx, [0, 1, 4, 5, 10])
    assert [r.fault for r in results] == [None, None, None, None, Fault.COUNTER_JUMP]
    assert rx.status("BRAKE_CMD", 0.005).counts.lost == 2


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="max_delta_counter"):
        car_rx(max_delta_counter=16)
    with pytest.raises(KeyError, match="not tracked"):
        car_rx().valid("IMU_ACCEL", 0.0)
