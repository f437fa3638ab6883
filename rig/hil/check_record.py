"""The check record: what `rig check` found on a car, kept so `rig run` and `rig campaign` arm only a checked car.

    record = CheckRecord.build(car, car_source, items, ...)   # rig.hil.check does this
    path = write_record(record, checks_dir)                      # <checks_dir>/<car name>.check.json
    note = require_check(car, car_source, checks_dir)            # before arming a real car: CheckRefused, or a line

A record is for one car file: it carries the file's content hash (runformat.params_sha256 of the parameters,
so reformatting the TOML does not matter, a changed value does), the firmware's identity as the car reports it
(CAR_DIAG's version, hashed with the DBC's text: the car cannot send its image's hash over this DBC) and the
time of the check. A real car is not armed when its record is missing, failed, for other parameters, or older
than the car file's modification time (the car file was edited after the check) -- unless the operator says
`--skip-check`, which the run records. Emulated cars need no record: the emulator is the car file.
"""
from __future__ import annotations

import datetime as dt
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import sim
from rollover.errors import InputError
from runformat import jsonio, params_sha256, sha256_text

SCHEMA = "rig-check/1"
DEFAULT_CHECKS_DIR = Path("runs") / "checks"


class CheckRefused(InputError):
    """A real car that may not be armed: no check record, a failed one, or one older than the car file."""


@dataclass(frozen=True)
class CheckItem:
    """One finding: a frame's rate, a guided step's sign, the battery, the bus, the IMU calibration."""

    name: str
    ok: bool
    detail: str
    expected: str = ""
    measured: float | None = None  # the number the verdict rests on, in SI units (None: none)


@dataclass(frozen=True)
class CheckRecord:
    """What one `rig check` found (written as JSON through runformat.jsonio)."""

    car_name: str
    car_source: str | None
    car_sha256: str
    checked_utc: str
    checked_epoch_s: float
    bus: str
    emulated: bool
    firmware_version: str | None
    firmware_sha256: str | None
    battery_V: float | None
    items: tuple[CheckItem, ...]
    schema: str = SCHEMA
    extra: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return bool(self.items) and all(i.ok for i in self.items)

    @property
    def verdict(self) -> str:
        return "pass" if self.passed else "fail"

    @property
    def failures(self) -> tuple[CheckItem, ...]:
        return tuple(i for i in self.items if not i.ok)

    def to_dict(self) -> dict:
        doc = jsonio.to_jsonable(self)
        doc["verdict"] = self.verdict
        return doc

    @classmethod
    def from_dict(cls, doc: dict, where: str) -> CheckRecord:
        if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
            got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
            raise CheckRefused(f"{where}: expected a check record of schema {SCHEMA}, got {got!r}")
        try:
            items = tuple(CheckItem(**i) for i in doc["items"])
            return cls(**{k: v for k, v in doc.items() if k not in ("items", "verdict")}, items=items)
        except (KeyError, TypeError) as exc:
            raise CheckRefused(f"{where}: not a check record ({exc})") from None


def firmware_identity(version: str | None, dbc_text: str) -> str | None:
    """The firmware's hash as the rig can know it: its reported version and the contract it speaks."""
    return None if version is None else sha256_text(f"firmware {version}\n{sha256_text(dbc_text)}")


def car_sha256(car: sim.VehicleParams) -> str:
    return params_sha256(sim.params_to_dict(car))


def utc_now() -> tuple[str, float]:
    now = dt.datetime.now(dt.timezone.utc)
    return now.isoformat(timespec="milliseconds").replace("+00:00", "Z"), now.timestamp()


def record_path(checks_dir: Path, car: sim.VehicleParams) -> Path:
    from rig.hil.record_dir import slug  # the run directories' rule for a name taken from data
    return Path(checks_dir) / f"{slug(car.name)}.check.json"


def write_record(record: CheckRecord, checks_dir: Path, car: sim.VehicleParams) -> Path:
    path = record_path(checks_dir, car)
    path.parent.mkdir(parents=True, exist_ok=True)
    jsonio.write_atomic(path, record.to_dict())
    return path


def read_record(path: Path) -> CheckRecord:
    return CheckRecord.from_dict(jsonio.read(path), str(path))


def car_file_mtime(car_source: str | None) -> float | None:
    """The car file's modification time (None for a preset, whose text is the installed package's)."""
    if car_source is None or not (car_source.endswith(".toml") or "/" in car_source):
        return None
    try:
        return os.stat(car_source).st_mtime
    except OSError:
        return None


def require_check(car: sim.VehicleParams, car_source: str | None, checks_dir: Path,
                  now_epoch_s: float | None = None, max_age_s: float | None = None) -> str:
    """The one-line verdict on the car's check record, or CheckRefused saying what to do.

    Refused: no record, a failed record, a record for other parameters (the car file changed), a record older
    than the car file, or (max_age_s) older than that."""
    path = record_path(checks_dir, car)
    if not path.exists():
        raise CheckRefused(f"no check record for car {car.name!r} at {path}: run `rig check --car "
                           f"{car_source or car.name}` on this car first (or --skip-check to arm without one)")
    record = read_record(path)
    if not record.passed:
        failed = "; ".join(f"{i.name}: {i.detail}" for i in record.failures[:3]) or "no checks ran"
        raise CheckRefused(f"the car's last check failed ({record.checked_utc}, {path}): {failed}; fix it and run "
                           f"`rig check` again (or --skip-check)")
    if record.car_sha256 != car_sha256(car):
        raise CheckRefused(f"the check record {path} is for other parameters of car {car.name!r} (checked "
                           f"{record.checked_utc}); the car file changed since: run `rig check` again (or --skip-check)")
    mtime = car_file_mtime(car_source)
    if mtime is not None and record.checked_epoch_s < mtime:
        raise CheckRefused(f"the check record {path} ({record.checked_utc}) is older than the car file "
                           f"{car_source}: run `rig check` again (or --skip-check)")
    now = now_epoch_s if now_epoch_s is not None else dt.datetime.now(dt.timezone.utc).timestamp()
    age = now - record.checked_epoch_s
    if max_age_s is not None and not age <= max_age_s:
        raise CheckRefused(f"the check record {path} is {age / 3600:.1f} h old, expected at most "
                           f"{max_age_s / 3600:g} h: run `rig check` again (or --skip-check)")
    fw = f", firmware {record.firmware_version}" if record.firmware_version else ""
    return f"checked {record.checked_utc} ({_age(age)} ago{fw}): pass, {len(record.items)} checks"


def _age(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "in the future"
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min" if seconds < 7200 else \
        f"{seconds / 3600:.1f} h"
