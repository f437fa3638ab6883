"""Reading a run directory back: its trace, its frames and its run.json, for tests, benches and tools.

    table = read_trace(run_dir / "trace.arrow")   # pyarrow.Table, IPC file or a crashed run's stream
    frames = read_frames(run_dir / "frames.log")  # list[can.Message]: .log, .blf or .asc
    doc = run_json(run_dir)                       # run.json as a dict, checked by runformat.run

Thin on purpose: the format's one reader is runformat (run.json: runformat.run, trace.arrow:
runformat.trace; docs/run-format.md), and validation reads run directories through it too. python-can is
imported only when frames are read.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

from runformat import trace as trace_format
from runformat.run import read_run
from runformat.trace_schema import TRACE_SCHEMA

if TYPE_CHECKING:
    import can


def read_trace(path: str | Path) -> pa.Table:
    """Every complete batch of a trace.arrow, IPC file or stream (runformat.trace.read_trace)."""
    return trace_format.read_trace(path, TRACE_SCHEMA)


def read_frames(path: str | Path) -> list[can.Message]:
    """Every frame of a .log/.blf/.asc file (python-can LogReader)."""
    import can
    return list(can.LogReader(str(path)))


def run_json(run_dir: str | Path) -> dict:
    """The run.json of a run directory, as a dict (read and checked by runformat.run)."""
    return read_run(run_dir).to_dict()
