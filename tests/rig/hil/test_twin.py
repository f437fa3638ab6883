"""The model's twin (rig.hil.twin): its series in run.rrd are the re-simulation of the run's own inputs, and a twin
that falls behind is dropped, never the trace. One emulated run (the as-built car driven, the nominal model
in the rig, PID control so the brakes act) serves every test here and tests/test_validation_logs' MF4 test."""
from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import subprocess
import sys
from multiprocessing.connection import Connection

import numpy as np
import pytest
from rerun.chunk import RrdReader

import sim
from rig.hil import session
from rig.hil.busconfig import BusConfig
from rig.hil.harness import run_with_car
from rig.hil.loop import LoopConfig, RealtimeRequest
from runformat.trace_schema import DICTIONARIES, TRACE_COLUMNS
from runformat.run import read_run
from runformat.trace import read_trace
from validation.resim import brake_torque_on, resimulate_inputs, trace_inputs

from car_settings import RELAXED_WATCHDOGS

WHEELS = sim.WHEELS
# twin entity -> (channel of the re-simulation, or the sim.SIGNALS names of its columns)
CHECKED = {"/twin/roll_rad": ("roll_rad",), "/twin/roll_rate_radps": ("roll_rate_radps",),
           "/twin/yaw_rate_radps": ("yaw_rate_radps",), "/twin/ay_mps2": ("ay_mps2",),
           "/twin/ltr": ("ltr_est", "ltr"), "/twin/speed_mps": ("speed_mps",),
           "/twin/brake_torque_Nm": tuple(f"brake_torque_{w}_Nm" for w in WHEELS)}


def emulated_run(runs_dir, controller="pid-ltr", **changes):
    car = sim.load_preset("scale10")
    speed = sim.car_speed_mps(car, 50 / 3.6)
    man = sim.fishhook(car, speed, handwheel_03g_rad=sim.delta_03g(car), duration_s=1.0)
    loop = LoopConfig(rate_hz=500.0, rate_scale=0.5, spin_s=0.0, realtime=RealtimeRequest(priority=10))
    spec = session.RunSpec(bus=BusConfig.parse("virtual:twin-test"), car=car, maneuver=man, controller=controller,
                           loop=loop, runs_dir=runs_dir, driven_car=sim.load_preset("scale10_asbuilt"),
                           driven_car_source="scale10_asbuilt", **changes)
    # the twin, not the watchdog, is under test: the car's watchdogs relaxed 5x as in test_hil_virtual (a stall
    # of the loop's process on a loaded machine, 40 ms at this rate scale, aborted this run in CI with one core busy)
    return run_with_car(spec, emulate=True, car_speed_mps=speed, firmware=RELAXED_WATCHDOGS)


@pytest.fixture(scope="module")
def twin_run(tmp_path_factory):
    out = emulated_run(tmp_path_factory.mktemp("twin"), log_formats=("blf", "mf4"))
    assert out.result.status == "complete", out.result.status
    return out.run_dir


def rrd_series(path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(time in ns, values (n, k)) of one scalar entity of an .rrd, in time order (rerun.chunk.RrdReader)."""
    times, values = [], []
    for chunk in RrdReader(str(path)).stream():
        if str(chunk.entity_path) != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        times.append(batch.column("time").cast("int64").to_numpy())
        values.append(np.array(batch.column("Scalars:scalars").to_pylist(), dtype=np.float64))
    t, v = np.concatenate(times), np.concatenate(values)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def trace_resimulation(run_dir):
    """validation.resim.resimulate_inputs of the inputs run_dir's trace.arrow recorded, over the twin's window."""
    record = read_run(run_dir)
    model = sim.params_from_dict(dict(record.car.params))
    trace = read_trace(run_dir / "trace.arrow")
    t = trace.column("t_s").to_numpy(zero_copy_only=False)
    sel = np.isfinite(t)
    col = {name: trace.column(name).to_numpy(zero_copy_only=False)[sel] for name in trace.column_names
           if name not in DICTIONARIES}
    inputs = trace_inputs(model, t[sel], col["steer_meas_rad"], np.stack([col[f"brake_duty_{w}"] for w in WHEELS], 1),
                          np.stack([col[f"wheel_speed_{w}_radps"] for w in WHEELS], 1))
    return record, model, inputs, resimulate_inputs(model, inputs, record.twin.t_start_s, record.twin.t_end_s)


@pytest.mark.hil
def test_twin_series_in_the_rrd_equal_a_resimulation_of_the_runs_inputs(twin_run):
    """Bit for bit: the same grid, input rules and sim.InputRun, whole here and in 100 ms pieces in the writer."""
    record, model, inputs, resim = trace_resimulation(twin_run)
    twin = record.twin
    assert twin.status == "complete" and twin.model == "scale10" and twin.dt_s == model.integration.max_step_s
    assert twin.samples == twin.rerun_samples == resim.t_s.size > 0.9 / twin.dt_s
    assert twin.speed0_mps == pytest.approx(inputs.speed0_mps, rel=0, abs=0)
    assert record.results.get("record_errors") is None
    assert np.abs(resim.result.wheel("brake_torque_{w}_Nm")).max() > 0.1  # the controller braked: the actuator is in it
    epoch0 = record.t0_epoch_s - twin.t_start_s
    for entity, names in CHECKED.items():
        t_ns, values = rrd_series(twin_run / "run.rrd", entity)
        expected = np.column_stack([resim.series["ltr_est"] if n == "ltr_est" else resim.result[n] for n in names])
        assert values.shape == expected.shape, entity
        np.testing.assert_array_equal(values, expected, err_msg=entity)
        # on the run's timeline: the grid's instants, to the ~1 us the epoch-second float carries
        np.testing.assert_allclose(t_ns * 1e-9 - epoch0, resim.t_s, rtol=0, atol=2e-6, err_msg=entity)
    # the comparison has teeth: a re-simulation from an entry speed 0.5 % off, or one that skips the brake
    # actuator (the commanded torques applied as delivered), differs from what the rrd holds
    twin_roll = rrd_series(twin_run / "run.rrd", "/twin/roll_rad")[1][:, 0]
    faster = resimulate_inputs(model, dataclasses.replace(inputs, speed0_mps=inputs.speed0_mps * 1.005),
                               twin.t_start_s, twin.t_end_s)
    no_actuator = sim.simulate_inputs(model, resim.t_s, resim.result["steer_rad"], inputs.speed0_mps,
                                      brake_torque_Nm=brake_torque_on(resim.t_s, inputs.brake_t_s,
                                                                      inputs.brake_torque_cmd_Nm))
    for other in (faster.series["roll_rad"], no_actuator["roll_rad"]):
        assert other.shape == twin_roll.shape and not np.allclose(other, twin_roll, rtol=0, atol=1e-6)


@pytest.mark.hil
def test_twin_and_measured_share_the_timeline_and_the_blueprint_names_both(twin_run):
    t_twin, _ = rrd_series(twin_run / "run.rrd", "/twin/roll_rad")
    t_meas, _ = rrd_series(twin_run / "run.rrd", "/estimate/roll_rad")
    assert t_meas[0] < t_twin[0] < t_twin[-1] <= t_meas[-1] + 1_000_000  # the twin runs inside the measured span
    from rig.hil.telemetry import COMPARISONS, blueprint
    blueprint()
    assert {c[2] for c in COMPARISONS} == {e.lstrip("/") for e in CHECKED}
    entities = {str(c.entity_path) for c in RrdReader(str(twin_run / "run.rrd")).stream()}
    assert {"/path/measured", "/path/twin"} <= entities


def _batches(run_dir, rows: int):
    """The run's trace as the loop hands it to the writer: numpy columns, phases as codes, `rows` a batch."""
    table = read_trace(run_dir / "trace.arrow")
    cols = {}
    for name in TRACE_COLUMNS:
        col = table.column(name)
        if name in DICTIONARIES:
            codes = {v: i for i, v in enumerate(DICTIONARIES[name])}
            cols[name] = np.array([codes[v] for v in col.to_pylist()], dtype=np.int8)
        else:
            cols[name] = col.to_numpy(zero_copy_only=False)
    n = table.num_rows
    return [{k: np.ascontiguousarray(v[i:i + rows]) for k, v in cols.items()} for i in range(0, n, rows)], n


@pytest.mark.hil
def test_a_twin_that_falls_behind_is_dropped_and_every_trace_row_is_written(twin_run, tmp_path):
    """Every batch already waiting when the writer starts: the twin never gets a turn, passes its backlog limit
    and is dropped; all trace rows are written and run.json's twin would say why."""
    from runformat.trace_schema import rows_of
    from rig.hil.twin import BACKLOG_BATCHES
    batches, n_rows = _batches(twin_run, rows=20)
    assert len(batches) > BACKLOG_BATCHES + 5
    data_r, data_w = os.pipe()
    fcntl.fcntl(data_w, fcntl.F_SETPIPE_SZ, 1 << 20)
    rep_r, rep_w = os.pipe()
    writer = Connection(data_w, readable=False)
    payloads = [rows_of(b).tobytes() for b in batches]  # BatchWriter.send_rows's wire format
    assert sum(len(p) + 8 for p in payloads) < (1 << 20)
    for p in payloads:
        writer.send_bytes(p)
    writer.send_bytes(b"")
    record = read_run(twin_run)
    tel = {"rrd_path": str(tmp_path / "run.rrd"), "recording_id": "drop-test", "epoch0_s": 1.7e9}
    # every payload is in the pipe already; the record writer process (BatchWriter's own command) starts now
    args = json.dumps({"data_fd": data_r, "report_fd": rep_w, "trace_path": str(tmp_path / "trace.arrow"),
                       "telemetry": tel, "twin": {"car": dict(record.car.params)}})
    proc = subprocess.Popen([sys.executable, "-c", "import rig.hil.record as r; r.writer_main()", args],
                            pass_fds=(data_r, rep_w), stdin=subprocess.DEVNULL)
    os.close(data_r)
    os.close(rep_w)
    rep = Connection(rep_r, writable=False)
    assert rep.recv()["ready"]
    done = rep.recv()
    assert proc.wait(timeout=60) == 0
    assert done["trace_rows"] == n_rows == read_trace(tmp_path / "trace.arrow").num_rows
    twin = done["twin"]
    assert twin["status"] == "dropped" and f"limit {BACKLOG_BATCHES}" in twin["reason"]
    assert twin["samples"] == 0 and twin["backlog_max_batches"] == BACKLOG_BATCHES + 1
    json.dumps(twin)


def test_log_format_and_twin_options_parse_and_refuse_bad_values(capsys):
    import argparse

    from rig.cli.run_cmd import log_formats
    assert log_formats("blf,MF4") == ("blf", "mf4") and log_formats("mf4") == ("mf4",)
    for bad in ("mdf", "blf,csv", ","):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a comma-separated list of blf, mf4"):
            log_formats(bad)
    from rig.hil.record import LOG_FORMATS, RunRecorder
    assert LOG_FORMATS == ("blf", "mf4")
    with pytest.raises(ValueError, match="log format 'csv'"):
        RunRecorder(None, "can0", None, None, log_formats=("csv",))
