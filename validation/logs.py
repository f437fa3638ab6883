"""Read any CAN log python-can reads (candump `.log`, `.asc`, `.blf`, ASAM `.mf4`, PEAK `.trc`, `.csv`, SQLite `.db`)
and candump's screen output with any of its timestamp styles (-ta, -tA, -td, -tz) into arrays grouped by frame ID.

    log = read_log("runs/.../frames.log")
    imu = log.frames[0x100]            # FrameArrays: t_s (N,), data (N, 8) uint8, dlc (N,), is_rx (N,)
    log.skipped                        # {"truncated_lines": 1, "error_frames": 0, ...}

python-can parses the file; this module adds the bookkeeping a crashed or damaged run needs: a
text log whose last line is cut short (no newline, as a crash or pulled cable leaves it) is read
up to that line and the cut line is counted; any other unreadable line or record raises LogError
naming the file and the line (text logs) or the frame index (binary logs); a truncated or damaged
MF4 (python-can's MF4Reader, asammdf) is one LogError naming the file. A `.log` whose first frame line
is not candump -L's `(time) channel ID#DATA` is read as candump's screen format with timestamps
(`(1700000000.000000)  vcan0  101   [7]  ...`, -ta; `(2023-11-14 22:13:20.000000)`, -tA, local time;
`(000.001000)` from the first frame, -tz, or from the previous one, -td, both summed onto t = 0; the
`RX - -`/`TX - -` of -x gives the direction); screen output without timestamps is refused, since
the analysis needs times. The formats python-can reads without special handling here (`.trc`,
`.csv`, `.db`) go through can.LogReader. Only classic data frames with
11-bit IDs are kept; error, remote, extended-ID and FD frames are counted and skipped.
"""
from __future__ import annotations

import datetime as _dt
import gc
import re
import sys

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import can
import numpy as np

from rollover.errors import InputError

TEXT_SUFFIXES = (".log", ".asc")
GENERIC_SUFFIXES = (".trc", ".csv", ".db")  # python-can's can.LogReader, no special handling
SUFFIXES = (".log", ".asc", ".blf", ".mf4", *GENERIC_SUFFIXES)
SKIP_KINDS = ("truncated_lines", "error_frames", "remote_frames", "extended_id", "fd_frames")


class LogError(InputError, ValueError):
    """A log that cannot be read as expected; the message names the file and where."""


@dataclass(frozen=True)
class FrameArrays:
    """All frames of one ID in log order: times, payloads padded to 8 bytes, lengths, direction."""

    frame_id: int
    t_s: np.ndarray  # (N,) float64, the log's timestamps (epoch seconds for a rig run)
    data: np.ndarray  # (N, 8) uint8, zero-padded past dlc
    dlc: np.ndarray  # (N,) uint8
    is_rx: np.ndarray  # (N,) bool; frames the logging node sent are False

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass(frozen=True)
class CanLog:
    """A whole log grouped by frame ID, with counts of what was skipped and why."""

    path: Path
    frames: Mapping[int, FrameArrays]
    skipped: Mapping[str, int]

    @property
    def n_frames(self) -> int:
        """Classic data frames kept."""
        return sum(len(f) for f in self.frames.values())

    @property
    def t_range_s(self) -> tuple[float, float]:
        """(first, last) timestamp over all kept frames."""
        firsts = [f.t_s[0] for f in self.frames.values() if len(f)]
        lasts = [f.t_s[-1] for f in self.frames.values() if len(f)]
        if not firsts:
            raise LogError(f"{self.path}: no CAN data frames")
        return float(min(firsts)), float(max(lasts))


class _CountingLines:
    """A text file seen line by line by python-can's reader, counting lines so errors can name them."""

    def __init__(self, lines: list[str]):
        self._lines = lines
        self.line_no = 0  # 1-based number of the line last handed out

    def __iter__(self) -> Iterator[str]:
        return self

    def __next__(self) -> str:
        if self.line_no >= len(self._lines):
            raise StopIteration
        self.line_no += 1
        return self._lines[self.line_no - 1]

    def readline(self) -> str:
        return next(self, "")

    def close(self) -> None:
        pass


class _Collector:
    """Accumulates kept frames and skip counts while a reader streams messages."""

    def __init__(self):
        self.t: list[float] = []
        self.ids: list[int] = []
        self.dlc: list[int] = []
        self.rx: list[bool] = []
        self.payload = bytearray()
        self.skipped = dict.fromkeys(SKIP_KINDS, 0)

    def add(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.skipped["error_frames"] += 1
        elif msg.is_remote_frame:
            self.skipped["remote_frames"] += 1
        elif msg.is_extended_id:
            self.skipped["extended_id"] += 1
        elif msg.is_fd or len(msg.data) > 8:
            self.skipped["fd_frames"] += 1
        else:
            data = bytes(msg.data)
            self.t.append(float(msg.timestamp))
            self.ids.append(int(msg.arbitration_id))
            self.dlc.append(len(data))
            self.rx.append(bool(msg.is_rx))
            self.payload += data.ljust(8, b"\0")

    def result(self, path: Path) -> CanLog:
        t = np.asarray(self.t, dtype=np.float64)
        ids = np.asarray(self.ids, dtype=np.int64)
        data = np.frombuffer(bytes(self.payload), dtype=np.uint8).reshape(-1, 8)
        dlc = np.asarray(self.dlc, dtype=np.uint8)
        rx = np.asarray(self.rx, dtype=bool)
        frames = {}
        for fid in np.unique(ids):
            sel = np.flatnonzero(ids == fid)
            sel = sel[np.argsort(t[sel], kind="stable")]
            frames[int(fid)] = FrameArrays(int(fid), t[sel], np.ascontiguousarray(data[sel]), dlc[sel], rx[sel])
        return CanLog(path, MappingProxyType(frames), MappingProxyType(dict(self.skipped)))


def read_log(path: str | Path) -> CanLog:
    """Read a candump .log, .asc or .blf file into per-ID arrays (see the module docstring)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise LogError(f"{path}: unsupported log format {suffix!r}; expected one of {', '.join(SUFFIXES)}")
    if not path.is_file():
        raise LogError(f"{path}: log file does not exist")
    collector = _Collector()
    if suffix in TEXT_SUFFIXES:
        _read_text(path, suffix, collector)
    elif suffix == ".mf4":
        _read_mf4(path, collector)
    elif suffix in GENERIC_SUFFIXES:
        _read_generic(path, collector)
    else:
        _read_binary(path, collector)
    return collector.result(path)


def _read_text(path: Path, suffix: str, collector: _Collector) -> None:
    """Stream a text log through python-can, resuming after nothing: any bad line but a cut last one is fatal."""
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise LogError(f"{path}: line {line}: not UTF-8 text; expected a {suffix} CAN log") from None
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith(("\n", "\r")):
        lines.pop()  # cut short by a crash: everything before it is whole
        collector.skipped["truncated_lines"] += 1
    if suffix == ".log" and _is_screen_format(lines):
        _read_candump_screen(path, lines, collector)
        return
    counter = _CountingLines(lines)
    reader_cls = can.CanutilsLogReader if suffix == ".log" else can.ASCReader
    try:
        reader = reader_cls(counter)  # type: ignore[arg-type]
        for msg in reader:
            collector.add(msg)
    except Exception as exc:  # python-can raises ValueError, IndexError, ... on a malformed line
        bad = lines[counter.line_no - 1].rstrip("\r\n") if counter.line_no else ""
        expected = ("'(timestamp) channel ID#DATA [R|T]' (candump -L)" if suffix == ".log"
                    else "a Vector ASC record")
        raise LogError(f"{path}: line {counter.line_no}: cannot parse {bad[:80]!r} "
                       f"({type(exc).__name__}: {exc}); expected {expected}") from None


_LOG_LINE = re.compile(r"^\(\d+\.\d+\)\s+\S+\s+[0-9A-Fa-f]+#")
_SCREEN_LINE = re.compile(
    r"^\s*\((?P<ts>[^)]*)\)\s+(?P<channel>\S+)\s+(?:(?P<dir>[RT]X)\s+\S+\s+\S+\s+)?"
    r"(?P<id>[0-9A-Fa-f]+)\s+\[(?P<len>\d+)\]\s*(?P<rest>.*?)\s*$")
_SCREEN_NO_TIME = re.compile(r"^\s*\S+\s+(?:[RT]X\s+\S+\s+\S+\s+)?[0-9A-Fa-f]+\s+\[\d+\]")
_DATE_TS = re.compile(r"^\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}\.\d+$")


def _is_screen_format(lines: list[str]) -> bool:
    """True when the first frame line is candump's screen format (not -L's `(time) channel ID#DATA`)."""
    first = next((ln for ln in lines if ln.strip()), "")
    return not _LOG_LINE.match(first) and bool(_SCREEN_LINE.match(first) or _SCREEN_NO_TIME.match(first))


def _read_candump_screen(path: Path, lines: list[str], collector: _Collector) -> None:
    """candump's screen format with -ta, -tA, -td or -tz timestamps (see the module docstring)."""
    rows = []
    for no, line in enumerate(lines, 1):
        if not line.strip():
            continue
        m = _SCREEN_LINE.match(line)
        if m is None:
            what = ("a line without a timestamp: record with candump -L (log file) or -ta/-tA/-td/-tz"
                    if _SCREEN_NO_TIME.match(line) else "candump's screen format '(time)  channel  ID   [len]  bytes'")
            raise LogError(f"{path}: line {no}: cannot parse {line.rstrip()[:80]!r}; expected {what}")
        rows.append((no, m))
    times = _screen_times(path, rows)
    for (no, m), t in zip(rows, times):
        rest = m["rest"].split("'")[0].strip()  # -a appends the bytes as ASCII in quotes
        ident = int(m["id"], 16)
        dlc = int(m["len"])
        extended = len(m["id"]) > 3
        if rest.startswith("remote request"):
            collector.add(can.Message(timestamp=t, arbitration_id=ident, is_extended_id=extended,
                                      is_remote_frame=True, dlc=dlc))
            continue
        try:
            data = bytes(int(b, 16) for b in rest.split()) if rest else b""
        except ValueError:
            raise LogError(f"{path}: line {no}: cannot parse the data bytes {rest[:40]!r}; expected hex bytes "
                           f"separated by spaces") from None
        if len(data) != dlc:
            raise LogError(f"{path}: line {no}: {len(data)} data bytes where the length says [{dlc}]")
        if extended and ident & 0x20000000:  # candump prints an error frame with CAN_ERR_FLAG in its ID
            collector.skipped["error_frames"] += 1
            continue
        collector.add(can.Message(timestamp=t, arbitration_id=ident, is_extended_id=extended, data=data,
                                  is_rx=m["dir"] != "TX", is_fd=dlc > 8, channel=m["channel"]))


def _screen_times(path: Path, rows) -> list[float]:
    """Seconds of each line: -tA dates (local time) and -ta epoch seconds as they are; -tz (from zero, never
    decreasing) as it is; -td (since the previous frame; both start at 0) summed."""
    stamps = [m["ts"] for _, m in rows]
    if stamps and all(_DATE_TS.match(ts) for ts in stamps):
        return [_dt.datetime.strptime(ts, "%Y-%m-%d %H:%M:%S.%f").timestamp() for ts in stamps]
    values = []
    for (no, _), ts in zip(rows, stamps):
        try:
            values.append(float(ts))
        except ValueError:
            raise LogError(f"{path}: line {no}: timestamp {ts!r} is neither seconds nor a date; expected one "
                           f"timestamp style of candump's -ta, -tA, -td or -tz throughout") from None
    v = np.asarray(values)
    if v.size == 0 or v[0] > 0.0 or np.all(np.diff(v) >= 0):  # -ta (epoch) or -tz: times as printed
        return values
    return list(np.cumsum(v))  # -td


def _read_generic(path: Path, collector: _Collector) -> None:
    """A format python-can reads (can.LogReader by suffix) without special handling here."""
    count = 0
    try:
        with can.LogReader(str(path)) as reader:
            for msg in reader:
                collector.add(msg)
                count += 1
    except Exception as exc:  # python-can raises ValueError, IndexError, sqlite3 errors ... on a damaged file
        first = str(exc).splitlines()[0][:160] if str(exc) else ""
        raise LogError(f"{path}: unreadable {path.suffix} log after frame {count} ({type(exc).__name__}: {first}); "
                       f"expected a complete log python-can's {path.suffix} reader reads") from None


def _read_binary(path: Path, collector: _Collector) -> None:
    """Stream a BLF log through python-can; a damaged object raises LogError with the frame index."""
    count = 0
    try:
        with can.BLFReader(str(path)) as reader:
            actual = path.stat().st_size
            if reader.file_size and actual < reader.file_size:
                raise LogError(f"{path}: truncated BLF file: {actual} bytes of the {reader.file_size} its header "
                               f"declares; expected a complete BLF file (frames.blf is written only when a run "
                               f"closes cleanly; read frames.log instead)")
            for msg in reader:
                collector.add(msg)
                count += 1
    except LogError:
        raise
    except Exception as exc:
        raise LogError(f"{path}: unreadable BLF data after frame {count} ({type(exc).__name__}: {exc}); "
                       f"expected a complete BLF file (frames.blf is written only when a run closes cleanly)") \
            from None


MF4_MAGIC = b"MDF     "


def _read_mf4(path: Path, collector: _Collector) -> None:
    """Stream an ASAM MF4 log through python-can's MF4Reader; anything unreadable is one LogError."""
    expected = "expected a complete ASAM MF4 bus log (frames.mf4 is written only when a run closes cleanly; " \
               "read frames.log instead)"
    with open(path, "rb") as f:
        head = f.read(64)
    if len(head) < 64 or not head.startswith(MF4_MAGIC):
        raise LogError(f"{path}: not an MDF file ({len(head)} bytes, starts {head[:8]!r}); {expected}")
    count = 0
    try:
        import asammdf  # noqa: F401 - python-can's MF4Reader needs it; say so by name if it is missing
    except ImportError:
        raise LogError(f"{path}: reading MF4 needs the asammdf package (pip install asammdf)") from None
    error = None
    hook = sys.unraisablehook  # asammdf's MDF4.__del__ fails on a half-built object: not the user's news
    sys.unraisablehook = lambda _: None
    try:
        try:
            reader = can.io.MF4Reader(str(path))
            try:
                for msg in reader:
                    collector.add(msg)
                    count += 1
            finally:
                reader.stop()
        except Exception as exc:  # asammdf raises many kinds on a damaged file
            first = str(exc).splitlines()[0][:160] if str(exc) else ""
            error = f"{path}: unreadable MF4 data after frame {count} ({type(exc).__name__}: {first}); {expected}"
        gc.collect()
    finally:
        sys.unraisablehook = hook
    if error is not None:
        raise LogError(error)
