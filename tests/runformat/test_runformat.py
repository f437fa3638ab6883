"""runformat: run.json written and read by one module (strict JSON, confined paths, the run's own DBC),
trace.arrow an Arrow IPC file, and a HIL run recorded by the rig analysed by validation."""
import dataclasses
import hashlib
import json
import math
import time
import uuid

import numpy as np
import pyarrow as pa
import pyarrow.feather
import pytest

import firmware_proto
import sim
from runformat import (CarRecord, FilesRecord, JsonError, ManeuverRecord, RunFormatError, RunRecord, confined, dumps,
                       read_json, read_run, write_dbc, write_run)
from runformat.trace import read_trace, trace_format
from runlog_factory import make_run, perturbed
from validation.rundir import RunError, load_source

CAR = sim.load_preset("scale10")


def _record(tmp_path, **changes) -> RunRecord:
    man = sim.fishhook(CAR, 4.39, handwheel_03g_rad=0.29)
    base = RunRecord(status="complete", car=CarRecord.of(sim.params_to_dict(CAR), "scale10"),
                     dbc=write_dbc(tmp_path, firmware_proto.dbc_text()),
                     driven_car=CarRecord.of(sim.params_to_dict(perturbed(CAR, roll_stiffness=1.3)), "x.toml"),
                     emulated=True, maneuver=ManeuverRecord.of(man), controller="pid-ltr",
                     controller_settings={"gain": 1.5}, t0_epoch_s=1.7e9, settings={"rate_hz": 1000.0},
                     results={"timing": {"p99": math.nan}, "ticks": 12})
    return dataclasses.replace(base, **changes)


def test_run_json_round_trips_through_one_module(tmp_path):
    record = _record(tmp_path)
    write_run(tmp_path, record)
    back = read_run(tmp_path)
    assert back == dataclasses.replace(record, results={"timing": {"p99": None}, "ticks": 12})
    text = (tmp_path / "run.json").read_text()
    assert "NaN" not in text and json.loads(text)["timing"]["p99"] is None  # strict JSON: NaN is null
    assert back.maneuver.trigger_roll_rate_radps == record.maneuver.trigger_roll_rate_radps
    assert sim.Maneuver(**back.maneuver.kwargs()) == sim.fishhook(CAR, 4.39, handwheel_03g_rad=0.29)


def test_maneuver_record_has_every_field_of_sim_maneuver():
    assert [f.name for f in dataclasses.fields(ManeuverRecord)] == [f.name for f in dataclasses.fields(sim.Maneuver)]
    jturn = sim.jturn(CAR, 4.0, handwheel_03g_rad=0.29)
    assert math.isnan(jturn.trigger_roll_rate_radps) and ManeuverRecord.of(jturn).trigger_roll_rate_radps is None


def test_the_reader_refuses_nan_tokens_and_names_the_file(tmp_path):
    (tmp_path / "run.json").write_text('{"schema": "rig-run/2", "t0_epoch_s": NaN}')
    with pytest.raises(JsonError, match=r"run\.json: not strict JSON: NaN is not JSON"):
        read_run(tmp_path)
    assert dumps({"a": np.float64(math.inf), "b": np.arange(2), "c": (1, 2)}) == \
        '{\n  "a": null,\n  "b": [\n    0,\n    1\n  ],\n  "c": [\n    1,\n    2\n  ]\n}\n'


BAD_NAMES = ["/etc/passwd", "../frames.log", "a/../../b", "C:\\x.log", "..", "", "frames\x00.log", "a\nb"]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_paths_leaving_the_run_directory_are_refused(tmp_path, name):
    with pytest.raises(RunFormatError):
        confined(name, "files.frames_log")
    with pytest.raises(RunFormatError):
        FilesRecord(frames_log=name)


def test_a_plain_is_absolute_check_would_let_dotdot_through():
    """The broken variant the rule guards against: checking only for an absolute path."""
    def broken(name):
        from pathlib import PurePosixPath
        if PurePosixPath(name).is_absolute():
            raise RunFormatError(name)
    broken("../frames.log")  # passes the broken check ...
    with pytest.raises(RunFormatError):
        confined("../frames.log", "files.frames_log")  # ... and is refused by the real one


def test_validation_refuses_an_absolute_frames_log_in_run_json(tmp_path):
    run = make_run(tmp_path / "run", seed=1)
    doc = json.loads((run / "run.json").read_text())
    outside = tmp_path / "elsewhere.log"
    outside.write_bytes((run / "frames.log").read_bytes())
    doc["files"]["frames_log"] = str(outside)
    (run / "run.json").write_text(json.dumps(doc))
    with pytest.raises(RunError, match="frames_log.*leaves the run directory"):
        load_source(run)


@pytest.mark.parametrize("field, name", [("files.frames_log", "frames\x00.log"), ("dbc.file", "car\x00.dbc")])
def test_a_nul_byte_in_a_run_json_name_is_a_run_error_not_a_traceback(tmp_path, field, name):
    """Without the control-character rule the NUL reached the file system: ValueError 'embedded null byte'."""
    run = make_run(tmp_path / "run", seed=1)
    doc = json.loads((run / "run.json").read_text())
    section, key = field.split(".")
    doc[section][key] = name
    (run / "run.json").write_text(json.dumps(doc))
    with pytest.raises(RunError, match=f"{key}.*control character"):
        load_source(run)


def test_run_json_errors_name_the_file_once(tmp_path):
    run = make_run(tmp_path / "run", seed=1)
    doc = json.loads((run / "run.json").read_text())
    doc["files"]["frames_log"], doc["t0_epoch_s"] = 5, "x"
    (run / "run.json").write_text(json.dumps(doc))
    with pytest.raises(RunError) as info:
        load_source(run)
    assert str(info.value).count("run.json") == 1, str(info.value)


def test_validation_decodes_with_the_runs_own_dbc_and_checks_its_hash(tmp_path):
    run = make_run(tmp_path / "run", seed=2)
    record = read_run(run)
    assert (run / "car.dbc").read_text() == firmware_proto.dbc_text()
    assert record.dbc.sha256 == hashlib.sha256((run / "car.dbc").read_bytes()).hexdigest()
    source = load_source(run)
    assert source.dbc_path == run / "car.dbc"
    assert source.driven_car is not None and source.car_file.sha256 == record.car.sha256
    (run / "car.dbc").write_text(firmware_proto.dbc_text().replace("IMU_GYRO", "IMU_GYRX"))
    with pytest.raises(RunError, match="car.dbc: SHA-256 .* differs"):
        load_source(run)
    (run / "car.dbc").unlink()
    with pytest.raises(RunError, match="DBC 'car.dbc' is missing"):
        load_source(run)


def test_edited_car_parameters_are_detected(tmp_path):
    write_run(tmp_path, _record(tmp_path))
    doc = json.loads((tmp_path / "run.json").read_text())
    doc["car"]["params"]["mass"]["total_kg"] = 3.0
    (tmp_path / "run.json").write_text(json.dumps(doc))
    with pytest.raises(RunFormatError, match="car.sha256: .* does not match its params"):
        read_run(tmp_path)


def test_a_closed_trace_is_an_arrow_ipc_file(tmp_path):
    from rig.hil.record import Clock0, RunRecorder, TraceBuffer
    rec = RunRecorder(tmp_path, "vcan0", Clock0(time.monotonic_ns(), time.time()),
                      RunRecord(status="running", car=CarRecord.of({"name": "car"})))
    buf = TraceBuffer(7)
    buf.n = 7
    buf.columns["tick"][:] = np.arange(7)
    rec.write_trace(buf.take())
    meta = rec.close("complete", {"ended_utc": "2026-01-01T00:00:00Z", "timing": {}})
    assert meta["files"]["trace_format"] == "arrow-ipc-file" and meta["ended_utc"] == "2026-01-01T00:00:00Z"
    assert trace_format(tmp_path / "trace.arrow") == "arrow-ipc-file"
    assert pa.ipc.open_file(str(tmp_path / "trace.arrow")).read_all().column("tick").to_pylist() == list(range(7))
    assert pyarrow.feather.read_table(str(tmp_path / "trace.arrow")).num_rows == 7
    assert read_trace(tmp_path / "trace.arrow").num_rows == 7
    assert read_run(tmp_path).files.trace_format == "arrow-ipc-file"
    doc = read_json(tmp_path / "run.json")
    assert doc["schema"] == "rig-run/4" and doc["provenance"]["project"] == "rollover-hil-rig"  # the recorder's


@pytest.mark.slow
@pytest.mark.hil
def test_a_hil_run_recorded_by_the_rig_is_analysed_by_validation(tmp_path):
    """The rig's loop against the emulated car on a virtual bus, then validation on the run directory it wrote."""
    from rig.hil.busconfig import BusConfig
    from rig.hil.harness import emulated_car
    from rig.hil.loop import LoopConfig
    from rig.hil.scheduler import RealtimeRequest
    from rig.hil import session
    from validation.analysis import analyse
    from validation.config import load_config
    speed = sim.car_speed_mps(CAR, 50 / 3.6)
    man = sim.fishhook(CAR, speed, handwheel_03g_rad=sim.delta_03g(CAR), duration_s=1.5)
    bus_cfg = BusConfig.parse(f"virtual:fmt-{uuid.uuid4().hex[:8]}")
    loop = LoopConfig(rate_hz=500.0, rate_scale=0.5, spin_s=0.0, phase_guard_s=300e-6,
                      realtime=RealtimeRequest(priority=10))
    spec = session.RunSpec(bus=bus_cfg, car=CAR, maneuver=man, controller="pid-ltr", loop=loop, runs_dir=tmp_path,
                           car_source="scale10", driven_car=CAR, driven_car_source="scale10", emulated=True)
    bus = bus_cfg.open()
    try:
        with emulated_car(CAR, bus_cfg, 0.5, speed, realtime=RealtimeRequest(priority=10)):
            outcome = session.run(spec, bus=bus)
    finally:
        bus.shutdown()
    assert outcome.result.status == "complete", outcome.result.status
    record = read_run(outcome.run_dir)
    assert record.status == "complete" and record.emulated and record.driven_car.sha256 == record.car.sha256
    assert record.provenance is not None and record.software["car_firmware"]  # the rig's and the car's software
    assert record.files.trace_format == "arrow-ipc-file" and record.maneuver == ManeuverRecord.of(man)
    source = load_source(outcome.run_dir)
    assert source.dbc_path == outcome.run_dir / "car.dbc" and source.maneuver == man
    a = analyse(source, load_config())
    frames = a.decoded.drop_summary()["total"]
    assert frames["accepted"] > 1000 and frames["bad_crc"] == 0
    assert abs(a.alignment.offset_s) < 0.02
    for name in ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps"):
        assert a.scores[name].iso.overall > 0.8, (name, a.scores[name].iso)


def test_a_rig_run_2_document_reads_with_no_twin_and_the_twin_record_round_trips(tmp_path):
    """Backwards readable: a rig-run/2 run.json (no twin, no frames_mf4) reads; a twin (rig-run/3 on) comes back typed,
    and a bad twin field is named."""
    from runformat.run import RunFormatError, RunRecord, TwinRecord, write_dbc
    car = CarRecord.of(sim.params_to_dict(sim.load_preset("scale10")), "scale10")
    record = RunRecord(status="complete", car=car, dbc=write_dbc(tmp_path, "VERSION \"\"\n"))
    doc = record.to_dict()
    assert doc["schema"] == "rig-run/4" and doc["twin"] is None
    old = {k: v for k, v in doc.items() if k != "twin"} | {"schema": "rig-run/2"}
    back = RunRecord.from_dict(old)
    assert back.twin is None and back.files.frames_mf4 is None and back.schema == "rig-run/2"
    twin = TwinRecord(status="dropped", model="scale10", dt_s=3e-4, samples=10, reason="fell behind")
    again = RunRecord.from_dict(dataclasses.replace(record, twin=twin).to_dict())
    assert again.twin == twin
    bad = dataclasses.replace(record, twin=twin).to_dict()
    bad["twin"]["status"] = "sleeping"
    with pytest.raises(RunFormatError, match="twin.status: 'sleeping'"):
        RunRecord.from_dict(bad)
    bad["twin"] = {"status": "complete", "model": "x", "dt_s": 1e-3, "colour": 1}
    with pytest.raises(RunFormatError, match="unknown field 'colour'"):
        RunRecord.from_dict(bad)


def test_a_run_status_is_typed_and_its_text_is_run_json_s():
    from runformat.run import RunState, RunStatus
    for text in ("running", "complete", "aborted: lost the car: no valid frame for 0.251 s"):
        assert str(RunStatus.parse(text)) == text
    assert RunStatus.parse("aborted: stopped: x").reason == "stopped: x" and not RunStatus.parse("aborted: x").ok
    assert RunStatus.parse("complete").ok and RunStatus.parse("complete") == RunStatus(RunState.COMPLETE)
    # what rig-run/3 and older wrote when the disarm after a complete run met a bus error: not complete
    old = RunStatus.parse("complete; bus error while disarming: cable")
    assert old == RunStatus.aborted("bus error while disarming: cable")
    assert json.dumps({"status": RunState.COMPLETE}) == '{"status": "complete"}'  # the enum writes its value
    for bad in ("finished", "aborted", "aborted: ", "Complete", "", None, 3):
        with pytest.raises(RunFormatError, match="expected \"running\", \"complete\" or \"aborted: <why>\""):
            RunStatus.parse(bad)
    with pytest.raises(RunFormatError, match="expected a reason"):
        RunStatus(RunState.COMPLETE, "why")


def test_run_json_with_an_unknown_status_is_refused_naming_the_field(tmp_path):
    write_run(tmp_path, _record(tmp_path))
    doc = read_json(tmp_path / "run.json")
    doc["status"] = "done"
    (tmp_path / "run.json").write_text(json.dumps(doc))
    with pytest.raises(RunFormatError, match=r"run.json: status: 'done'; expected"):
        read_run(tmp_path)


def test_session_phases_keep_the_trace_dictionary_s_codes():
    """The trace stores a phase as its index in SESSION_PHASES: the enum's order is that dictionary, and a
    code once written keeps its meaning (a new phase goes last, as "brake" did)."""
    from runformat.trace_schema import PHASE_CODES, SESSION_PHASES, SessionPhase
    assert SESSION_PHASES == ("connect", "calibrate", "arm", "approach", "maneuver", "stop", "done", "brake")
    assert [PHASE_CODES["phase"][p] for p in SessionPhase] == list(range(len(SessionPhase)))
    assert PHASE_CODES["phase"][SessionPhase.BRAKE] == PHASE_CODES["phase"]["brake"] == 7


def test_run_json_records_provenance_and_operator_metadata_and_reads_rig_run_3(tmp_path):
    """rig-run/4 adds "provenance" (runformat.provenance, as validation's reports) and "metadata" (the
    operator's); a rig-run/3 run.json, which has neither, still reads: no provenance, empty metadata."""
    from runformat.provenance import provenance
    from runformat.run import RunMetadata
    meta = RunMetadata(site="lab", surface="carpet", temperature_C=21.5, tires="stock", notes=("new pack",))
    write_run(tmp_path, _record(tmp_path, provenance=provenance(), metadata=meta))
    doc = read_json(tmp_path / "run.json")
    assert doc["schema"] == "rig-run/4" and doc["metadata"]["notes"] == ["new pack"]
    assert doc["provenance"] == provenance().as_dict() and "provenance" not in doc.get("results", {})
    back = read_run(tmp_path)
    assert back.provenance == provenance() and back.metadata == meta and back.to_dict() == doc
    old = {k: v for k, v in doc.items() if k not in ("provenance", "metadata")}
    old["schema"] = "rig-run/3"
    (tmp_path / "run.json").write_text(json.dumps(old))
    back = read_run(tmp_path)
    assert back.provenance is None and back.metadata == RunMetadata() and back.schema == "rig-run/3"
    run = make_run(tmp_path / "run", seed=3)  # validation reads a new run directory and an old one alike
    assert load_source(run).status == "complete" and read_run(run).schema == "rig-run/4"
    old_run = {k: v for k, v in read_json(run / "run.json").items() if k not in ("provenance", "metadata")}
    (run / "run.json").write_text(json.dumps({**old_run, "schema": "rig-run/3"}))
    assert load_source(run).status == "complete" and read_run(run).provenance is None
    for key, value, message in (("metadata", {"site": "lab", "wind": 3}, "metadata: unknown key 'wind'"),
                                ("metadata", {"temperature_C": 99}, r"temperature_C must be a finite number in \[-40, 60\]"),
                                ("provenance", {**doc["provenance"], "commit": "x"}, "provenance: unknown key 'commit'"),
                                ("provenance", {**doc["provenance"], "python": 3}, "provenance: python: expected a string")):
        (tmp_path / "run.json").write_text(json.dumps({**doc, key: value}))
        with pytest.raises(RunFormatError, match=message):
            read_run(tmp_path)


def test_rig_run_takes_metadata_from_its_config_and_notes_and_refuses_unknown_keys(tmp_path, capsys):
    import argparse

    from rig.cli import CliError, main, run_cmd
    from runformat.run import RunMetadata
    parser = argparse.ArgumentParser()
    run_cmd.register(parser.add_subparsers())
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[metadata]\nsite = "lab"\nsurface = "carpet"\ntemperature_C = 21\ntires = "stock"\n'
                   'notes = ["new pack"]\n')
    args = parser.parse_args(["run", "--config", str(cfg), "--note", "first", "--note", "second: after a crash",
                              "--runs-dir", str(tmp_path / "runs")])
    spec = run_cmd.build_spec(args)
    assert spec.run_metadata == RunMetadata("lab", "carpet", 21.0, "stock", ("new pack", "first", "second: after a crash"))
    assert run_cmd.build_spec(parser.parse_args(["run", "--runs-dir", str(tmp_path)])).run_metadata == RunMetadata()
    cfg.write_text('[metadata]\nsite = "lab"\nwind_mps = 3\n')
    with pytest.raises(CliError, match=r"--config .*rig.toml: unknown key metadata.wind_mps; expected one of notes, "
                                       r"site, surface, temperature_C, tires$"):
        run_cmd.build_spec(parser.parse_args(["run", "--config", str(cfg)]))
    assert main(["run", "--config", str(cfg), "--runs-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key metadata.wind_mps" in err[0]
    assert main(["run", "--note", "", "--runs-dir", str(tmp_path / "r")]) == 2
    assert "expected a note of one line of text" in capsys.readouterr().err


def test_a_trace_row_is_filled_by_column_name_and_a_missed_column_is_named():
    """TraceRowSlots: one slot per schema column, its values in the schema's order; a column the loop forgot to
    fill is an AttributeError naming it (at the first tick), a name that is no column cannot be set."""
    from runformat.trace_schema import TRACE_COLUMNS, TraceBuffer, TraceRow, TraceRowSlots
    row = TraceRowSlots()
    for i, name in reversed(list(enumerate(TRACE_COLUMNS))):  # the filling order is free
        setattr(row, name, i)
    assert row.values() == tuple(TraceRow(*range(len(TRACE_COLUMNS))))
    buffer = TraceBuffer(2)
    buffer.append(row.values())
    assert buffer.rows()["speed_target_mps"][0] == len(TRACE_COLUMNS) - 1 and buffer.rows()["t_s"][0] == 1.0
    del row.ltr_est
    with pytest.raises(AttributeError, match="ltr_est"):
        row.values()
    with pytest.raises(AttributeError):
        row.ltr_estimate = 0.0
