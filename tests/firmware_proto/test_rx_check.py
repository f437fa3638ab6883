"""Per-frame receive checks: the E2E check status, the supervision state machine, timeouts, gaps, validity."""
from __future__ import annotations

import can
import pytest

from firmware_proto import e2e
from firmware_proto.codec import Codec, Fault
from firmware_proto.e2e import SMState, Status, Supervision, SupervisionConfig
from firmware_proto.rx_check import GAP_PERIODS, RxChecker
from rollover.settings import ConfigError

CODEC = Codec()
BRAKE = {"brake_duty_fl": 0.25, "brake_duty_fr": 0.5, "brake_duty_rl": 0.0, "brake_duty_rr": 1.0, "challenge": 17}
PERIOD = 0.001  # BRAKE_CMD
WARM = 3  # frames from NODATA to VALID: one leaves NODATA, min_ok_init = 2 more


def brake(counter: int) -> can.Message:
    return CODEC.encode("BRAKE_CMD", BRAKE, counter % 16)


def car_rx(**kwargs) -> RxChecker:
    return RxChecker(CODEC, receiver="CAR", **kwargs)


def feed(rx: RxChecker, counters, t0: float = 0.0):
    return [rx.check(brake(c), t0 + i * PERIOD) for i, c in enumerate(counters)]


def corrupt(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[3] ^= 0x10
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=msg.dlc, data=bytes(data))


def test_tracks_what_the_receiver_receives():
    assert set(car_rx().frames) == {"BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT", "RIG_COMMAND"}
    assert set(RxChecker(CODEC, receiver="RIG").frames) == {
        "IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED", "STEER_MEAS", "CAR_STATUS", "CAR_DIAG", "FW_IDENT"}


def test_counter_status_is_profile_2_like():
    assert e2e.counter_status(e2e.NO_REFERENCE, 9, 1) is Status.OK
    assert e2e.counter_status(15, 0, 1) is Status.OK
    assert e2e.counter_status(3, 3, 1) is Status.REPEATED
    assert e2e.counter_status(3, 5, 1) is Status.WRONGSEQUENCE
    assert e2e.counter_status(3, 5, 2) is Status.OKSOMELOST
    assert e2e.counter_status(3, 2, 7) is Status.WRONGSEQUENCE  # one back: reordering, delta 15


def test_new_data_only_once_the_supervision_is_valid_then_across_the_wrap():
    rx = car_rx()
    results = feed(rx, range(5, 40))
    assert [r.state for r in results[:WARM]] == [SMState.INIT, SMState.INIT, SMState.VALID]
    assert [r.ok for r in results[:WARM]] == [False, False, True]
    assert results[0].fault is Fault.NOT_VALID and results[0].intact is not None and results[0].decoded is None
    assert all(r.ok and r.status is Status.OK for r in results[WARM - 1:])
    assert results[-1].decoded.values["brake_duty_rr"] == pytest.approx(1.0)
    assert rx.valid("BRAKE_CMD", 34 * PERIOD)
    counts = rx.status("BRAKE_CMD", 34 * PERIOD).counts
    assert (counts.accepted, counts.not_valid) == (35 - WARM + 1, WARM - 1)


def test_not_valid_before_any_frame():
    rx = car_rx()
    assert not rx.valid("BRAKE_CMD", 0.0)
    assert rx.fresh("BRAKE_CMD", 0.0) is None and rx.latest("BRAKE_CMD") is None
    assert rx.status("BRAKE_CMD", 0.0).status is Status.NONEWDATA


def test_skipped_counter_is_wrong_sequence_then_resynchronised():
    rx = car_rx()
    results = feed(rx, [0, 1, 2, 4, 5, 6])
    assert [r.status for r in results] == [Status.OK, Status.OK, Status.OK, Status.WRONGSEQUENCE, Status.OK,
                                           Status.OK]
    assert [r.ok for r in results] == [False, False, True, False, True, True]
    assert rx.status("BRAKE_CMD", 0.006).counts.counter_jump == 1


def test_repeated_counter_is_never_new_data():
    rx = car_rx()
    results = feed(rx, [0, 1, 2, 2])
    assert results[3].fault is Fault.COUNTER_REPEATED and results[3].status is Status.REPEATED
    assert results[3].decoded is None and results[3].intact is not None
    assert rx.valid("BRAKE_CMD", 0.003)  # one error is within the budget: the last new data still stands
    assert rx.check(brake(3), 0.004).ok


def test_finding_a_frame_repeated_every_1ms_never_feeds_the_watchdog():
    """after a timeout, the old checker accepted any counter, a repeat included (every ~21 ms)."""
    rx = car_rx(timeouts_s={"BRAKE_CMD": 0.020})
    feed(rx, range(10))
    last_new = 9 * PERIOD
    repeat = brake(9)
    accepted = [rx.check(repeat, last_new + k * PERIOD).ok for k in range(1, 2700)]
    assert not any(accepted)
    assert rx.latest("BRAKE_CMD").counter == 9 and rx.status("BRAKE_CMD", 2.7).age_s > 2.6
    assert not rx.valid("BRAKE_CMD", last_new + 0.0201)
    status = rx.status("BRAKE_CMD", 2.7)
    assert status.state == SMState.INVALID and status.status is Status.NONEWDATA
    assert status.counts.counter_repeated == 2699 and status.counts.accepted == 8


def test_stuck_counter_drives_the_supervision_invalid_and_back_only_after_clean_frames():
    rx = car_rx()
    feed(rx, range(10))
    results = feed(rx, [9] * 6, t0=0.010)
    assert [r.state for r in results] == [SMState.VALID] * 4 + [SMState.INVALID] * 2  # more than 4 errors in 20
    assert not rx.valid("BRAKE_CMD", 0.016)
    # leaving INVALID needs >= 10 new data and <= 1 error in the window of 20: 19 clean frames after 5 errors
    results = feed(rx, range(10, 40), t0=0.016)
    first_ok = next(i for i, r in enumerate(results) if r.ok)
    assert first_ok == 18 and all(r.ok for r in results[first_ok:])


def test_alternating_two_frame_replay_never_becomes_valid():
    rx = car_rx()
    results = feed(rx, [4, 5] * 200)
    assert not any(r.ok for r in results[10:])
    assert rx.state("BRAKE_CMD") == SMState.INVALID


def test_wrong_crc_is_rejected_counted_and_within_the_budget_keeps_validity():
    rx = car_rx()
    feed(rx, [0, 1, 2])
    result = rx.check(corrupt(brake(3)), 0.003)
    assert result.fault is Fault.BAD_CRC and result.status is Status.ERROR and result.name == "BRAKE_CMD"
    assert rx.valid("BRAKE_CMD", 0.003)
    assert rx.check(brake(3), 0.004).ok  # the bad frame did not advance the counter
    assert rx.totals().bad_crc == 1
    for k in range(5):
        rx.check(corrupt(brake(4)), 0.005 + k * PERIOD)
    assert rx.state("BRAKE_CMD") == SMState.INVALID and not rx.valid("BRAKE_CMD", 0.01)


def test_ninety_percent_bad_crc_is_never_valid():
    rx = car_rx()
    out = []
    for k in range(500):
        msg = brake(k)
        out.append(rx.check(msg if k % 10 == 0 else corrupt(msg), k * PERIOD).ok)
    assert not any(out)


def test_wrong_length_unknown_id_and_unexpected_sender_are_counted():
    rx = car_rx()
    msg = brake(0)
    short = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, dlc=3, data=bytes(msg.data)[:3])
    assert rx.check(short, 0.0).fault is Fault.WRONG_LENGTH
    unknown = can.Message(arbitration_id=0x555, is_extended_id=False, dlc=2, data=b"\x00\x00")
    assert rx.check(unknown, 0.0).fault is Fault.UNKNOWN_ID
    imu = CODEC.encode("IMU_ACCEL", {"accel_x_mps2": 0, "accel_y_mps2": 0, "accel_z_mps2": 9.8, "challenge": 3}, 0)
    result = rx.check(imu, 0.0)  # a CAR frame arriving at the car: someone else is sending it
    assert result.fault is Fault.UNKNOWN_ID and "not received by this node" in result.detail
    for kind in (dict(is_extended_id=True), dict(is_error_frame=True), dict(is_remote_frame=True)):
        odd = can.Message(arbitration_id=msg.arbitration_id, dlc=7, data=bytes(msg.data), **{"is_extended_id": False,
                                                                                             **kind})
        assert rx.check(odd, 0.0).fault is Fault.UNKNOWN_ID
    totals = rx.totals()
    assert (totals.wrong_length, totals.unknown_id, totals.rejected) == (1, 5, 6)


def test_timeout_resets_the_supervision_but_keeps_the_counter_reference():
    rx = car_rx(timeout_periods=10)
    assert rx.timeout_s("BRAKE_CMD") == pytest.approx(0.010)
    feed(rx, [0, 1, 2])
    assert rx.valid("BRAKE_CMD", 0.002 + 0.0099)
    assert not rx.valid("BRAKE_CMD", 0.002 + 0.0101)
    assert rx.status("BRAKE_CMD", 0.013).timed_out
    assert rx.check(brake(2), 0.050).status is Status.REPEATED  # the same counter after the silence: no data
    assert rx.state("BRAKE_CMD") == SMState.NODATA
    results = [rx.check(brake(c), 0.051 + i * PERIOD) for i, c in enumerate([9, 10, 11])]  # a sender restarted
    assert [r.status for r in results] == [Status.WRONGSEQUENCE, Status.OK, Status.OK]
    assert [r.ok for r in results] == [False, False, True]
    status = rx.status("BRAKE_CMD", 0.053)
    assert status.counts.timeouts == 1 and status.valid
    assert status.gaps[0].start_s == pytest.approx(0.002) and status.gaps[0].length_s == pytest.approx(0.051)


def test_gaps_longer_than_the_gap_periods_are_recorded():
    rx = car_rx()
    feed(rx, range(5))
    rx.check(brake(5), 0.004 + GAP_PERIODS * PERIOD * 0.9)  # jitter: no gap
    rx.check(brake(6), 0.004 + GAP_PERIODS * PERIOD * 0.9 + 0.006)
    gaps = rx.status("BRAKE_CMD", 0.02).gaps
    assert len(gaps) == 1 and gaps[0].length_s == pytest.approx(0.006)


def test_timeouts_overridden_and_scaled():
    rx = car_rx(timeouts_s={"BRAKE_CMD": 0.020}, rate_scale=0.1)
    assert rx.timeout_s("BRAKE_CMD") == pytest.approx(0.020)
    assert rx.timeout_s("DRIVE_CMD") == pytest.approx(10 * 0.005 / 0.1)
    assert rx.timeout_s("RIG_COMMAND") is None  # an event frame never times out
    with pytest.raises(ValueError, match="not tracked"):
        car_rx(timeouts_s={"IMU_ACCEL": 0.1})


def test_event_frame_is_ok_unless_error_or_repeated_and_stays_valid():
    rx = car_rx()
    def cmd(c):
        return CODEC.encode("RIG_COMMAND", {"command": 1, "session_token": 7}, c)
    assert rx.check(cmd(0), 0.0).ok
    assert rx.valid("RIG_COMMAND", 100.0)
    assert rx.check(cmd(9), 100.0).ok and rx.check(cmd(9), 100.1).status is Status.REPEATED
    assert not rx.valid("RIG_COMMAND", 100.1)
    assert rx.check(cmd(10), 100.2).ok


def test_tolerated_counter_jump_counts_lost_frames():
    rx = car_rx(max_delta_counter=3)
    results = feed(rx, [0, 1, 2, 5, 6, 11])
    assert [r.status for r in results[2:]] == [Status.OK, Status.OKSOMELOST, Status.OK, Status.WRONGSEQUENCE]
    assert rx.status("BRAKE_CMD", 0.005).counts.lost == 2


def test_supervision_machine_alone():
    sm = Supervision(SupervisionConfig(window_size=4, min_ok_init=2, max_error_valid=1, min_ok_invalid=3,
                                       max_error_invalid=0))
    assert sm.add(Status.REPEATED) == SMState.NODATA and sm.add(Status.ERROR) == SMState.NODATA
    assert [sm.add(s) for s in (Status.OK, Status.OK, Status.OK)] == [SMState.INIT, SMState.INIT, SMState.VALID]
    assert [sm.add(s) for s in (Status.ERROR, Status.REPEATED)] == [SMState.VALID, SMState.INVALID]
    assert [sm.add(Status.OK) for _ in range(4)] == [SMState.INVALID, SMState.INVALID, SMState.INVALID,
                                                     SMState.VALID]
    sm.reset()
    assert sm.state == SMState.NODATA and sm.ok_count == sm.error_count == 0


def test_bad_configuration_is_refused():
    with pytest.raises(ConfigError, match="max_delta_counter"):
        car_rx(max_delta_counter=16)
    with pytest.raises(ConfigError, match="max_error_valid: expected 0..9 .*alternating"):
        SupervisionConfig(window_size=20, max_error_valid=10)
    with pytest.raises(KeyError, match="not tracked"):
        car_rx().valid("IMU_ACCEL", 0.0)
