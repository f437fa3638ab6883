"""validation.decode: vectorised DBC decoding equals cantools; E2E drops equal firmware_proto.rx_check's."""
import can
import cantools
import numpy as np
import pytest

import firmware_proto
from firmware_proto import e2e
from firmware_proto.codec import Codec, Fault
from firmware_proto.rx_check import RxChecker
from fault_streams import FAULT_KINDS, fault_stream, write_log
from firmware_proto.e2e import Status
from hypothesis import HealthCheck, given, settings, strategies as st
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
    for msg in can.LogReader(str(run / "frames.log")):
        checker.check(msg, msg.timestamp)
    for spec in codec.specs:
        if spec.name not in decoded:
            continue
        ours = decoded[spec.name]
        theirs = checker.status(spec.name, 0.0).counts
        # the checker has no challenge to compare with: the decoder's stale BRAKE_CMD (sent before the rig's
        # first accepted IMU_ACCEL, echoing 0) are among the checker's accepted ones
        stale = ours.dropped["stale_challenge"]
        assert ours.t_s.size + stale == theirs.accepted, spec.name
        assert stale <= (3 if spec.name == "BRAKE_CMD" else 0), (spec.name, stale)
        for reason in ("bad_crc", "wrong_length", "out_of_range", "counter_repeated", "counter_jump"):
            assert ours.dropped[reason] == getattr(theirs, reason), (spec.name, reason)
    gyro = decoded["IMU_GYRO"]
    assert gyro.dropped["bad_crc"] == 4 and gyro.dropped["counter_repeated"] == 3
    assert decoded.drop_summary()["total"]["bad_crc"] == 4


def test_crc_table_comes_from_the_published_parameters():
    """CRC-8/AUTOSAR: poly 0x2F, init 0xFF, xorout 0xFF, check value 0xDF for "123456789" (AUTOSAR SWS CRC)."""
    data = np.frombuffer(b"\x00" + b"1234567", np.uint8).reshape(1, 8)
    assert int(e2e_crc(data, 8, ord("8"))[0]) == e2e.crc(b"\x00" + b"1234567", ord("8"))
    assert e2e.crc(b"\x00" + b"12345678", ord("9")) == 0xDF  # the profile's own check value
    assert sorted(e2e.crc8_table()) == list(range(256))  # a permutation: see test_e2e's data ID proof


def _stream_vs_log(msgs, tmp_path, name="s"):
    """(per-ID streaming results, DecodedLog, checker) of the same frames through RxChecker and LogDecoder."""
    path = tmp_path / f"{name}.log"
    write_log(msgs, path)
    codec = Codec()
    checker = RxChecker(codec, frames=[s.name for s in codec.specs])
    per_id: dict[str, list] = {}
    for msg in can.LogReader(str(path)):
        result = checker.check(msg, msg.timestamp)
        if result.name is not None and result.fault is not Fault.UNKNOWN_ID:
            per_id.setdefault(result.name, []).append(result)
    return per_id, LogDecoder(firmware_proto.database()).decode(read_log(path)), checker


def _assert_agree(per_id, decoded, checker):
    for name, results in per_id.items():
        ours = decoded[name]
        assert [int(r.status) for r in results] == [int(x) for x in ours.status], name
        assert [r.ok for r in results] == list(ours.accepted), name
        theirs = checker.status(name, 0.0)
        assert ours.t_s.size == theirs.counts.accepted, name
        for reason in ("bad_crc", "wrong_length", "out_of_range", "counter_repeated", "counter_jump", "not_valid"):
            assert ours.dropped[reason] == getattr(theirs.counts, reason), (name, reason)
        assert (ours.lost, ours.timeouts) == (theirs.counts.lost, theirs.counts.timeouts), name
        flat = lambda gaps: [x for g in gaps for x in (g.start_s, g.length_s)]  # noqa: E731
        assert flat(ours.gaps) == pytest.approx(flat(theirs.gaps), abs=1e-9), name
    unknown = sum(decoded.unknown_ids.values()) + sum(decoded.log.skipped[k] for k in
                                                      ("extended_id", "error_frames", "remote_frames"))
    assert unknown == checker.totals().unknown_id


def test_streaming_and_vectorised_receivers_agree_on_every_fault_kind(tmp_path):
    ops = [k for k in FAULT_KINDS for _ in range(6)]
    np.random.default_rng(1).shuffle(ops)
    msgs = fault_stream(ops, seed=11)
    per_id, decoded, checker = _stream_vs_log(msgs, tmp_path)
    _assert_agree(per_id, decoded, checker)
    statuses = {Status(int(x)) for name in per_id for x in decoded[name].status}
    assert statuses >= {Status.OK, Status.REPEATED, Status.WRONGSEQUENCE, Status.ERROR}
    totals = checker.totals()
    assert totals.bad_crc and totals.wrong_length and totals.counter_repeated and totals.counter_jump
    assert totals.timeouts and totals.gaps and totals.unknown_id and totals.not_valid


@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ops=st.lists(st.sampled_from(FAULT_KINDS), max_size=40), seed=st.integers(0, 2**16))
def test_property_streaming_and_vectorised_receivers_agree_frame_by_frame(ops, seed, tmp_path):
    per_id, decoded, checker = _stream_vs_log(fault_stream(ops, seed), tmp_path, f"p{seed}")
    _assert_agree(per_id, decoded, checker)


def test_differential_check_catches_a_decoder_that_resets_its_counter_on_timeout(tmp_path, monkeypatch):
    """The broken variant: the old rule (any counter accepted after a timeout) must fail the differential check."""
    import validation.decode as dec
    real = dec.run_machine

    def forgetful(intact, counter, t_s, timeout_s, gap_s, supervision):
        status, ok, state, g0, g1, lost, timeouts, nv = real(intact, counter, t_s, timeout_s, gap_s, supervision)
        if timeout_s:  # accept the first intact frame after every silence longer than the timeout
            late = np.flatnonzero(np.diff(t_s) > timeout_s) + 1
            ok = ok.copy()
            ok[late[intact[late]]] = True
        return status, ok, state, g0, g1, lost, timeouts, nv

    monkeypatch.setattr(dec, "run_machine", forgetful)
    per_id, decoded, checker = _stream_vs_log(fault_stream(["stuck", "timeout", "stuck", "timeout"] * 4, seed=5),
                                              tmp_path)
    with pytest.raises(AssertionError):
        _assert_agree(per_id, decoded, checker)


def test_finding_a_deleted_stretch_of_imu_frames_is_a_reported_gap(tmp_path):
    """1,387 IMU frames deleted from a log and the decoder said lost = 0 (it reset after the timeout)."""
    run = make_run(tmp_path / "gap", seed=3)
    msgs = list(can.LogReader(str(run / "frames.log")))
    t0 = msgs[0].timestamp
    kept = [m for m in msgs if not (m.arbitration_id in (0x100, 0x101) and 1.0 <= m.timestamp - t0 < 1.7)]
    write_log(kept, tmp_path / "cut.log")
    decoded = LogDecoder(firmware_proto.database()).decode(read_log(tmp_path / "cut.log"))
    for name in ("IMU_ACCEL", "IMU_GYRO"):
        gyro = decoded[name]
        assert gyro.max_gap_s == pytest.approx(0.7, abs=0.01)
        longest = decoded.drop_summary()["per_message"][name]["longest_gaps"][0]
        assert longest["start_s"] - t0 == pytest.approx(1.0, abs=0.002)


def test_a_short_frame_is_dropped_as_wrong_length():
    db = firmware_proto.database()
    codec = Codec(db)
    codec.encode("STEER_MEAS", {"steer_angle_rad": 0.1}, 0)
    from validation.logs import CanLog, FrameArrays
    data = np.zeros((5, 8), np.uint8)
    for k in range(5):
        data[k, :4] = np.frombuffer(bytes(codec.encode("STEER_MEAS", {"steer_angle_rad": 0.1}, k).data), np.uint8)
    log = CanLog("mem", {0x120: FrameArrays(0x120, np.arange(5) * 0.005, data, np.array([4, 4, 4, 3, 4], np.uint8),
                                            np.ones(5, bool))}, {})
    out = LogDecoder(db).decode(log)["STEER_MEAS"]
    assert out.dropped["wrong_length"] == 1 and out.dropped["not_valid"] == 2 and out.t_s.size == 1
    assert list(out.status) == [Status.OK, Status.OK, Status.OK, Status.ERROR, Status.WRONGSEQUENCE]
    assert out["steer_angle_rad"][0] == pytest.approx(0.1)


def _replayed_log(tmp_path, check_freshness: bool = True):
    """A factory run whose BRAKE_CMD from 0.3 s on are the 16 frames before it, replayed in order with their
    counters (byte for byte a live sender's but for the echoed challenge)."""
    run = make_run(tmp_path / "replayed", seed=3)
    path = run / "frames.log"
    lines = path.read_text().splitlines()
    brake = [i for i, line in enumerate(lines) if " 020#" in line]
    t_of = [float(lines[i].split(")")[0].strip("(")) for i in brake]
    start = next(k for k, i in enumerate(brake) if t_of[k] - t_of[0] >= 0.3)
    for n, k in enumerate(range(start, len(brake))):
        source = lines[brake[start - 16 + n % 16]]
        lines[brake[k]] = lines[brake[k]].split(")")[0] + ")" + source.split(")", 1)[1]
    path.write_text("\n".join(lines) + "\n")
    return LogDecoder(firmware_proto.database()).decode(read_log(path)), len(brake) - start


def test_a_replayed_brake_cmd_cycle_in_a_log_is_dropped_as_stale(tmp_path):
    """The decoder tracks the car's challenge from IMU_ACCEL: a replayed 16-cycle of BRAKE_CMD (which the counter
    alone takes for a live sender) echoes retired challenges and is dropped as stale_challenge, but for the
    first frames while the last live challenge is still the newest or the one before, and the few that meet a
    challenge drawn again (the factory's challenges cycle every 255 periods, 1.02 s: 13 of 2862 here)."""
    decoded, replayed = _replayed_log(tmp_path)
    brake = decoded["BRAKE_CMD"]
    assert brake.dropped["stale_challenge"] >= 0.99 * replayed - 8
    assert brake.dropped["counter_repeated"] == brake.dropped["counter_jump"] == 0  # the counter alone sees nothing


def test_a_decoder_without_the_challenge_would_take_the_replay_for_live(tmp_path, monkeypatch):
    """The deliberately broken decoder (every echo fresh) keeps the replayed frames: the test above can fail."""
    import validation.decode as decode
    monkeypatch.setattr(decode, "echoes_live_challenge", lambda t_s, echo, *a: np.ones(np.shape(t_s), dtype=bool))
    decoded, replayed = _replayed_log(tmp_path)
    assert decoded["BRAKE_CMD"].dropped["stale_challenge"] == 0
