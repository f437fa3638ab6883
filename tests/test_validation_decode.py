"""validation.decode: vectorised DBC decoding equals cantools; E2E drops equal firmware_proto.rx_check's."""
import cantools
import numpy as np
import pytest

import firmware_proto
from firmware_proto import e2e
from firmware_proto.codec import Codec
from firmware_proto.rx_check import RxChecker
from runlog_factory import make_run
from validation.decode import LogDecoder, MessageDecoder, e2e_crc
from validation.logs import read_log

BIG_ENDIAN_DBC = """VERSION ""
BS_:
BU_: A
BO_ 100 MIXED: 8 A
 SG_ be_signed : 7|12@0- (0.5,-3) [-1027|1020] "" A
 SG_ be_unsigned : 27|9@0+ (1,0) [0|511] "" A
 SG_ le_signed : 40|13@1- (0.01,1) [-40|42] "" A
 SG_ le_bit : 63|1@1+ (1,0) [0|1] "" A
"""


def _random_payloads(message, n, rng):
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    data[:, message.length:] = 0
    return data


@pytest.mark.parametrize("db", [firmware_proto.database(), cantools.database.load_string(BIG_ENDIAN_DBC)],
                         ids=["car.dbc", "big-endian"])
def test_vectorised_decoding_equals_cantools(db):
    rng = np.random.default_rng(7)
    for message in db.messages:
        data = _random_payloads(message, 400, rng)
        ours = MessageDecoder(message).decode(data)
        for i in range(data.shape[0]):
            ref = message.decode(bytes(data[i, :message.length]), decode_choices=False)
            for name, value in ref.items():
                assert ours[name][i] == pytest.approx(value, abs=1e-12), (message.name, name)


def test_vectorised_crc_equals_firmware_proto():
    rng = np.random.default_rng(8)
    codec = Codec()
    for spec in codec.specs:
        data = rng.integers(0, 256, (300, 8), dtype=np.uint8)
        ours = e2e_crc(data, spec.length, spec.data_id)
        assert [int(c) for c in ours] == [e2e.crc(bytes(row[:spec.length]), spec.data_id) for row in data]


def test_drops_equal_rx_checker_on_the_same_frames(tmp_path):
    run = make_run(tmp_path / "faulty", seed=5, bad_crc_frames=4, repeated_frames=3)
    log = read_log(run / "frames.log")
    decoded = LogDecoder(firmware_proto.database()).decode(log)
    codec = Codec()
    checker = RxChecker(codec, frames=[s.name for s in codec.specs])
    import can
    for msg in can.LogReader(str(run / "frames.log")):
        checker.check(msg, msg.timestamp)
    for spec in codec.specs:
        if spec.name not in decoded:
            continue
        ours = decoded[spec.name]
        theirs = checker.status(spec.name, 0.0).counts
        assert ours.t_s.size == theirs.accepted, spec.name
        for reason in ("bad_crc", "wrong_length", "out_of_range", "counter_repeated", "counter_jump"):
            assert ours.dropped[reason] == getattr(theirs, reason), (spec.name, reason)
    gyro = decoded["IMU_GYRO"]
    assert gyro.dropped["bad_crc"] == 4 and gyro.dropped["counter_repeated"] == 3
    assert decoded.drop_summary()["total"]["bad_crc"] == 4


def test_a_short_frame_is_dropped_as_wrong_length():
    db = firmware_proto.database()
    codec = Codec(db)
    msg = codec.encode("STEER_MEAS", {"steer_angle_rad": 0.1}, 0)
    from validation.logs import CanLog, FrameArrays
    data = np.zeros((2, 8), np.uint8)
    data[0, :4] = np.frombuffer(bytes(msg.data), np.uint8)
    data[1, :4] = data[0, :4]
    log = CanLog("mem", {0x120: FrameArrays(0x120, np.array([0.0, 0.005]), data, np.array([4, 3], np.uint8),
                                            np.ones(2, bool))}, {})
    out = LogDecoder(db).decode(log)["STEER_MEAS"]
    assert out.dropped["wrong_length"] == 1 and out.t_s.size == 1
    assert out["steer_angle_rad"][0] == pytest.approx(0.1)
