"""The record of a run: the run directory's files, written as the run goes so that a crash leaves it readable.

    recorder = RunRecorder(run_dir, "vcan0", clock0, record, telemetry={...})   # run.json "running", files open
    recorder.log_frame(msg, t_mono_ns, is_rx)    # frames.log, as frames pass (rig.hil.loop_rx, loop_tx)
    recorder.write_rows(buffer.rows())           # a trace batch to the writer process
    meta = recorder.close(status, final)         # files closed and converted, run.json rewritten

The directory's contract (its files, run.json's fields, the trace's columns and the format's version) is
the run format: docs/run-format.md, written and read by runformat (run.json: runformat.run, trace.arrow:
runformat.trace and runformat.trace_schema). These modules fill it in, one concern each:

    rig.hil.record_dir      the directory's name and creation, the run's time origin (Clock0)
    rig.hil.record_meta     which of the rig's values go to which run.json field, at the start and the end
    rig.hil.record_frames   frames.log as frames pass; its BLF and MF4 copies at close
    rig.hil.record_writer   the trace writer process: trace.arrow and Rerun (rig.hil.telemetry)
    rig.hil.record_read     reading a run directory back (trace, frames, run.json)
    rig.hil.record          RunRecorder, which owns one run's files; the names above re-exported

    runs/<UTC yyyymmddTHHMMSS>_<car>_<maneuver>_<controller>/
      run.json     written at start ("status": "running"), rewritten atomically at the end
      frames.log   every frame received and sent, candump -L format, epoch timestamps derived from the
                   monotonic clock; flushed at least every 100 ms
      frames.blf   the same frames as BLF, converted from frames.log when the run closes (default)
      frames.mf4   the same frames as ASAM MDF 4.10, converted at close when asked for (`--log-format blf,mf4`)
      car.dbc      the DBC the run used, copied at start (run.json has its SHA-256)
      trace.arrow  the per-tick trace, one record batch per ~100 ms: an Arrow IPC stream while the run goes
                   (crash-safe), rewritten as an Arrow IPC file when it closes
      run.rrd      Rerun recording: the trace's signals and the model's twin (rig.hil.twin)
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can
import numpy as np

from runformat import jsonio
from runformat.run import FilesRecord, RunFormatError, RunRecord, RunStatus, TwinRecord, write_dbc, write_run
from runformat.trace_schema import WHEELS, TraceBuffer, record_batch, rows_of
from rig.hil.record_dir import Clock0, create_run_dir, utc_stamp
from rig.hil.record_frames import (CONVERTERS, LOG_FORMATS, FramesLog, convert_log_to_blf, convert_log_to_mf4,
                                   log_channel_name)
from rig.hil.record_meta import finished, results_of, started
from rig.hil.record_read import read_frames, read_trace, run_json
from rig.hil.record_writer import BatchWriter, writer_main

__all__ = ["FILES", "RunRecorder", "write_json_atomic", "Clock0", "create_run_dir", "utc_stamp", "CONVERTERS",
           "LOG_FORMATS", "FramesLog", "convert_log_to_blf", "convert_log_to_mf4", "log_channel_name",
           "read_frames", "read_trace", "run_json", "BatchWriter", "writer_main", "WHEELS",
           "TraceBuffer", "record_batch"]

FILES = {"frames_log": "frames.log", "frames_blf": "frames.blf", "frames_mf4": "frames.mf4", "trace": "trace.arrow",
         "rrd": "run.rrd"}


def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Strict JSON, written to a temporary file renamed over `path` (runformat.jsonio.write_atomic)."""
    jsonio.write_atomic(path, data)


class RunRecorder:
    """One run directory: frames.log as frames pass (`log_frame(msg, t_mono_ns, is_rx)`, FramesLog.write), trace
    and Rerun via a BatchWriter, run.json at the start and the end."""

    def __init__(self, run_dir: Path, channel: str, clock0: Clock0, record: RunRecord,
                 telemetry: Mapping[str, Any] | None = None, dbc_text: str | None = None, twin: bool = True,
                 log_formats: tuple[str, ...] = ("blf",)):
        """`record`: run.json as known at the start (its dbc and files are filled in here); `telemetry`:
        keyword arguments of rig.hil.telemetry.Telemetry besides the path (None: no run.rrd); `dbc_text`: the
        DBC the run uses (default: the packaged car.dbc), copied into the run directory; `twin`: run the
        model's twin (rig.hil.twin, the record's model car) in the writer process and send it to run.rrd (only
        with telemetry); `log_formats`: the LOG_FORMATS frames.log is converted to when the run closes."""
        bad = [f for f in log_formats if f not in LOG_FORMATS]
        if bad:
            raise ValueError(f"log format {bad[0]!r}; expected any of {', '.join(LOG_FORMATS)}")
        self.log_formats = tuple(dict.fromkeys(log_formats))
        self.dir = Path(run_dir)
        self.clock0 = clock0
        if dbc_text is None:
            import firmware_proto
            dbc_text = firmware_proto.dbc_text()
        files = FilesRecord(frames_log=FILES["frames_log"], trace=FILES["trace"], trace_format="arrow-ipc-stream",
                            rrd=FILES["rrd"] if telemetry is not None else None)
        self.record = started(record, write_dbc(self.dir, dbc_text), files)
        self._closed = False
        write_run(self.dir, self.record)
        self.frames = FramesLog(self.path(FILES["frames_log"]), channel, clock0)
        self.channel = self.frames.channel
        # the loop's receive and transmit sides call this per frame: the log's own bound method, no extra call
        self.log_frame = self.frames.write
        tel = None if telemetry is None else {"rrd_path": str(self.path(FILES["rrd"])), "epoch0_s": clock0.epoch_s,
                                              **telemetry}
        self.twin = bool(twin and telemetry is not None)
        self.writer = BatchWriter(self.path(FILES["trace"]), tel,
                                  twin={"car": dict(self.record.car.params)} if self.twin else None)

    @property
    def frames_written(self) -> int:
        return self.frames.written

    @property
    def metadata(self) -> dict:
        """run.json as a dict (RunRecord.to_dict)."""
        return self.record.to_dict()

    def path(self, name: str) -> Path:
        return self.dir / name

    def flush_frames(self) -> None:
        """Push buffered frames.log lines to the OS (survives the process dying)."""
        self.frames.flush()

    def write_trace(self, columns: Mapping[str, np.ndarray]) -> None:
        """Hand one batch of trace columns to the writer process."""
        self.writer.send_rows(rows_of(columns))

    def write_rows(self, rows: np.ndarray) -> None:
        """Hand one batch of trace rows (runformat.trace_schema.TRACE_DTYPE, as TraceBuffer.rows) to the writer."""
        self.writer.send_rows(rows)

    def close(self, status: str | RunStatus, final: Mapping[str, Any], convert_blf: bool = True) -> dict:
        """Close the files, convert frames.log to BLF, rewrite run.json with the status (its text, or a RunStatus);
        returns run.json as a dict.

        `final`: ended_utc, t0_epoch_s and t0_mono_s go to their run.json fields, the rest are results."""
        if self._closed:
            return self.metadata
        self._closed = True
        errors = self.frames.close()
        writer_report = self.writer.close()
        errors.extend(writer_report.get("errors", []))
        files = dataclasses.replace(self.record.files, trace_format=writer_report.get("trace_format",
                                                                                      self.record.files.trace_format))
        results = results_of(final)
        for fmt in self.log_formats if convert_blf else ():
            key, convert = f"frames_{fmt}", CONVERTERS[fmt]
            started = time.perf_counter()
            try:
                results[f"{key}_count"] = convert(self.path(FILES["frames_log"]), self.path(FILES[key]))
                results[f"{key}_convert_s"] = round(time.perf_counter() - started, 4)
                files = dataclasses.replace(files, **{key: FILES[key]})
            except (OSError, ValueError, can.CanError, ImportError, NotImplementedError) as exc:
                errors.append(f"{fmt.upper()} conversion: {exc}")
        results.update(frames_logged=self.frames_written, trace_rows=writer_report.get("trace_rows"))
        twin = None
        if writer_report.get("twin"):
            try:
                twin = TwinRecord.from_dict(writer_report["twin"], "twin")
            except RunFormatError as exc:
                errors.append(f"twin summary: {exc}")
        elif self.twin:
            errors.append("twin: the record writer sent no summary")
        if errors:
            results["record_errors"] = errors
        self.record = finished(self.record, status, final, files, results, twin)
        write_run(self.dir, self.record)
        return self.metadata
