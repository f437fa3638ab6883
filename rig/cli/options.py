"""Checked command-line values: bounded numbers, output directories that can be written, safe file names.

    p.add_argument("--rate-hz", type=number(10, 1e4, "Hz", "why"))           # argparse answers 'argument
    p.add_argument("--spin-us", type=from_field(LoopConfig, "spin_s", 1e-6, "us"))  # --x: expected ..., got ...'
    out = output_dir(args.out, "--out")          # made now, before the work, or a CliError naming it
    path = inside(out, safe_name(car.name) + ".toml")

Every number is finite and in a physical range (the reason quoted), so a value that would divide by
zero, hang the loop or stretch a timeout to infinity is refused where it is typed. A bound declared on a
settings field (rollover.settings.bounded) is the same bound for its command-line option (from_field).
"""
from __future__ import annotations

import argparse
import math
import os
import re
import stat
from collections.abc import Callable
from pathlib import Path

from rollover.errors import InputError
from rollover.outdir import check_output_dir
from rollover.settings import Bounded, field_bound


def _parse(text: str, integer: bool) -> float | int:
    try:
        if integer:
            return int(text, 0)
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if integer else 'a number'}, got {text!r}") from None


def bounded_type(bound: Bounded, scale: float = 1.0, unit: str | None = None, integer: bool = False,
                 ) -> Callable[[str], float | int]:
    """An argparse type: the text as a number (x scale to SI) checked against bound; the message in the option's unit."""
    def convert(text: str):
        value = _parse(text, integer)
        si = value * scale if scale != 1.0 else value
        if not bound.contains(si):
            kind = "an integer" if integer else "a finite number"
            raise argparse.ArgumentTypeError(f"expected {kind} {bound.describe(scale, unit)}, got {text!r}")
        return value
    convert.__name__ = "integer" if integer else "number"  # argparse names the type in some messages
    return convert


def number(lo: float, hi: float, unit: str = "", why: str = "", *, lo_open: bool = False, hi_open: bool = False,
           integer: bool = False) -> Callable[[str], float | int]:
    """An argparse type for a finite number (integer=True: an int, decimal or 0x hex) in [lo, hi]."""
    return bounded_type(Bounded(lo, hi, unit, why, lo_open, hi_open), integer=integer)


def from_field(cls: type, name: str, scale: float = 1.0, unit: str | None = None,
               integer: bool = False) -> Callable[[str], float | int]:
    """An argparse type holding an option to the bound of the settings field cls.name (value x scale is SI)."""
    return bounded_type(field_bound(cls, name), scale, unit, integer)


def _ranges(cpus: set[int]) -> str:
    """{0, 1, 2, 5} -> '0-2, 5'."""
    out, run = [], []
    for cpu in sorted(cpus):
        if run and cpu != run[-1] + 1:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
            run = []
        run.append(cpu)
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ", ".join(out)


def available_cpu(text: str) -> int:
    """An argparse type for --cpu: a CPU this process may run on (os.sched_getaffinity), not just any number;
    pinning to a CPU that does not exist (or is outside the cgroup) would otherwise be refused only at run time."""
    cpu = int(number(0, 1023, "", "Linux's CPU numbers", integer=True)(text))
    allowed = os.sched_getaffinity(0)
    if cpu not in allowed:
        raise argparse.ArgumentTypeError(f"expected a CPU this process may run on ({_ranges(allowed)}), got {text!r}")
    return cpu


MAX_SETTINGS_BYTES = 16 * 1024 * 1024  # a TOML or DBC file is kilobytes; more is not a settings file


def _special(text: str, max_bytes: int | None) -> str | None:
    """Why the existing path `text` must not be read (None: fine, or missing, or a directory: the reader says)."""
    try:
        st = os.stat(text)
    except (FileNotFoundError, NotADirectoryError):
        return None  # the reader names a missing file (or it is a preset name)
    except ValueError:  # a NUL byte: no system call takes the name
        return f"expected a path this system can use, got {_shown(repr(text))}: it holds a NUL byte"
    except OSError as exc:
        return f"expected a path this system can use, got {_shown(text)}: {exc.strerror or exc}"
    if stat.S_ISDIR(st.st_mode):
        return None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a character device" if stat.S_ISCHR(st.st_mode)
                else "a block device" if stat.S_ISBLK(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
                else "not a regular file")
        return f"expected a regular file, got {_shown(text)}, {kind} (reading it could block or never end)"
    if max_bytes is not None and st.st_size > max_bytes:
        return f"expected a settings file of at most {max_bytes >> 20} MiB, got {_shown(text)} of {st.st_size} bytes"
    return None


def _readable(text: str, max_bytes: int | None) -> str:
    """text, unless _special refuses it (then argparse's error with the reason)."""
    problem = _special(text, max_bytes)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def input_file(text: str) -> Path:
    """An argparse type for a settings file (TOML, DBC): refused now if it is a FIFO or a device (which would
    block the command or fill the memory), larger than MAX_SETTINGS_BYTES, or a path the system refuses."""
    return Path(_readable(text, MAX_SETTINGS_BYTES))


def preset_or_file(text: str) -> str:
    """An argparse type for --car and the like: a preset name, or a car file checked as input_file does."""
    return _readable(text, MAX_SETTINGS_BYTES)


def maneuver_name(text: str) -> str:
    """An argparse type for --maneuver: a name in sim's maneuver registry, or a FILE.csv steering profile
    (refused now if it is a FIFO, a device or too large, as input_file; its content is checked when built)."""
    from sim.catalog import ManeuverError, check, is_csv
    try:
        check(text)
    except ManeuverError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return _readable(text, MAX_SETTINGS_BYTES) if is_csv(text) else text


def out_path(text: str) -> Path:
    """An argparse type for an output directory or file: any path but an empty one (`--out "$DIR"` with DIR
    unset would otherwise write into the current directory)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"expected a path, got {text!r}")
    if "\0" in text:
        raise argparse.ArgumentTypeError(f"expected a path this system can use, got {_shown(repr(text))}: it "
                                         "holds a NUL byte")
    return Path(text)


def usable_path(text: str) -> Path:
    """An argparse type for a run directory or a log: a path the system can stat (not too long, no loop), not a
    FIFO or device (no size limit: logs are large); existence is checked later."""
    return Path(_readable(text, None))


def output_dir(path: Path, option: str, create: bool = False) -> Path:
    """Check, before any work is done, that the output directory can be made and written to (by making it
    and a probe file: rollover.outdir.check_output_dir); keep it only if asked (else the writer makes it once
    there is something to write, so a refused input leaves nothing behind). A problem is a CliError naming
    the option, the path and the reason."""
    from rig.cli import CliError
    try:
        return check_output_dir(path, option, create=create)
    except InputError as exc:
        raise CliError(str(exc)) from None


def output_file(path: Path, option: str) -> Path:
    """Check that the file can be written later (see output_dir); the path must not be a directory."""
    path = Path(path)
    try:
        is_dir = path.is_dir()
    except OSError as exc:
        raise _unusable(option, path, exc) from None
    if is_dir:
        raise _error(option, path, "expected a file name, got a directory")
    output_dir(path.parent, option)
    return path


def _shown(path) -> str:
    """A path for a one-line message: shortened in the middle when it is very long."""
    text = str(path)
    return text if len(text) <= 120 else f"{text[:60]}...{text[-40:]} ({len(text)} chars)"


def _unusable(option: str, path: Path, exc: OSError):
    return _error(option, _shown(path), f"expected a path this system can use, got: {exc.strerror or exc}")


_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def safe_name(text: str, default: str = "unnamed", max_len: int = 80) -> str:
    """text as one path component: letters, digits, . _ + - only, no leading dot, at most max_len chars.

    A name taken from data (a car name in run.json or a car file) can then never climb out of, or
    hide in, the output directory: '../../x' -> 'x', '/tmp/abs' -> 'tmp_abs'.
    """
    name = _UNSAFE.sub("_", str(text)).strip("._-")
    return name[:max_len] or default


def inside(root: Path, name: str) -> Path:
    """root / name, refused (a bug) if it would resolve outside root."""
    path = Path(root) / name
    if not path.resolve().is_relative_to(Path(root).resolve()):
        raise ValueError(f"{path} is outside {root}")
    return path


def _error(option: str, path: Path | str, expected: str):
    from rig.cli import CliError
    return CliError(f"{option} {path}: {expected}")


def finite(value: float) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)
