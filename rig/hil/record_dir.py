"""A run's directory and its time origin: where a run is written and which instant its times count from.

    run_dir = create_run_dir("runs", started_utc, "scale10", "fishhook", "pid-ltr")
    clock0 = Clock0(now_ns(), time.time())      # one monotonic instant and the epoch time read at it

The directory's name and contents are the run format's (docs/run-format.md, runformat.run): runs/<UTC
yyyymmddTHHMMSS>_<car>_<maneuver>_<controller>/, each name taken from data reduced to a safe slug, and a
second run in the same second suffixed -2, -3, ... instead of writing over the first. Kept apart from the
recorder so that tools which only name runs (the check records of rig.hil.check_record) need neither
python-can nor Arrow.
"""
from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass
from pathlib import Path

from rollover.outdir import make_output_dir


def utc_stamp(t: dt.datetime) -> str:
    """The run directory's time stamp: yyyymmddTHHMMSS."""
    return t.strftime("%Y%m%dT%H%M%S")


def slug(text: str) -> str:
    """A name taken from data (a car, maneuver or controller name) as a safe part of a file name."""
    return re.sub(r"[^A-Za-z0-9.-]+", "-", text).strip("-") or "x"


def create_run_dir(root: str | Path, started: dt.datetime, car: str, maneuver: str, controller: str) -> Path:
    """A new runs/<UTC>_<car>_<maneuver>_<controller>/ directory (suffixed -2, -3, ... if taken)."""
    base = f"{utc_stamp(started)}_{slug(car)}_{slug(maneuver)}_{slug(controller)}"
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


@dataclass(frozen=True)
class Clock0:
    """The run's time origin: one monotonic instant and the epoch time read at it."""

    mono_ns: int
    epoch_s: float

    def epoch(self, t_mono_ns: int) -> float:
        """Epoch seconds of a monotonic instant (monotonic-derived, never steps)."""
        return self.epoch_s + (t_mono_ns - self.mono_ns) * 1e-9
