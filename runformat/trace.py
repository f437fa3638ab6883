"""trace.arrow: the per-tick trace of a run, an Arrow IPC file once the run has closed.

    table = read_trace(run_dir / "trace.arrow")            # either format, a crashed run's too
    table = pyarrow.feather.read_table(run_dir / "trace.arrow")     # a cleanly closed run
    table = pyarrow.ipc.open_file(run_dir / "trace.arrow").read_all()

While the run goes the record writer appends one record batch per ~100 ms as an Arrow IPC *stream*
(a stream has no footer, so every batch written is readable even if the process dies mid-run);
when the run closes, `stream_to_file` rewrites it in place as an IPC *file* (random access, the
footer pandas, polars, DuckDB and `feather.read_table` expect) and run.json's `files.trace_format`
says which one is on disk. A run that crashed keeps the stream: read it with
`pyarrow.ipc.open_stream`, or with `read_trace`, which drops a half-written last batch.
"""
from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa

FILE_MAGIC = b"ARROW1"


def trace_format(path: str | Path) -> str:
    """"arrow-ipc-file" or "arrow-ipc-stream", from the first bytes."""
    with open(path, "rb") as f:
        return "arrow-ipc-file" if f.read(6) == FILE_MAGIC else "arrow-ipc-stream"


def read_trace(path: str | Path, empty_schema: pa.Schema | None = None) -> pa.Table:
    """Every complete batch of a trace, IPC file or stream (a truncated stream tail is dropped, not an error)."""
    path = Path(path)
    if os.path.getsize(path) == 0:  # the writer had not written its first batch (the schema goes with it)
        if empty_schema is None:
            raise ValueError(f"{path}: empty trace file")
        return empty_schema.empty_table()
    if trace_format(path) == "arrow-ipc-file":
        try:
            with pa.memory_map(str(path), "r") as f:
                return pa.ipc.open_file(f).read_all()
        except pa.ArrowInvalid as exc:
            raise ValueError(f"{path}: damaged Arrow IPC file ({exc})") from None
    batches = []
    with pa.OSFile(str(path), "rb") as f:
        try:
            reader = pa.ipc.open_stream(f)
        except pa.ArrowInvalid as exc:
            raise ValueError(f"{path}: neither an Arrow IPC file nor a stream ({exc})") from None
        schema = reader.schema
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                break
            except (pa.ArrowInvalid, OSError):
                break  # a crash mid-batch: everything before it is kept
    return pa.Table.from_batches(batches, schema=schema)


def stream_to_file(path: str | Path) -> int:
    """Rewrite the IPC stream at `path` as an IPC file, atomically (same batches); returns the row count."""
    path = Path(path)
    if trace_format(path) == "arrow-ipc-file":
        return int(pa.ipc.open_file(str(path)).read_all().num_rows)
    tmp = path.with_name(path.name + ".tmp")
    rows = 0
    with pa.OSFile(str(path), "rb") as src:
        reader = pa.ipc.open_stream(src)
        with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, reader.schema) as writer:
            while True:
                try:
                    batch = reader.read_next_batch()
                except StopIteration:
                    break
                except (pa.ArrowInvalid, OSError):
                    break
                writer.write_batch(batch)
                rows += batch.num_rows
    os.replace(tmp, path)
    return rows
