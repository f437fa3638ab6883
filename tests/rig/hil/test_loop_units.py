"""The loop's parts on their own: bus configuration, deadlines and phase lock, slack jobs, timing summary,
the run-directory writer (crash-safe trace, candump log to BLF, atomic run.json)."""
import json
import os
import time

import can
import numpy as np
import pyarrow as pa
import pytest

from rig.hil.busconfig import BusConfig, BusConfigError, BusOpenError
from runformat import CarRecord, RunRecord
from rig.hil.record import (Clock0, RunRecorder, TraceBuffer, convert_log_to_blf, create_run_dir, read_trace,
                        record_batch, write_json_atomic)
from rig.hil.scheduler import Deadlines, PhaseLock, SlackJobs, wait_until
from rig.hil.timing import TimingBudget, longest_run, summarize


def test_bus_config_parses_and_names_bad_fields():
    cfg = BusConfig.parse("slcan:/dev/ttyACM0@115200", bitrate=500_000, filters=[(0x100, 0x7F0)])
    assert cfg.kwargs() == {"interface": "slcan", "channel": "/dev/ttyACM0@115200", "bitrate": 500_000,
                            "can_filters": [{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}]}
    assert BusConfig.from_mapping({"interface": "socketcan", "channel": "vcan0"}).name == "socketcan:vcan0"
    with pytest.raises(BusConfigError, match="unknown CAN interface 'nosuch'"):
        BusConfig.parse("nosuch:x")
    with pytest.raises(BusConfigError, match="INTERFACE:CHANNEL"):
        BusConfig.parse("vcan0")
    with pytest.raises(BusConfigError, match="PORT@BAUD"):
        BusConfig.parse("slcan:/dev/ttyACM0@fast")
    with pytest.raises(BusConfigError, match=r"bus.filters\[0\]"):
        BusConfig.parse("virtual:x", filters=[(0x1000, 0x7FF)])
    with pytest.raises(BusConfigError, match="unknown key"):
        BusConfig.from_mapping({"interface": "virtual", "chanel": "x"})


def test_run_config_file_tables_are_checked_key_by_key(tmp_path):
    import argparse
    from rig.cli import CliError, run_cmd
    parser = argparse.ArgumentParser()
    run_cmd.register(parser.add_subparsers())
    path = tmp_path / "rig.toml"
    path.write_text("[loop]\nrate_hz = 500\n[loop.budget]\nmax_overrun_fraction = 0.02\n[session]\narm_timeout_s = 1\n")
    args = parser.parse_args(["run", "--config", str(path)])
    cfg = run_cmd.read_config_file(path)
    loop = run_cmd.loop_config(args, cfg)
    assert loop.rate_hz == 500.0 and loop.budget.max_overrun_fraction == 0.02 and loop.spin_s <= 0.25 / 500
    assert run_cmd.config_table(run_cmd.SessionConfig, cfg, "session", path).arm_timeout_s == 1.0
    for text, message in (("[loop]\nrate_hz = -1\n", r"loop.rate_hz must be a finite number in \[5, 5000\] Hz"),
                          ("[loop]\nspn_s = 1e-4\n", "unknown key loop.spn_s"),
                          ("[loop]\nphase_lock = 1\n", "loop.phase_lock must be true or false"),
                          ("[session]\narm_timeout_s = 'x'\n", "session.arm_timeout_s must be a number"),
                          ("[lop]\n", "unknown table")):
        path.write_text(text)
        with pytest.raises(CliError, match=message):
            cfg = run_cmd.read_config_file(path)
            run_cmd.loop_config(args, cfg)
            run_cmd.config_table(run_cmd.SessionConfig, cfg, "session", path)


def test_bus_that_cannot_open_names_interface_and_channel():
    with pytest.raises(BusOpenError, match="interface='slcan' channel='/nonexistent/tty@115200'"):
        BusConfig.parse("slcan:/nonexistent/tty@115200", options={"sleep_after_open": 0}).open()


def test_deadlines_skip_missed_periods_and_never_burst():
    d = Deadlines(1_000_000, 10_000_000)
    assert d.advance(now=10_100_000) == 0 and d.deadline_ns == 11_000_000  # on time
    assert d.advance(now=12_500_000) == 0 and d.deadline_ns == 12_000_000  # one late tick runs at once
    # 4.3 periods behind: the old deadlines are dropped, the next tick is the latest past grid point
    assert d.advance(now=17_300_000) == 4 and d.deadline_ns == 17_000_000
    assert d.skipped == 4
    d.shift(250_000)
    assert d.deadline_ns == 17_250_000 and d.shifted_ns == 250_000


def test_wait_until_stamps_frames_as_they_arrive_and_reaches_the_deadline():
    channel = f"wait-{time.monotonic_ns()}"
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    got = []
    try:
        b.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
        deadline = time.monotonic_ns() + 5_000_000
        wait_until(deadline, a, lambda msg, t: got.append((msg.arbitration_id, t)), spin_ns=200_000)
        assert time.monotonic_ns() >= deadline
        assert [i for i, _ in got] == [0x100] and got[0][1] < deadline
    finally:
        a.shutdown()
        b.shutdown()


def test_phase_lock_acquires_then_tracks_the_arrival_quantile():
    period, guard = 1_000_000, 200_000
    lock = PhaseLock(period, guard, quantile=0.9, step_ns=2000, acquire_samples=20)
    rng = np.random.default_rng(1)
    sensor_period = period + 20  # the car's clock runs 20 ppm slow: the lock must follow the drift
    deadline, rels = 0, []
    for k in range(4000):
        arrival = 430_000 + k * sensor_period + int(rng.uniform(-30_000, 30_000))
        if k >= 1000:
            rels.append((arrival + guard - deadline + period // 2) % period - period // 2)
        deadline += period + lock.observe(arrival, deadline)
    assert lock.locked and lock.acquisitions == 1
    rels = np.asarray(rels)
    # each deadline sits guard after ~90 % of the arrivals, and never far behind them
    assert 0.8 < np.mean(rels <= 0) < 0.97
    assert np.all(rels > -100_000)


def test_slack_jobs_run_when_they_fit_and_when_overdue():
    t = [0]
    jobs = SlackJobs(max_defer_ns=50, clock=lambda: t[0])
    ran = []

    def job(name, cost):
        def run():
            t[0] += cost
            ran.append(name)
        return run

    jobs.add("write", job("a", 30))
    assert jobs.run(until_ns=100) == 1 and ran == ["a"]  # first run: no estimate yet
    jobs.add("write", job("b", 30))
    assert jobs.run(until_ns=t[0] + 10) == 0  # estimated 30 > 10 left: deferred
    t[0] += 60  # now overdue
    assert jobs.run(until_ns=t[0] + 10) == 1 and ran == ["a", "b"] and jobs.forced == 1


def test_timing_summary_percentiles_runs_and_budget():
    n = 1000
    late = np.full(n, 20e-6)
    late[500] = 3e-3  # one wake-up later than the period
    overrun = np.zeros(n, bool)
    overrun[[10, 11, 12, 400]] = True
    trace = {"wake_lateness_s": late, "compute_s": np.full(n, 100e-6), "sensor_age_s": np.full(n, 50e-6),
             "sensor_to_brake_s": np.full(n, 400e-6), "overrun": overrun,
             "skipped_deadlines": np.zeros(n, np.int64), "t_mono_s": np.arange(n) * 1e-3}
    s = summarize(trace, 1e-3, TimingBudget(max_overrun_fraction=0.01, max_consecutive_overruns=2))
    assert s["ticks"] == n and s["overruns"] == 4 and s["longest_overrun_run"] == 3
    assert s["wakeups_later_than_period"] == 1
    assert s["wake_lateness_s"]["p50"] == pytest.approx(20e-6) and s["wake_lateness_s"]["max"] == pytest.approx(3e-3)
    assert s["achieved_rate_hz"] == pytest.approx(1000.0)
    assert not s["budget"]["within_budget"] and "3 consecutive overruns > 2" in s["budget"]["broken"][0]
    assert summarize(trace, 1e-3, TimingBudget(max_consecutive_overruns=5))["budget"]["within_budget"]
    assert longest_run(np.array([], bool)) == 0


def _recorder(tmp_path, telemetry=None):
    run_dir = create_run_dir(tmp_path, __import__("datetime").datetime(2026, 1, 2, 3, 4, 5), "car", "fishhook", "pid")
    clock0 = Clock0(time.monotonic_ns(), time.time())
    record = RunRecord(status="running", car=CarRecord.of({"name": "car"}), started_utc="x")
    return RunRecorder(run_dir, "vcan0", clock0, record, telemetry)


def test_run_directory_is_readable_while_running_and_after_close(tmp_path):
    rec = _recorder(tmp_path)
    assert rec.dir.name == "20260102T030405_car_fishhook_pid"
    assert json.loads((rec.dir / "run.json").read_text())["status"] == "running"
    t0 = rec.clock0.mono_ns
    for k in range(10):
        rec.log_frame(can.Message(arbitration_id=0x100, data=bytes([k] * 7), is_extended_id=False), t0 + k * 1000, True)
    rec.log_frame(can.Message(arbitration_id=0x20, data=bytes(7), is_extended_id=False), t0 + 20_000, False)
    rec.flush_frames()
    frames = list(can.CanutilsLogReader(str(rec.dir / "frames.log")))  # readable mid-run
    assert len(frames) == 11 and frames[0].timestamp == pytest.approx(rec.clock0.epoch_s, abs=1e-6)
    assert frames[-1].is_rx is False and frames[0].is_rx is True
    buf = TraceBuffer(5)
    buf.n = 5
    buf.columns["tick"][:] = np.arange(5)
    rec.write_trace(buf.take())
    deadline = time.monotonic() + 10
    while read_trace(rec.dir / "trace.arrow").num_rows < 5 and time.monotonic() < deadline:
        time.sleep(0.05)  # the writer process appends asynchronously
    assert read_trace(rec.dir / "trace.arrow").column("tick").to_pylist() == [0, 1, 2, 3, 4]
    meta = rec.close("complete", {"timing": {}})
    assert meta["status"] == "complete" and meta["trace_rows"] == 5 and meta["frames_logged"] == 11
    assert len(list(can.BLFReader(str(rec.dir / "frames.blf")))) == 11
    assert json.loads((rec.dir / "run.json").read_text())["files"]["frames_blf"] == "frames.blf"
    assert not list(rec.dir.glob("*.tmp"))


def test_truncated_trace_keeps_complete_batches(tmp_path):
    path = tmp_path / "trace.arrow"
    buf = TraceBuffer(10)
    with pa.OSFile(str(path), "wb") as f, pa.ipc.new_stream(f, record_batch(buf.columns).schema) as w:
        for _ in range(3):
            buf.n = 10
            w.write_batch(record_batch(buf.take()))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])  # a crash in the middle of the last batch
    assert read_trace(path).num_rows == 20


def test_trace_wheel_order_is_the_models():
    import sim
    from rig.hil.record import WHEELS
    assert WHEELS == sim.WHEELS


def test_atomic_json_and_unique_run_dirs(tmp_path):
    write_json_atomic(tmp_path / "run.json", {"a": np.float64(1.5), "b": np.arange(2)})
    assert json.loads((tmp_path / "run.json").read_text()) == {"a": 1.5, "b": [0, 1]}
    when = __import__("datetime").datetime(2026, 1, 1)
    first = create_run_dir(tmp_path, when, "scale10", "fishhook", "none")
    second = create_run_dir(tmp_path, when, "scale10", "fishhook", "none")
    assert second.name == first.name + "-2"


def test_log_to_blf_round_trips_every_frame(tmp_path):
    log = tmp_path / "frames.log"
    with can.CanutilsLogWriter(str(log), channel="vcan0") as w:
        for k in range(50):
            w.on_message_received(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x100 + k % 3,
                                              data=bytes([k, 1, 2]), is_extended_id=False, is_rx=k % 2 == 0))
    assert convert_log_to_blf(log, tmp_path / "frames.blf") == 50
    back = list(can.BLFReader(str(tmp_path / "frames.blf")))
    assert [m.arbitration_id for m in back] == [0x100 + k % 3 for k in range(50)]
    assert back[7].data == bytes([7, 1, 2]) and back[7].timestamp == pytest.approx(1.7e9 + 7e-3, abs=1e-5)
    assert os.path.getsize(tmp_path / "frames.blf") > 0


def test_speed_hold_reaches_the_target_from_above_and_below():
    from rig.hil.session import SpeedHold
    dt_s, accel_per_throttle = 0.001, 3.0  # the emulated car's drive: 3 m/s^2 at full throttle, no drag
    for start_mps in (3.0, 5.5):
        hold, speed = SpeedHold(gain_per_s=6.3, integral_s=0.32, throttle_per_mps2=1 / 3), start_mps
        for _ in range(3000):
            throttle = hold.update(4.39, speed, dt_s)
            assert -1.0 <= throttle <= 1.0
            speed += accel_per_throttle * throttle * dt_s
        assert abs(speed - 4.39) < 0.02 * 4.39, (start_mps, speed)


def test_trace_rows_cross_the_writer_pipe_as_bytes_unchanged():
    """The loop's batch (TraceBuffer rows) travels as the structured array's bytes (BatchWriter.send_rows)
    and the writer splits the columns: every column equals the rows the loop appended; a payload that is
    not whole rows is refused naming its size."""
    from runformat.trace_schema import TRACE_COLUMNS, TraceRow, columns_of, rows_from_bytes, rows_of
    rng = np.random.default_rng(3)
    buf = TraceBuffer(7)
    appended = []
    for k in range(7):
        row = TraceRow(*[k if typ == pa.int64() else bool(rng.integers(2)) if typ == pa.bool_()
                         else int(rng.integers(0, 5)) if pa.types.is_integer(typ) or pa.types.is_dictionary(typ)
                         else float(rng.normal()) for typ in TRACE_COLUMNS.values()])
        buf.append(row)
        appended.append(row)
    cols = columns_of(rows_from_bytes(buf.rows().tobytes()))
    for i, name in enumerate(TRACE_COLUMNS):
        assert cols[name].tolist() == pytest.approx([r[i] for r in appended]), name
        assert cols[name].flags.c_contiguous
    assert columns_of(rows_of(cols))["gyro_x_radps"].tolist() == cols["gyro_x_radps"].tolist()
    with pytest.raises(ValueError, match="not a whole number"):
        rows_from_bytes(buf.rows().tobytes()[:-3])


def test_the_cars_fw_ident_goes_into_run_json_software(tmp_path):
    """The rig keeps the car's latest FW_IDENT (ReceiveSide.car_firmware) and the run record merges it into
    run.json's software section at the end (software.car_firmware)."""
    from firmware_proto.codec import Codec, Transmitter
    from rig.hil.loop_rx import ReceiveSide

    codec = Codec()
    bus = can.Bus(interface="virtual", channel=f"fw-ident-{os.getpid()}")
    try:
        rx = ReceiveSide(bus, codec, 1.0, 0)
        assert rx.car_firmware() == "no FW_IDENT received"
        msg = Transmitter(codec).message("FW_IDENT", {"fw_major": 0, "fw_minor": 1, "fw_patch": 2,
                                                      "source_hash": 0x1A2B3C4D})
        rx.on_frame(msg, 1_000_000)
        assert rx.car_firmware() == "0.1.2 src 1a2b3c4d"
    finally:
        bus.shutdown()
    rec = _recorder(tmp_path)
    rec.close("complete", {"timing": {}, "software": {"car_firmware": "0.1.2 src 1a2b3c4d"}})
    meta = json.loads((rec.dir / "run.json").read_text())
    assert meta["software"]["car_firmware"] == "0.1.2 src 1a2b3c4d" and "software" not in meta.get("results", {})
