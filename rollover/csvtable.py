"""The project's one reader of measurement CSV files: a header line, then one row per reading.

    table = read_table(path, ("wheel", "duty"))           # CsvTable; the named columns must be in the header
    for row in table.rows:
        duty = table.number(row, "duty", 0.0, 1.0)         # a finite number in [0, 1], else one line naming it
    times = table.column("t_s")                            # every row's value of one column

The rig's calibration files (rig.hil.calibrate), `rig car decay`'s roll trace and sim's steering profiles
(`--maneuver FILE.csv`) read through it, so a missing file, a missing column, a ragged row or a bad number
reads the same everywhere: one line (CsvError, a ConfigError) naming the file, the line, the column, the
value and what was expected. Cells and header names are stripped of surrounding blanks; blank lines are
skipped and do not shift the line numbers, which are the file's own (1 = the header). Lives in the base
package so that sim, which must not import rig, shares it.
"""
from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from rollover.settings import ConfigError


class CsvError(ConfigError):
    """A CSV file that cannot be used; the message names the file and, where it is one, the line and column."""


@dataclass(frozen=True)
class CsvRow:
    """One data row: its line in the file and its cells by column name."""

    line: int
    cells: Mapping[str, str]


@dataclass(frozen=True)
class CsvTable:
    """A CSV file read: its header and its data rows."""

    path: Path
    header: tuple[str, ...]
    rows: tuple[CsvRow, ...]

    def has(self, column: str) -> bool:
        return column in self.header

    def need(self, *columns: str) -> None:
        """CsvError naming the first of `columns` the header lacks."""
        missing = [c for c in columns if c not in self.header]
        if missing:
            raise CsvError(f"{self.path}: no column {missing[0]!r}; the header has "
                           f"{', '.join(self.header) or 'nothing'}")

    def number(self, row: CsvRow, column: str, lo: float = -math.inf, hi: float = math.inf,
               allow_inf: bool = False) -> float:
        """The row's cell in `column` as a number in [lo, hi] (NaN never; +-inf only if allow_inf)."""
        self.need(column)
        text = row.cells[column]
        where = f"{self.path}: line {row.line}, column {column!r}"
        try:
            value = float(text)
        except ValueError:
            raise CsvError(f"{where}: expected a number, got {text!r}") from None
        if math.isnan(value) or (math.isinf(value) and not allow_inf):
            raise CsvError(f"{where}: expected a finite number, got {text!r}")
        if not lo <= value <= hi:
            raise CsvError(f"{where}: expected {lo:g}..{hi:g}, got {text!r}")
        return value

    def column(self, column: str, lo: float = -math.inf, hi: float = math.inf) -> tuple[float, ...]:
        """Every row's number in `column` (see number)."""
        return tuple(self.number(row, column, lo, hi) for row in self.rows)


def read_table(path: str | Path, columns: Sequence[str] = (), *, exact: bool = False, min_rows: int = 1,
               what: str = "a CSV file with a header") -> CsvTable:
    """The CSV file at `path`: its header must hold `columns` (exactly them, in order, if `exact`), every data row
    as many fields as the header, and at least `min_rows` data rows; `what` says what the file should be."""
    path = Path(path)
    if "\0" in str(path):
        raise CsvError(f"{str(path)!r}: not a usable file name (it holds a NUL byte); expected {what}")
    header: tuple[str, ...] | None = None
    rows: list[CsvRow] = []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.reader(f, strict=True)
            for fields in reader:
                if not any(c.strip() for c in fields):
                    continue
                cells = [c.strip() for c in fields]
                if header is None:
                    header = tuple(cells)
                    _check_header(path, reader.line_num, header, columns, exact)
                    continue
                if len(cells) != len(header):
                    raise CsvError(f"{path}: line {reader.line_num}: {','.join(fields)!r} has {len(cells)} fields; "
                                   f"expected {len(header)} ({','.join(header)})")
                rows.append(CsvRow(reader.line_num, dict(zip(header, cells))))
    except FileNotFoundError:
        raise CsvError(f"{path}: no such file; expected {what}") from None
    except UnicodeDecodeError:
        raise CsvError(f"{path}: not UTF-8 text; expected {what}") from None
    except csv.Error as exc:
        raise CsvError(f"{path}: line {reader.line_num}: not CSV ({exc}); expected {what}") from None
    except OSError as exc:
        raise CsvError(f"{path}: cannot read: {exc.strerror or exc}; expected {what}") from None
    if header is None:
        raise CsvError(f"{path}: empty; expected {what}" + (f" ({','.join(columns)})" if columns else ""))
    if len(rows) < min_rows:
        raise CsvError(f"{path}: {len(rows)} data rows; expected at least {min_rows} after the header")
    return CsvTable(path, header, tuple(rows))


def _check_header(path: Path, line: int, header: tuple[str, ...], columns: Sequence[str], exact: bool) -> None:
    if exact and header != tuple(columns):
        raise CsvError(f"{path}: line {line}: header {','.join(header)!r}; expected {','.join(columns)}")
    if len(set(header)) != len(header):
        twice = next(h for h in header if header.count(h) > 1)
        raise CsvError(f"{path}: line {line}: column {twice!r} twice in the header; expected each column once")
    CsvTable(path, header, ()).need(*columns)
