"""A run's frame logs: frames.log written as frames pass, and its BLF and MF4 copies made when the run closes.

    log = FramesLog(run_dir / "frames.log", "vcan0", clock0)
    log.write(msg, t_mono_ns, is_rx=True)   # one candump -L line, epoch time from the monotonic instant
    log.flush()                             # buffered lines to the OS (the loop's slack, every ~100 ms)
    CONVERTERS["blf"](run_dir / "frames.log", run_dir / "frames.blf")   # -> frames copied

frames.log is the run's crash-safe primary (docs/run-format.md): a line per frame in candump -L format
(python-can's CanutilsLogWriter), which survives the process dying up to the last flush. The copies are
made from it at close, never live: a frame-at-a-time BLF or MF4 writer beside a 1 kHz loop costs more than
its slack (MF4 one frame at a time: ~270 us a frame here). Imports python-can, which the trace writer
process (rig.hil.record_writer) never needs.
"""
from __future__ import annotations

import datetime as dt
import re
from pathlib import Path
from typing import TextIO

import can
import numpy as np

from rig.hil.record_dir import Clock0

LOG_FORMATS = ("blf", "mf4")  # converted from frames.log when a run closes


def log_channel_name(channel: str) -> str:
    """A channel token candump and can-utils accept (an interface-like name) for the log's lines."""
    return channel if re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]{0,14}", channel) else "can0"


class FramesLog:
    """frames.log of one run: every frame received and sent, stamped with epoch time derived from the
    monotonic instant it passed the rig (so the log's times never step with the wall clock)."""

    def __init__(self, path: Path, channel: str, clock0: Clock0):
        self.channel = log_channel_name(channel)
        self.clock0 = clock0
        self.written = 0
        self._file: TextIO = open(path, "w", encoding="ascii", buffering=1 << 16)
        self._writer = can.CanutilsLogWriter(self._file, channel=self.channel)

    def write(self, msg: can.Message, t_mono_ns: int, is_rx: bool) -> None:
        """Append one frame with its epoch timestamp (from the monotonic instant it passed the rig)."""
        msg.timestamp = self.clock0.epoch(t_mono_ns)
        msg.is_rx = is_rx
        msg.channel = self.channel
        self._writer.on_message_received(msg)
        self.written += 1

    def flush(self) -> None:
        """Push buffered lines to the OS (survives the process dying)."""
        self._file.flush()

    def close(self) -> list[str]:
        """Flush and close; the problems met, one line each (a run's record keeps them, the run goes on)."""
        errors = []
        for closer in (self._file.flush, self._file.close):
            try:
                closer()
            except (OSError, ValueError) as exc:
                errors.append(f"frames.log: {exc}")
        return errors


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
