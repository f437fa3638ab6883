"""The trace writer: a child process that appends the loop's trace batches to trace.arrow and sends them to Rerun.

    writer = BatchWriter(run_dir / "trace.arrow", telemetry={...} or None, twin={"car": params} or None)
    writer.send_rows(buffer.rows())     # a TRACE_DTYPE batch's bytes into a pipe: ~5 us for 100 rows
    report = writer.close()             # {"trace_rows", "trace_format", "errors", "twin"}

Why a process: Arrow and Rerun encoding of a ~100 ms batch cost 0.3-1.1 ms, more than the 1 kHz loop's
slack, and in the loop's interpreter they hold its GIL. Here the loop pays for the batch's bytes and one
pipe write; the child splits the rows into columns (runformat.trace_schema.columns_of), appends an Arrow
record batch to the IPC stream (crash-safe: every batch written stays readable), sends the columns to
Rerun (rig.hil.telemetry), optionally runs the model's twin (rig.hil.twin) behind them, and at the end
rewrites the stream as an IPC file (runformat.trace). The file's contract is docs/run-format.md.

The child is a fresh interpreter running this module (`writer_main`), which imports numpy, pyarrow and
runformat only (python-can is the recorder's, not the writer's): its imports take 0.64-0.78 of the whole
recorder's (0.90 s against 1.40 s, and 2.96 s against 3.80 s, best of 3, on a loaded 2-core machine).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import struct
import subprocess
import sys
import termios
import time
from collections import deque
from collections.abc import Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from runformat import trace as trace_format
from runformat.run import TwinStatus
from runformat.trace_schema import TRACE_DTYPE, TRACE_SCHEMA, columns_of, record_batch, rows_from_bytes, warm_up_arrow

_TWIN_GOING = (TwinStatus.WAITING, TwinStatus.RUNNING)  # a twin still fed batches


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
        main = "import rig.hil.record_writer as w; w.writer_main()"
        self.process = subprocess.Popen([sys.executable, "-c", main, args],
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
        if model is not None and model.status in _TWIN_GOING:
            from rig.hil.twin import BACKLOG_BATCHES, twin_columns
            backlog.append(twin_columns(columns))
            backlog_max = max(backlog_max, len(backlog))
            if len(backlog) > BACKLOG_BATCHES:
                model.drop(f"the twin fell {len(backlog)} trace batches behind the record (limit {BACKLOG_BATCHES})")
                backlog.clear()
    while backlog and model.status in _TWIN_GOING:  # the loop has finished: catch up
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
