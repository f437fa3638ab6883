"""A bare log recorded around a run (python-can's Logger started before the rig's session, stopped after it)
scores as the run's own directory does: the window is found from the log, printed, and can be set by hand;
every format python-can reads is read; candump's screen timestamps are parsed; senders come from the DBC."""
import json

import can
import numpy as np
import pytest

import sim
from firmware_proto.codec import CarState, Codec, RigCommand, RigState, Transmitter
from runlog_factory import T0_EPOCH_S, make_run
from validation.analysis import analyse
from validation.config import load_config
from validation.logs import LogError, read_log
from validation.measured import MeasurementError
from validation.report import make_report
from validation.rundir import load_source
from validation.window import parse_window

PRE_S, POST_S = 1.0, 1.5
CAR = sim.load_preset("scale10")
STATUS_FLAGS = tuple(s for s in Codec().spec("CAR_STATUS").signals if s.startswith("fault_"))  # from the DBC


def _status(state):
    return {"state": int(state), "battery_V": 7.4, "session_token": 1, **dict.fromkeys(STATUS_FLAGS, 0)}


def _around(run_frames: list[can.Message], seed: int = 0) -> list[can.Message]:
    """The run's frames with what a logger started PRE_S before the session and stopped POST_S after it also
    sees: the car standing disarmed, the rig's ARM; after the run the rig's DISARM and IDLE heartbeat, the car
    disarmed, braking to a stop fail-safe with the steering centred and its body rocking."""
    rng = np.random.default_rng(seed)
    tx_car, tx_rig = Transmitter(Codec()), Transmitter(Codec())
    t_end = max(m.timestamp for m in run_frames)
    speed0 = 4.39 / CAR.wheel.radius_m
    out = []

    def car_frames(t, wheel, roll_rate, state):
        noise = rng.normal(0, 0.002, 3)
        frames = [("IMU_ACCEL", {"accel_x_mps2": -3.0 * (wheel > 0), "accel_y_mps2": noise[0],
                                 "accel_z_mps2": 9.81 + noise[1], "challenge": 1 + (int(t / 0.004) * 37) % 255}),
                  ("IMU_GYRO", {"gyro_x_radps": roll_rate + noise[2], "gyro_y_radps": 0.0, "gyro_z_radps": 0.0})]
        k = int(round((t % 1.0) * 1000))
        if k % 5 == 0:
            frames += [("WHEEL_SPEED", {f"wheel_speed_{w}_radps": wheel for w in sim.WHEELS}),
                       ("STEER_MEAS", {"steer_angle_rad": 0.0})]
        if k % 10 == 0:
            frames.append(("CAR_STATUS", _status(state)))
        return [(t, tx_car, name, values) for name, values in frames]

    for k in range(int(PRE_S * 1000)):
        t = T0_EPOCH_S - PRE_S + k * 1e-3
        out += car_frames(t, speed0 if t > T0_EPOCH_S - 0.3 else 0.0, 0.0,
                          CarState.ARMED if t > T0_EPOCH_S - 0.02 else CarState.DISARMED)
        if k % 10 == 0:
            out.append((t, tx_rig, "RIG_HEARTBEAT", {"rig_state": int(RigState.READY), "estop": 0}))
    out.append((T0_EPOCH_S - 0.03, tx_rig, "RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": 1}))
    out.append((t_end + 1e-4, tx_rig, "RIG_COMMAND", {"command": int(RigCommand.DISARM), "session_token": 1}))
    for k in range(1, int(POST_S * 1000)):
        t = t_end + k * 1e-3
        after = t - t_end
        out += car_frames(t, speed0 * max(0.0, 1 - after / 0.8), 0.4 * np.exp(-after / 0.4) * np.sin(25 * after),
                          CarState.DISARMED)
        if k % 10 == 0:
            out.append((t, tx_rig, "RIG_HEARTBEAT", {"rig_state": int(RigState.IDLE), "estop": 0}))
    extra = []
    for t, tx, name, values in out:
        msg = tx.message(name, values)
        msg.timestamp = t
        extra.append(msg)
    return sorted(run_frames + extra, key=lambda m: m.timestamp)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(run directory, bare logs by suffix): the same run, and python-can's Logger around it in 4 formats."""
    base = tmp_path_factory.mktemp("bare")
    run_dir = make_run(base / "run", seed=21)
    frames = _around(list(can.LogReader(str(run_dir / "frames.log"))))
    logs = {}
    for suffix in (".log", ".asc", ".blf", ".trc"):
        path = base / f"logger{suffix}"
        with can.Logger(str(path)) as logger:  # a third node: every frame is received
            for msg in frames:
                logger.on_message_received(can.Message(
                    timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=False,
                    data=bytes(msg.data), dlc=msg.dlc, is_rx=True, channel=0 if suffix == ".trc" else "vcan0"))
        logs[suffix] = path
    return run_dir, logs


def _r(analysis, channel="roll_rate_radps"):
    return analysis.scores[channel].iso.overall


@pytest.fixture(scope="module")
def run_analysis(recorded):
    return analyse(load_source(recorded[0]), load_config())


@pytest.mark.slow
def test_a_logger_recording_around_the_run_scores_as_the_run_directory(recorded, run_analysis):
    _, logs = recorded
    config = load_config()
    for suffix, path in logs.items():
        bare = analyse(load_source(path, CAR, car_source="scale10"), config)
        assert "RIG_HEARTBEAT rig_state RUNNING" in bare.window.source, suffix
        assert bare.window.t0_epoch_s - bare.window.log_start_s == pytest.approx(PRE_S, abs=0.012), suffix
        for ch in ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps"):
            assert abs(_r(bare, ch) - _r(run_analysis, ch)) < 0.02, (suffix, ch, _r(bare, ch), _r(run_analysis, ch))
        assert bare.passed == run_analysis.passed
        assert bare.measured.t_end_s == pytest.approx(run_analysis.measured.t_end_s, abs=0.02)


@pytest.mark.slow
def test_without_the_window_the_tail_after_disarm_fails_the_log(recorded, run_analysis):
    """The broken variant: scored from the maneuver's start to the log's last frame, the same log scores far worse."""
    _, logs = recorded
    whole = analyse(load_source(logs[".log"], CAR), load_config(), log_window_s=(PRE_S, 1e9))
    assert "--window" in whole.window.source
    assert _r(whole) < _r(run_analysis) - 0.1
    with pytest.raises(MeasurementError, match="entry speed 0.000 m/s at the window's start"):
        analyse(load_source(logs[".log"], CAR), load_config(), log_window_s=(0.0, 1e9))  # the car standing


@pytest.mark.slow
def test_a_window_by_hand_is_seconds_from_the_logs_first_frame(recorded, run_analysis):
    _, logs = recorded
    end = PRE_S + run_analysis.measured.t_end_s
    manual = analyse(load_source(logs[".blf"], CAR), load_config(), log_window_s=(PRE_S, end))
    assert manual.measured.t_start_s == pytest.approx(PRE_S, abs=2e-3)
    assert manual.measured.t_end_s == pytest.approx(end, abs=2e-3)
    assert abs(_r(manual) - _r(run_analysis)) < 0.02
    assert parse_window("2.5:6.5") == (2.5, 6.5)
    for bad in ("6:2", "x:1", "3", "-1:2", "nan:3"):
        with pytest.raises(MeasurementError, match="expected T0:T1"):
            parse_window(bad)


@pytest.mark.slow
def test_the_report_prints_the_window_and_counts_senders_by_the_dbc(recorded, tmp_path):
    _, logs = recorded
    paths = make_report([logs[".log"]], tmp_path / "r", car=CAR, car_source="scale10")
    doc = json.loads(paths["scores"].read_text())
    run = doc["runs"][0]
    assert run["window"]["t0_from_log_start_s"] == pytest.approx(PRE_S, abs=0.012)
    assert "RIG_HEARTBEAT" in run["window"]["source"]
    md = paths["markdown"].read_text()
    assert "found from the rig's session frames" in md and "of the log's" in md
    total = run["frames"]["total"]
    log = read_log(logs[".log"])
    assert log.frames[0x20].is_rx.all()  # the Logger saw the rig's BRAKE_CMD as received ...
    assert total["sent_by_rig"] == sum(len(log.frames[i]) for i in (0x10, 0x20, 0x30, 0x40))  # ... the DBC knows
    assert total["received_from_car"] == log.n_frames - total["sent_by_rig"]


def _screen_lines(frames, style):
    """candump's screen output (-t a/A/d/z, with -x direction) of the frames."""
    lines, last = [], None
    t_first = frames[0].timestamp
    for m in frames:
        if style == "a":
            ts = f"{m.timestamp:017.6f}"
        elif style == "A":
            import datetime
            ts = datetime.datetime.fromtimestamp(m.timestamp).strftime("%Y-%m-%d %H:%M:%S.%f")
        elif style == "z":
            ts = f"{m.timestamp - t_first:010.6f}"
        else:
            ts = f"{0.0 if last is None else m.timestamp - last:010.6f}"
        last = m.timestamp
        data = " ".join(f"{b:02X}" for b in m.data)
        lines.append(f"({ts})  vcan0  {'RX' if m.is_rx else 'TX'} - -  {m.arbitration_id:03X}   [{m.dlc}]  {data}\n")
    return lines


@pytest.mark.parametrize("style", ["a", "A", "d", "z"])
def test_candump_screen_timestamps_are_parsed(tmp_path, style):
    run_dir = make_run(tmp_path / "run", seed=5, maneuver=sim.fishhook(CAR, 4.39, handwheel_03g_rad=0.29,
                                                                       duration_s=0.6))
    frames = list(can.LogReader(str(run_dir / "frames.log")))
    path = tmp_path / f"screen_{style}.log"
    path.write_text("".join(_screen_lines(frames, style)))
    ref, got = read_log(run_dir / "frames.log"), read_log(path)
    assert set(got.frames) == set(ref.frames) and got.n_frames == ref.n_frames
    shift = ref.t_range_s[0] - got.t_range_s[0]
    for fid, f in ref.frames.items():
        np.testing.assert_array_equal(got.frames[fid].data, f.data)
        np.testing.assert_array_equal(got.frames[fid].is_rx, f.is_rx)
        np.testing.assert_allclose(got.frames[fid].t_s + shift, f.t_s, atol=1e-5 if style == "d" else 2e-6)


def test_screen_output_without_timestamps_is_refused_by_line(tmp_path):
    path = tmp_path / "plain.log"
    path.write_text("  vcan0  101   [7]  00 11 22 33 44 55 66\n")
    with pytest.raises(LogError, match=r"plain\.log: line 1: .*without a timestamp"):
        read_log(path)
