"""The DBC contract: layout rules, round trips of every frame, signal limits, bus load."""
from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

import firmware_proto
from firmware_proto import busload
from firmware_proto.codec import CarState, Codec, RigCommand, RigState, Transmitter, quantise

CODEC = Codec()
DB = CODEC.db
UNIT_SUFFIXES = {"_mps2": "m/s^2", "_radps": "rad/s", "_rad": "rad", "_V": "V"}


def _app_signals(message):
    return [s for s in message.signals if s.name not in ("crc", "counter")]


def test_every_frame_is_standard_protected_and_timed():
    ids = [m.frame_id for m in DB.messages]
    assert len(set(ids)) == len(ids)
    for spec in CODEC.specs:
        assert spec.frame_id <= 0x7FF
        assert 2 <= spec.length <= 8
        assert spec.sender in ("RIG", "CAR")
        assert (spec.period_s is None) != (spec.min_interval_s is None), spec.name
    assert len({s.data_id for s in CODEC.specs}) == len(CODEC.specs)


def test_frames_cover_the_contract():
    names = {s.name for s in CODEC.specs}
    assert {"IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED", "STEER_MEAS", "BRAKE_CMD", "DRIVE_CMD",
            "CAR_STATUS", "CAR_DIAG", "RIG_HEARTBEAT", "RIG_COMMAND"} <= names
    assert CODEC.spec("IMU_ACCEL").period_s == pytest.approx(0.001)
    assert CODEC.spec("IMU_GYRO").period_s == pytest.approx(0.001)
    assert CODEC.spec("BRAKE_CMD").period_s == pytest.approx(0.001)
    assert {s.name for s in CODEC.sent_by("RIG")} == {"BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT", "RIG_COMMAND"}


def test_enums_come_from_the_value_tables():
    assert [s.name for s in CarState] == ["BOOT", "DISARMED", "ARMED", "FAILSAFE", "ESTOP"]
    assert {"ARM", "DISARM", "ESTOP", "CLEAR"} <= {c.name for c in RigCommand}
    assert RigState.IDLE == 0


def test_units_match_signal_names():
    for message in DB.messages:
        for sig in _app_signals(message):
            expected = next((u for suffix, u in UNIT_SUFFIXES.items() if sig.name.endswith(suffix)), None)
            assert (sig.unit or None) == expected, f"{message.name}.{sig.name}: unit {sig.unit!r}"


def test_limits_are_representable_in_the_raw_field():
    for message in DB.messages:
        for sig in message.signals:
            raw_min = -(2 ** (sig.length - 1)) if sig.is_signed else 0
            raw_max = 2 ** (sig.length - 1) - 1 if sig.is_signed else 2 ** sig.length - 1
            for limit in (sig.minimum, sig.maximum):
                raw = (limit - sig.offset) / sig.scale
                assert raw == pytest.approx(round(raw), abs=1e-9), f"{message.name}.{sig.name} {limit}"
                assert raw_min <= round(raw) <= raw_max, f"{message.name}.{sig.name} {limit}"


@pytest.mark.parametrize("name", [s.name for s in CODEC.specs])
def test_round_trip_every_frame(name):
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    message = DB.get_message_by_name(name)
    tx = Transmitter(CODEC)
    for i in range(40):
        if i == 0:
            values = {s.name: s.minimum for s in _app_signals(message)}
        elif i == 1:
            values = {s.name: s.maximum for s in _app_signals(message)}
        else:
            values = {s.name: rng.uniform(s.minimum, s.maximum) for s in _app_signals(message)}
        msg = tx.message(name, values)
        assert msg.arbitration_id == CODEC.spec(name).frame_id and not msg.is_extended_id
        assert msg.dlc == len(msg.data) == CODEC.spec(name).length
        frame = CODEC.decode(msg)
        assert frame.name == name and frame.counter == i % 16
        for sig in _app_signals(message):
            assert frame.values[sig.name] == pytest.approx(values[sig.name], abs=sig.scale / 2 + 1e-9)


@pytest.mark.parametrize("name", [s.name for s in CODEC.specs])
def test_out_of_limit_values_saturate_at_the_dbc_limits(name):
    message = DB.get_message_by_name(name)
    sigs = _app_signals(message)
    high = CODEC.decode(CODEC.encode(name, {s.name: s.maximum + 100 * s.scale + 1e3 for s in sigs}, 0))
    low = CODEC.decode(CODEC.encode(name, {s.name: -math.inf for s in sigs}, 0))
    for sig in sigs:
        assert high.values[sig.name] == pytest.approx(sig.maximum)
        assert low.values[sig.name] == pytest.approx(sig.minimum)


def test_encode_rejects_missing_unknown_and_nan_signals():
    good = {"brake_duty_fl": 0.1, "brake_duty_fr": 0.2, "brake_duty_rl": 0.3, "brake_duty_rr": 0.4, "challenge": 9}
    with pytest.raises(ValueError, match="missing signals \\['brake_duty_rr'\\]"):
        CODEC.encode("BRAKE_CMD", {k: v for k, v in good.items() if k != "brake_duty_rr"}, 0)
    with pytest.raises(ValueError, match="unknown signals \\['bogus'\\]"):
        CODEC.encode("BRAKE_CMD", {**good, "bogus": 1.0}, 0)
    with pytest.raises(ValueError, match="brake_duty_fl is NaN"):
        CODEC.encode("BRAKE_CMD", {**good, "brake_duty_fl": math.nan}, 0)
    with pytest.raises(ValueError, match="counter must be 0..15"):
        CODEC.encode("BRAKE_CMD", good, 16)
    with pytest.raises(KeyError, match="unknown frame 'NOPE'"):
        CODEC.encode("NOPE", good, 0)


def test_quantise_rounds_half_away_from_zero():
    assert quantise(0.0025, 0.005, 0.0) == pytest.approx(0.005)  # Python's round() would give 0
    assert quantise(-0.0025, 0.005, 0.0) == pytest.approx(-0.005)
    assert quantise(0.0024, 0.005, 0.0) == 0.0
    assert CODEC.decode(CODEC.encode("STEER_MEAS", {"steer_angle_rad": 0.00005}, 0)).values[
        "steer_angle_rad"] == pytest.approx(0.0001)


def test_database_loads_from_a_path_and_names_a_missing_file(tmp_path):
    path = tmp_path / "copy.dbc"
    path.write_text(firmware_proto.dbc_text())
    assert [m.name for m in firmware_proto.database(path).messages] == [m.name for m in DB.messages]
    with pytest.raises(FileNotFoundError):
        firmware_proto.database(tmp_path / "missing.dbc")


def test_frame_bits_match_the_worst_case_formula():
    assert busload.frame_bits(8) == 135  # the classic worst case of an 8-byte standard frame
    assert busload.frame_bits(0) == 55
    assert busload.frame_bits(8, worst_case_stuffing=False) == 111
    with pytest.raises(ValueError):
        busload.frame_bits(9)


def test_bus_load_stays_under_half_of_1_mbit():
    load = busload.bus_load(CODEC)
    assert load.bitrate_bps == 1_000_000
    assert 0.30 < load.load < 0.50
    imu = next(f for f in load.frames if f.name == "IMU_ACCEL")
    assert imu.rate_hz == pytest.approx(1000.0) and imu.load == pytest.approx(imu.bits * 1000 / 1e6)
    assert busload.bus_load(CODEC, bitrate_bps=500_000).load == pytest.approx(2 * load.load)
    assert "total" in busload.format_table(load)
