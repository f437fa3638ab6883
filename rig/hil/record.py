"""The record of a run: a run directory per /work/notes/rundir.md, written so a crash leaves it readable.

    runs/<UTC yyyymmddTHHMMSS>_<car>_<maneuver>_<controller>/
      run.json     written at start ("status": "running"), rewritten atomically at the end
      frames.log   every frame received and sent, candump -L format (python-can CanutilsLogWriter),
                   epoch timestamps derived from the monotonic clock; flushed at least every 100 ms
      frames.blf   the same frames as BLF, converted from frames.log when the run closes (default)
      frames.mf4   the same frames as ASAM MDF 4.10 (python-can's MF4Writer layout, asammdf), converted at
                   close when asked for (`rig run --log-format blf,mf4`); frames.log stays the crash-safe primary
      car.dbc      the DBC the run used, copied at start (run.json has its SHA-256)
      trace.arrow  the per-tick trace, one record batch per ~100 ms: an Arrow IPC stream while the run goes
                   (crash-safe), rewritten as an Arrow IPC file when it closes (runformat.trace)
      run.rrd      Rerun recording (rig.hil.telemetry): the trace's signals and the model's twin (rig.hil.twin)

run.json is written and read by runformat.run (schema dataclasses, strict JSON), the contract
validation reads; this module fills it in.

`RunRecorder` owns the files; the loop hands it frames as they pass and trace batches when full.
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import fcntl
import importlib.metadata
import json
import os
import platform
import re
import signal
import struct
import subprocess
import sys
import termios
import time
from collections import deque
from multiprocessing.connection import Connection
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
import pyarrow as pa

from runformat.trace_schema import (DICTIONARIES, MANEUVER_PHASES, SESSION_PHASES, TRACE_COLUMNS,  # noqa: F401
                              TRACE_DTYPE, TRACE_SCHEMA, WHEELS, TraceBuffer, columns_of, record_batch,
                              rows_from_bytes, rows_of, warm_up_arrow)
from runformat import jsonio
from runformat import trace as trace_format
from runformat.run import SCHEMA, FilesRecord, RunFormatError, RunRecord, TwinRecord, write_dbc, write_run  # noqa: F401
from rollover.outdir import make_output_dir

FILES = {"frames_log": "frames.log", "frames_blf": "frames.blf", "frames_mf4": "frames.mf4", "trace": "trace.arrow",
         "rrd": "run.rrd"}
LOG_FORMATS = ("blf", "mf4")  # converted from frames.log when a run closes


def read_trace(path: str | Path) -> pa.Table:
    """Every complete batch of a trace.arrow, IPC file or stream (runformat.trace.read_trace)."""
    return trace_format.read_trace(path, TRACE_SCHEMA)


def utc_stamp(t: dt.datetime) -> str:
    return t.strftime("%Y%m%dT%H%M%S")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", text).strip("-") or "x"


def create_run_dir(root: str | Path, started: dt.datetime, car: str, maneuver: str, controller: str) -> Path:
    """A new runs/<UTC>_<car>_<maneuver>_<controller>/ directory (suffixed -2, -3, ... if taken)."""
    base = f"{utc_stamp(started)}_{_slug(car)}_{_slug(maneuver)}_{_slug(controller)}"
    root = Path(root)
    make_output_dir(root)
    for n in range(1, 1000):
        path = root / (base if n == 1 else f"{base}-{n}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"{root}: too many runs named {base}")


def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Strict JSON, written to a temporary file renamed over `path` (runformat.jsonio.write_atomic)."""
    jsonio.write_atomic(path, data)


def software_versions() -> dict[str, str]:
    """Versions of the rig and the libraries a run depends on."""
    out = {"python": platform.python_version()}
    for key, dist in (("rig", "rollover-hil-rig"), ("numpy", "numpy"), ("python-can", "python-can"),
                      ("cantools", "cantools"), ("rerun-sdk", "rerun-sdk"), ("pyarrow", "pyarrow"),
                      ("numba", "numba")):
        try:
            out[key] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[key] = "not installed"
    return out


def log_channel_name(channel: str) -> str:
    """A channel token candump and can-utils accept (an interface-like name) for the log's lines."""
    return channel if re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]{0,14}", channel) else "can0"


@dataclass(frozen=True)
class Clock0:
    """The run's time origin: one monotonic instant and the epoch time read at it."""

    mono_ns: int
    epoch_s: float

    def epoch(self, t_mono_ns: int) -> float:
        """Epoch seconds of a monotonic instant (monotonic-derived, never steps)."""
        return self.epoch_s + (t_mono_ns - self.mono_ns) * 1e-9


class BatchWriter:
    """A child process that appends trace batches to trace.arrow and sends them to Rerun (rig.hil.telemetry).

    The loop's only cost per batch is the rows' bytes and one pipe write (~10 us): Arrow and Rerun encoding
    run in another interpreter, never holding the loop's GIL. The pipe holds 1 MiB (~2 s of batches);
    when it is full a batch waits in the loop's process and is retried, never blocking the loop. If the
    loop's process dies, the child sees the pipe close and still closes both files cleanly.
    With `twin`, the child also runs the model's twin (rig.hil.twin) on the batches, after writing them and
    only while none waits (see _write_batches); its summary comes back in the close report.
    """

    PIPE_BYTES = 1 << 20

    def __init__(self, trace_path: Path, telemetry: Mapping[str, Any] | None, start_timeout_s: float = 600.0,
                 twin: Mapping[str, Any] | None = None):
        """`twin`: {"car": sim.params_to_dict of the model car} to run the model's twin (rig.hil.twin) on the
        trace as it arrives and send it to Rerun (needs `telemetry`); None: no twin."""
        data_r, data_w = os.pipe()
        report_r, report_w = os.pipe()
        with contextlib.suppress(OSError):
            fcntl.fcntl(data_w, fcntl.F_SETPIPE_SZ, self.PIPE_BYTES)
        self.pipe_bytes = fcntl.fcntl(data_w, fcntl.F_GETPIPE_SZ)
        args = json.dumps({"data_fd": data_r, "report_fd": report_w, "trace_path": str(trace_path),
                           "telemetry": dict(telemetry or {}), "twin": dict(twin) if twin else None})
        # a fresh interpreter (not multiprocessing, whose spawn re-runs the caller's main script)
        self.process = subprocess.Popen([sys.executable, "-c", "import rig.hil.record as r; r.writer_main()", args],
                                        pass_fds=(data_r, report_w), stdin=subprocess.DEVNULL)
        os.close(data_r)
        os.close(report_w)
        self._writer = Connection(data_w, readable=False)
        self._report_reader = Connection(report_r, writable=False)
        self.pending: deque[bytes] = deque()
        self.sent = 0
        # readiness, not a fixed wait: a writer still importing (tens of seconds in an emulated guest on a
        # loaded machine) is waited for as long as it lives, up to start_timeout_s; a dead one at once
        started = time.monotonic()
        while not self._report_reader.poll(0.5):
            if self.process.poll() is not None:
                break
            if time.monotonic() - started > start_timeout_s:
                self.process.kill()
                raise RuntimeError(f"the record writer process did not start within {start_timeout_s:g} s")
        try:
            ready = self._report_reader.recv()
        except EOFError:
            raise RuntimeError(f"the record writer process exited at start (code {self.process.wait()})") from None
        if "error" in ready:
            raise RuntimeError(f"the record writer process failed to start: {ready['error']}")
        self.serve_uri = ready.get("serve_uri")

    def _space(self) -> int:
        unread = struct.unpack("i", fcntl.ioctl(self._writer.fileno(), termios.FIONREAD, b"\0\0\0\0"))[0]
        return self.pipe_bytes - unread

    def send_rows(self, rows: np.ndarray) -> None:
        """Queue one batch of trace rows (runformat.trace_schema.TRACE_DTYPE) for the child: their bytes, sent
        now if the pipe has room (~5 us for 100 rows; pickling the 47 columns cost ~85 us)."""
        if rows.dtype != TRACE_DTYPE:
            raise TypeError(f"trace rows must be of the trace schema's dtype, got {rows.dtype}")
        self.pending.append(rows.tobytes())
        self.pump()

    def pump(self) -> int:
        """Send waiting batches while the pipe has room for them; returns how many are still waiting."""
        while self.pending and self._space() >= len(self.pending[0]) + 16:
            self._writer.send_bytes(self.pending.popleft())
            self.sent += 1
        return len(self.pending)

    def close(self, timeout_s: float = 30.0) -> dict:
        """Send what is left, tell the child to finish, and return its report (rows, errors)."""
        report: dict = {"errors": []}
        try:
            for payload in self.pending:
                self._writer.send_bytes(payload)
                self.sent += 1
            self.pending.clear()
            self._writer.send_bytes(b"")
        except OSError as exc:
            report["errors"].append(f"record writer pipe: {exc}")
        finally:
            self._writer.close()
        if self._report_reader.poll(timeout_s):
            with contextlib.suppress(EOFError, OSError):
                report = self._report_reader.recv()
        else:
            report["errors"].append(f"the record writer did not finish within {timeout_s:g} s")
        try:
            self.process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self._report_reader.close()
        return report


def writer_main() -> None:
    """Entry point of the record writer process (arguments as JSON in argv[1])."""
    args = json.loads(sys.argv[1])
    _write_batches(Connection(args["data_fd"], writable=False), Connection(args["report_fd"], readable=False),
                   args["trace_path"], args["telemetry"], args.get("twin"))


def _start_twin(twin: Mapping[str, Any] | None):
    """The model's twin for the writer, its kernels loaded (None when the run has none)."""
    if not twin:
        return None
    import sim
    from rig.hil.twin import Twin
    model = Twin(sim.params_from_dict(dict(twin["car"]), source="run.json car"))
    model.warm_up()
    return model


def _write_batches(reader, report, trace_path: str, telemetry: dict, twin: Mapping[str, Any] | None = None) -> None:
    """The record writer process: batches from `reader` to trace.arrow and Rerun until EOF or b"".

    With a twin: after each batch is written, and only while no batch is waiting in the pipe, the twin
    advances on the inputs kept for it (rig.hil.twin.twin_columns); more than rig.hil.twin.BACKLOG_BATCHES
    behind, it is dropped for the rest of the run. Trace rows are never what waits."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the loop's to handle; this process ends at EOF
    with contextlib.suppress(OSError):
        os.nice(5)
    errors: list[str] = []
    rows = 0
    try:
        trace_file = pa.OSFile(trace_path, "wb")
        trace = pa.ipc.new_stream(trace_file, TRACE_SCHEMA)
        tel = None
        if telemetry:
            from rig.hil.telemetry import Telemetry
            tel = Telemetry(**telemetry)
        model = _start_twin(twin) if tel is not None else None
        warm_up_arrow()
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which refuses to start the run
        report.send({"error": f"{type(exc).__name__}: {exc}"})
        return
    trace_kind = "arrow-ipc-stream"
    report.send({"ready": True, "serve_uri": tel.serve_uri if tel else None})
    backlog: deque[dict] = deque()
    backlog_max = 0

    def run_twin(columns: dict) -> None:
        step = model.feed(columns)
        if step is not None and len(step):
            try:
                tel.send_twin(step)
            except Exception as exc:  # noqa: BLE001 - Rerun trouble must not stop the trace
                errors.append(f"rerun (twin): {type(exc).__name__}: {exc}")

    while True:
        if backlog and not reader.poll(0):  # nothing waiting: the twin's turn
            run_twin(backlog.popleft())
            continue
        try:
            payload = reader.recv_bytes()
        except (EOFError, OSError):
            break  # the loop's process is gone: close the files as they are
        if not payload:
            break
        columns = columns_of(rows_from_bytes(payload))
        try:
            trace.write_batch(record_batch(columns))
            trace_file.flush()
            rows += len(columns["tick"])
        except (OSError, pa.ArrowException) as exc:
            errors.append(f"trace.arrow: {exc}")
        if tel is not None:
            try:
                tel.send_now(columns)
            except Exception as exc:  # noqa: BLE001 - Rerun trouble must not stop the trace
                errors.append(f"rerun: {type(exc).__name__}: {exc}")
        if model is not None and model.status in ("waiting", "running"):
            from rig.hil.twin import BACKLOG_BATCHES, twin_columns
            backlog.append(twin_columns(columns))
            backlog_max = max(backlog_max, len(backlog))
            if len(backlog) > BACKLOG_BATCHES:
                model.drop(f"the twin fell {len(backlog)} trace batches behind the record (limit {BACKLOG_BATCHES})")
                backlog.clear()
    while backlog and model.status in ("waiting", "running"):  # the loop has finished: catch up
        run_twin(backlog.popleft())
    twin_summary = None
    if model is not None:
        model.finish()
        twin_summary = {**model.summary(), "backlog_max_batches": backlog_max,
                        "rerun_samples": tel.twin_rows_sent if tel is not None else 0}
    for what, closer in (("trace.arrow", trace.close), ("trace.arrow", trace_file.close),
                         ("rerun", tel.close if tel else None)):
        if closer is None:
            continue
        try:
            closer()
        except Exception as exc:  # noqa: BLE001
            errors.append(f"closing {what}: {exc}")
    try:  # the closed stream becomes an IPC file (random access, feather.read_table)
        trace_format.stream_to_file(trace_path)
        trace_kind = "arrow-ipc-file"
    except (OSError, pa.ArrowException) as exc:
        errors.append(f"trace.arrow left as an IPC stream: {exc}")
    with contextlib.suppress(OSError):
        report.send({"trace_rows": rows, "trace_format": trace_kind, "errors": errors[:20], "twin": twin_summary})


class RunRecorder:
    """One run directory: frames.log as frames pass, trace and Rerun via a BatchWriter, run.json."""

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
        self.channel = log_channel_name(channel)
        if dbc_text is None:
            import firmware_proto
            dbc_text = firmware_proto.dbc_text()
        files = FilesRecord(frames_log=FILES["frames_log"], trace=FILES["trace"], trace_format="arrow-ipc-stream",
                            rrd=FILES["rrd"] if telemetry is not None else None)
        self.record = dataclasses.replace(record, status="running", dbc=write_dbc(self.dir, dbc_text), files=files)
        self.frames_written = 0
        self._closed = False
        write_run(self.dir, self.record)
        self._log_file = open(self.path(FILES["frames_log"]), "w", encoding="ascii", buffering=1 << 16)
        self._log = can.CanutilsLogWriter(self._log_file, channel=self.channel)
        tel = None if telemetry is None else {"rrd_path": str(self.path(FILES["rrd"])), "epoch0_s": clock0.epoch_s,
                                              **telemetry}
        self.twin = bool(twin and telemetry is not None)
        self.writer = BatchWriter(self.path(FILES["trace"]), tel,
                                  twin={"car": dict(self.record.car.params)} if self.twin else None)

    @property
    def metadata(self) -> dict:
        """run.json as a dict (RunRecord.to_dict)."""
        return self.record.to_dict()

    def path(self, name: str) -> Path:
        return self.dir / name

    def log_frame(self, msg: can.Message, t_mono_ns: int, is_rx: bool) -> None:
        """Append one frame with its epoch timestamp (from the monotonic instant it passed the rig)."""
        msg.timestamp = self.clock0.epoch(t_mono_ns)
        msg.is_rx = is_rx
        msg.channel = self.channel
        self._log.on_message_received(msg)
        self.frames_written += 1

    def flush_frames(self) -> None:
        """Push buffered log lines to the OS (survives the process dying)."""
        self._log_file.flush()

    def write_trace(self, columns: Mapping[str, np.ndarray]) -> None:
        """Hand one batch of trace columns to the writer process."""
        self.writer.send_rows(rows_of(columns))

    def write_rows(self, rows: np.ndarray) -> None:
        """Hand one batch of trace rows (runformat.trace_schema.TRACE_DTYPE, as TraceBuffer.rows) to the writer."""
        self.writer.send_rows(rows)

    def close(self, status: str, final: Mapping[str, Any], convert_blf: bool = True) -> dict:
        """Close the files, convert frames.log to BLF, rewrite run.json with the status; returns it as a dict.

        `final`: ended_utc, t0_epoch_s and t0_mono_s go to their run.json fields, the rest are results."""
        if self._closed:
            return self.metadata
        self._closed = True
        errors = []
        for closer in (self._log_file.flush, self._log_file.close):
            try:
                closer()
            except (OSError, ValueError) as exc:
                errors.append(f"frames.log: {exc}")
        writer_report = self.writer.close()
        errors.extend(writer_report.get("errors", []))
        files = dataclasses.replace(self.record.files, trace_format=writer_report.get("trace_format",
                                                                                      self.record.files.trace_format))
        results = {k: v for k, v in final.items() if k not in ("ended_utc", "t0_epoch_s", "t0_mono_s", "software")}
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
        self.record = dataclasses.replace(
            self.record, status=status, files=files, results={**self.record.results, **results}, twin=twin,
            software={**self.record.software, **final.get("software", {})},  # the car's FW_IDENT, known at the end
            **{k: final[k] for k in ("ended_utc", "t0_epoch_s", "t0_mono_s") if k in final})
        write_run(self.dir, self.record)
        return self.metadata


def convert_log_to_blf(log_path: Path, blf_path: Path) -> int:
    """Copy every frame of a candump .log into a BLF file (python-can) on BLF channel 1 (a run has one
    bus; python-can would otherwise take the channel number from the interface name's digits)."""
    n = 0
    with can.BLFWriter(str(blf_path)) as writer:
        for msg in can.CanutilsLogReader(str(log_path)):
            msg.channel = 0
            writer.on_message_received(msg)
            n += 1
    return n


class _BatchMF4Writer(can.io.MF4Writer):
    """python-can's MF4Writer, fed classic data frames a whole array at a time (one asammdf extend per
    chunk instead of one per frame: ~270 us a frame one by one here, 60,000 frames in 16 s). The file's
    layout is the writer's own (its CAN_DataFrame group), so python-can's MF4Reader reads it; its start
    time is the first frame's, so the stored offsets are small and positive."""

    def set_start(self, epoch_s: float) -> None:
        start = dt.datetime.fromtimestamp(epoch_s, dt.timezone.utc)
        self._mdf.header.start_time = start
        self.last_timestamp = self._start_time = start.timestamp()

    def write_data_frames(self, t_s: np.ndarray, ids: np.ndarray, data: np.ndarray, dlc: np.ndarray,
                          is_rx: np.ndarray) -> None:
        from can.io.mf4 import STD_DTYPE
        rows = np.zeros(len(t_s), dtype=STD_DTYPE)
        rows["CAN_DataFrame.ID"] = ids
        rows["CAN_DataFrame.DLC"] = dlc
        rows["CAN_DataFrame.DataLength"] = dlc
        rows["CAN_DataFrame.DataBytes"][:, :8] = data
        rows["CAN_DataFrame.Dir"] = np.where(is_rx, 0, 1)
        self._mdf.extend(0, [(np.asarray(t_s, np.float64) - self._start_time, None), (rows, None)])


def convert_log_to_mf4(log_path: Path, mf4_path: Path, chunk: int = 20_000) -> int:
    """Copy every frame of a candump .log into an ASAM MF4 file (python-can's MF4Writer layout, channel 0);
    classic 11-bit data frames in chunks, any other frame one by one."""
    n = 0
    with _BatchMF4Writer(str(mf4_path)) as writer:
        buf: list[can.Message] = []

        def flush() -> None:
            if buf:
                writer.write_data_frames(np.array([m.timestamp for m in buf]), np.array([m.arbitration_id for m in buf]),
                                         np.array([bytes(m.data).ljust(8, b"\0") for m in buf], dtype="S8")
                                         .view(np.uint8).reshape(-1, 8),
                                         np.array([len(m.data) for m in buf]), np.array([m.is_rx for m in buf]))
                buf.clear()
        for msg in can.CanutilsLogReader(str(log_path)):
            if n == 0:
                writer.set_start(msg.timestamp)
            msg.channel = 0
            if msg.is_error_frame or msg.is_remote_frame or msg.is_fd or msg.is_extended_id or len(msg.data) > 8:
                flush()
                writer.on_message_received(msg)
            else:
                buf.append(msg)
                if len(buf) >= chunk:
                    flush()
            n += 1
        flush()
    return n


CONVERTERS = {"blf": convert_log_to_blf, "mf4": convert_log_to_mf4}


def read_frames(path: str | Path) -> list[can.Message]:
    """Every frame of a .log/.blf/.asc file (python-can LogReader)."""
    return list(can.LogReader(str(path)))


def run_json(run_dir: str | Path) -> dict:
    """The run.json of a run directory, as a dict (read and checked by runformat.run)."""
    from runformat.run import read_run
    return read_run(run_dir).to_dict()

