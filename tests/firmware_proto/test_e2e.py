"""CRC and counter protection, and the decoder's refusal of hand-made bad frames."""
from __future__ import annotations

import can
import pytest
from hypothesis import given, settings, strategies as st

from firmware_proto import e2e
from firmware_proto.codec import Codec, Fault, FrameError

CODEC = Codec()
BRAKE = {"brake_duty_fl": 0.25, "brake_duty_fr": 0.5, "brake_duty_rl": 0.0, "brake_duty_rr": 1.0, "challenge": 17}
ACCEL = {"accel_x_mps2": 1.0, "accel_y_mps2": -3.5, "accel_z_mps2": 9.81, "challenge": 17}


def _with(msg: can.Message, **changes) -> can.Message:
    fields = dict(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, dlc=msg.dlc,
                  data=bytes(msg.data))
    fields.update(changes)
    return can.Message(**fields)


def _fault(msg: can.Message) -> Fault:
    with pytest.raises(FrameError) as info:
        CODEC.decode(msg)
    return info.value.fault


def test_crc_is_autosar_crc8_with_the_data_id_appended():
    # CRC-8/AUTOSAR check value: "123456789" -> 0xDF; e2e covers bytes 1.. then the data ID.
    assert e2e.crc(b"\x00" + b"12345678", ord("9")) == 0xDF


def test_counter_helpers_wrap_at_16():
    assert e2e.next_counter(15) == 0
    assert e2e.counter_delta(15, 0) == 1
    assert e2e.counter_delta(3, 3) == 0
    assert e2e.counter_delta(3, 5) == 2
    assert e2e.counter(bytes([0xAB, 0xF7])) == 7


def test_short_payloads_and_bad_data_ids_are_refused():
    with pytest.raises(ValueError, match="at least 2 bytes"):
        e2e.crc(b"\x00", 1)
    with pytest.raises(ValueError, match="data ID"):
        e2e.crc(b"\x00\x00", 256)
    assert not e2e.crc_ok(b"\x00", 1)


@pytest.mark.parametrize("name", ["BRAKE_CMD", "IMU_ACCEL", "RIG_COMMAND", "CAR_DIAG"])
def test_every_single_bit_flip_is_detected(name):
    values = {"BRAKE_CMD": BRAKE, "IMU_ACCEL": ACCEL, "RIG_COMMAND": {"command": 1, "session_token": 0xBEEF},
              "CAR_DIAG": {"fw_major": 1, "fw_minor": 2, "fw_patch": 3, "rejected_crc": 4,
                           "rejected_counter": 5, "rejected_other": 6}}[name]
    msg = CODEC.encode(name, values, 9)
    CODEC.decode(msg)
    for bit in range(8 * msg.dlc):
        data = bytearray(msg.data)
        data[bit // 8] ^= 1 << (bit % 8)
        assert _fault(_with(msg, data=bytes(data))) in (Fault.BAD_CRC,), bit


def test_payload_under_another_frames_id_fails_its_crc():
    # IMU_ACCEL, BRAKE_CMD, WHEEL_SPEED and CAR_DIAG are all 8 bytes: only the data ID tells them apart.
    accel = CODEC.encode("IMU_ACCEL", ACCEL, 3)
    for other in ("BRAKE_CMD", "WHEEL_SPEED", "CAR_DIAG"):
        assert _fault(_with(accel, arbitration_id=CODEC.spec(other).frame_id)) is Fault.BAD_CRC


def test_wrong_crc_is_refused_with_a_clear_message():
    msg = CODEC.encode("BRAKE_CMD", BRAKE, 0)
    data = bytearray(msg.data)
    data[0] ^= 0xFF
    with pytest.raises(FrameError, match="BRAKE_CMD: bad_crc: CRC 0x.., expected 0x.."):
        CODEC.decode(_with(msg, data=bytes(data)))


def test_wrong_length_is_refused():
    msg = CODEC.encode("BRAKE_CMD", BRAKE, 0)
    assert _fault(_with(msg, dlc=6, data=bytes(msg.data)[:6])) is Fault.WRONG_LENGTH
    assert _fault(_with(msg, dlc=8, data=bytes(msg.data) + b"\x00")) is Fault.WRONG_LENGTH


def test_unknown_and_extended_ids_are_refused():
    msg = CODEC.encode("BRAKE_CMD", BRAKE, 0)
    assert _fault(_with(msg, arbitration_id=0x7FF)) is Fault.UNKNOWN_ID
    assert _fault(_with(msg, is_extended_id=True)) is Fault.UNKNOWN_ID
    with pytest.raises(FrameError, match="ID 0x7FF: unknown_id"):
        CODEC.decode(_with(msg, arbitration_id=0x7FF))


def test_raw_value_beyond_the_dbc_limit_is_refused_even_with_a_good_crc():
    message = CODEC.db.get_message_by_name("BRAKE_CMD")
    raw = {"crc": 0, "counter": 1, "brake_duty_fl": 1023, "brake_duty_fr": 0, "brake_duty_rl": 0,
           "brake_duty_rr": 0, "challenge": 0}  # 1023 * 0.001 = 1.023 > 1.0
    data = e2e.apply_crc(message.encode(raw, scaling=False, strict=False), CODEC.spec("BRAKE_CMD").data_id)
    bad = can.Message(arbitration_id=message.frame_id, is_extended_id=False, dlc=8, data=data)
    with pytest.raises(FrameError, match="brake_duty_fl = 1.023"):
        CODEC.decode(bad)


def test_a_frame_of_one_id_can_never_pass_as_another():
    """Profile 2's DataIDList idea, per frame: the data ID is the CRC's last input byte. The CRC-8 byte table is a
    permutation, so for the same bytes 1..n two different data IDs always give two different CRCs: a payload
    re-labelled with another ID of the same length fails its CRC, whatever it holds (other lengths fail DLC)."""
    table = e2e.crc8_table()
    assert sorted(table) == list(range(256))
    specs = CODEC.specs
    assert len({s.data_id for s in specs}) == len(specs)
    for a in specs:
        for b in specs:
            if a.name == b.name or a.length != b.length:
                continue
            # the CRCs differ for every register value before the data ID byte: reg ^ id_a != reg ^ id_b
            assert all(table[reg ^ a.data_id] != table[reg ^ b.data_id] for reg in range(256)), (a.name, b.name)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), pair=st.sampled_from(
    [(a.name, b.name) for a in CODEC.specs for b in CODEC.specs if a.name != b.name]))
def test_property_a_payload_under_another_id_is_always_refused(payload, pair):
    a, b = CODEC.spec(pair[0]), CODEC.spec(pair[1])
    data = e2e.apply_crc(payload[:a.length], a.data_id)  # a good frame of a, CRC and all
    msg = can.Message(arbitration_id=b.frame_id, is_extended_id=False, dlc=a.length, data=data)
    assert _fault(msg) in (Fault.BAD_CRC, Fault.WRONG_LENGTH)
