"""The codec's fast paths (integer packing, table CRC) against its references (cantools, e2e.crc).

Codec.encode/decode pack and unpack signals as integers and compute the CRC from a table (6x and 4x
faster here); encode_reference/decode_reference go through cantools and firmware_proto.e2e. Every frame
of the DBC, random values inside and beyond the limits, random and corrupted payloads: both agree on
the bytes, the values (and their types) and on the fault of every rejected frame."""
import math

import can
import pytest
from hypothesis import given, settings, strategies as st

from firmware_proto import e2e
from firmware_proto.codec import Codec, FrameError, fast_crc

CODEC = Codec()
NAMES = [s.name for s in CODEC.specs]


def values_for(name: str):
    spec = CODEC.spec(name)
    limits = [CODEC.limits(name, s) for s in spec.signals]
    parts = []
    for lo, hi in limits:
        span = hi - lo
        parts.append(st.one_of(st.floats(lo - 0.2 * span - 1, hi + 0.2 * span + 1, allow_nan=False),
                               st.sampled_from([lo, hi, 0.0 if lo <= 0 <= hi else lo, (lo + hi) / 2])))
    return st.tuples(*parts).map(lambda vs: dict(zip(spec.signals, vs)))


def outcome(fn, arg):
    try:
        d = fn(arg)
    except FrameError as exc:
        return ("error", exc.fault, str(exc))
    return ("ok", d.name, d.counter, {k: (type(v), v) for k, v in d.values.items()})


def same_encoding(codec: Codec, name: str, values: dict, counter: int) -> bool:
    a, b = codec.encode(name, values, counter), codec.encode_reference(name, values, counter)
    return (bytes(a.data), a.arbitration_id, a.dlc, a.is_extended_id) == \
        (bytes(b.data), b.arbitration_id, b.dlc, b.is_extended_id)


def brake_cmd_fast(names):
    """BRAKE_CMD's row in the fast subset, the other frames' rows slow (150 examples each: 0.5-1 s a frame)."""
    return [n if n == "BRAKE_CMD" else pytest.param(n, marks=pytest.mark.slow) for n in names]


@pytest.mark.parametrize("name", brake_cmd_fast(NAMES))
@settings(max_examples=150, deadline=None)
@given(data=st.data(), counter=st.integers(0, 15))
def test_fast_encode_matches_cantools(name, data, counter):
    values = data.draw(values_for(name))
    assert same_encoding(CODEC, name, values, counter)


@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(NAMES), payload=st.binary(min_size=0, max_size=9), fix_crc=st.booleans(),
       dlc_delta=st.sampled_from([0, 0, 0, 1, -1]))
def test_fast_decode_matches_cantools_on_any_payload(name, payload, fix_crc, dlc_delta):
    spec = CODEC.spec(name)
    data = bytearray(payload)
    if fix_crc and len(data) >= 2:
        data[0] = e2e.crc(bytes(data), spec.data_id)
    msg = can.Message(arbitration_id=spec.frame_id, data=bytes(data), is_extended_id=False,
                      dlc=max(0, min(8, len(data) + dlc_delta)), check=False)
    assert outcome(CODEC.decode, msg) == outcome(CODEC.decode_reference, msg)


@pytest.mark.parametrize("name", brake_cmd_fast(NAMES))
@settings(max_examples=60, deadline=None)
@given(data=st.data(), counter=st.integers(0, 15))
def test_fast_decode_of_encoded_frames_matches_cantools(name, data, counter):
    msg = CODEC.encode_reference(name, data.draw(values_for(name)), counter)
    fast, ref = outcome(CODEC.decode, msg), outcome(CODEC.decode_reference, msg)
    assert fast == ref and fast[0] == "ok"


@settings(max_examples=500, deadline=None)
@given(payload=st.binary(min_size=2, max_size=8), data_id=st.integers(0, 255))
def test_table_crc_matches_e2e(payload, data_id):
    assert fast_crc(payload, data_id) == e2e.crc(payload, data_id)


def test_the_differential_check_catches_a_wrong_fast_path():
    broken = Codec()
    layout = broken._fast["IMU_GYRO"]
    # a planted fault: the second signal one bit too far (what a wrong start bit in the fast path does)
    layout.app = tuple(s if i != 1 else (s[0], s[1] + 1, *s[2:]) for i, s in enumerate(layout.app))
    values = {"gyro_x_radps": 0.5, "gyro_y_radps": 0.25, "gyro_z_radps": -1.0}
    assert same_encoding(CODEC, "IMU_GYRO", values, 3)
    assert not same_encoding(broken, "IMU_GYRO", values, 3)


def test_nan_and_unknown_signals_keep_their_errors():
    with pytest.raises(ValueError, match="signal gyro_x_radps is NaN"):
        CODEC.encode("IMU_GYRO", {"gyro_x_radps": math.nan, "gyro_y_radps": 0.0, "gyro_z_radps": 0.0}, 0)
    with pytest.raises(ValueError, match="unknown signals"):
        CODEC.encode("IMU_GYRO", {"gyro_x_radps": 0.0, "gyro_y_radps": 0.0, "gyro_q": 0.0}, 0)


RIG_FRAMES = [s.name for s in CODEC.sent_by("RIG")]


@pytest.mark.parametrize("name", brake_cmd_fast(RIG_FRAMES))
@settings(max_examples=60, deadline=None)
@given(data=st.data(), repeats=st.lists(st.booleans(), min_size=1, max_size=20))
def test_frame_writer_gives_codec_encode_bytes_frame_after_frame(name, data, repeats):
    """The transmit hot path (a reused message, packing kept while the values repeat) against
    Codec.encode with the same counters: the same bytes every frame, the counter wrapping at 16."""
    spec = CODEC.spec(name)
    writer = CODEC.writer(name)
    values = data.draw(values_for(name))
    for k, repeat in enumerate(repeats * 2):
        if not repeat:
            values = data.draw(values_for(name))
        msg = writer.write(tuple(values[s] for s in spec.signals))
        want = CODEC.encode(name, values, k % 16)
        assert (bytes(msg.data), msg.arbitration_id, msg.dlc, msg.is_extended_id, msg.timestamp) == \
            (bytes(want.data), want.arbitration_id, want.dlc, False, 0.0)
        msg.timestamp = 1.7e9  # a frames.log line stamps it; the next write clears it for the wire


def test_frame_writer_refuses_nan_and_a_wrong_count_like_encode():
    writer = CODEC.writer("BRAKE_CMD")
    with pytest.raises(ValueError, match="NaN"):
        writer.write((math.nan, 0.0, 0.0, 0.0, 1))
    with pytest.raises(ValueError, match="expected 5 values"):
        writer.write((0.0, 0.0, 0.0, 0.0))
    assert writer.counter == 0  # nothing was sent
