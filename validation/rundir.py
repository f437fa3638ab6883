"""What to analyse: a run directory of the loop (runformat: run.json "rig-run/4", /3, /2, /1) or a bare CAN log with a car file.

A run directory supplies, through run.json (read by runformat.run, the rig's own writer's
reader), the model car's parameters, the driven car's when it was emulated, the maneuver and t0;
its DBC is the copy in the run directory, checked against the SHA-256 run.json recorded; its frames
come from frames.log (written while the run goes, so a crashed run still has it) or, failing that,
frames.blf, then frames.mf4 (the copies made when the run closed; validation.logs reads all three to the
same arrays, tests/validation/test_validation_logs.py). Every file name run.json gives must stay inside the run directory. A bare log needs the
car given separately; its t = 0 and window are then found from the log itself (validation.window: the rig's
session frames, the car's ARM to DISARM, or the steering).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from cantools.database.can import Database

import firmware_proto
import sim
from runformat import JsonError, RunFormatError, RunRecord, params_sha256, read_run

from .logs import SUFFIXES


class RunError(sim.InputError, ValueError):
    """A run directory or log that cannot be analysed; the message names the file and the problem."""


@dataclass(frozen=True)
class CarFile:
    """Which car parameter set an analysis used: where it came from and its content hash."""

    name: str
    source: str  # a preset name, a file path, or "run.json car" / "run.json driven_car"
    sha256: str  # runformat.params_sha256 of sim.params_to_dict


@dataclass(frozen=True)
class RunSource:
    """One run to analyse: where its frames are and what we know about it."""

    label: str
    log_path: Path
    car: sim.VehicleParams
    dbc: Database
    dbc_path: Path | None
    t0_epoch_s: float | None
    maneuver: sim.Maneuver | None
    status: str
    record: RunRecord | None
    car_file: CarFile | None = None
    driven_car: sim.VehicleParams | None = None  # the emulated car's own parameters, when run.json has them


def car_file(params: sim.VehicleParams, source: str) -> CarFile:
    return CarFile(params.name, source, params_sha256(sim.params_to_dict(params)))


def _maneuver(record: RunRecord, where: str) -> sim.Maneuver | None:
    if record.maneuver is None:
        return None
    try:
        return sim.Maneuver(**record.maneuver.kwargs())
    except (TypeError, ValueError) as exc:
        raise RunError(f"{where}: config.maneuver is not a sim.Maneuver: {exc}") from None


def _params(doc: dict, where: str) -> sim.VehicleParams:
    try:
        return sim.params_from_dict(dict(doc), where)
    except sim.ConfigError as exc:
        raise RunError(str(exc)) from None


def _dbc(path: Path | None) -> Database:
    try:
        return firmware_proto.database(path)
    except Exception as exc:
        raise RunError(f"{path}: cannot load the DBC: {exc}") from None


def load_source(path: str | Path, car: sim.VehicleParams | None = None, dbc_path: str | Path | None = None,
                car_source: str | None = None) -> RunSource:
    """A run directory (run.json + frames) or a log file (then `car` is required); `car_source` names
    where an overriding `car` came from (a path or preset, for the report)."""
    path = Path(path)
    dbc_file = Path(dbc_path) if dbc_path is not None else None
    if path.is_dir():
        return _from_run_dir(path, car, dbc_file, car_source)
    if not path.exists():
        raise RunError(f"{path}: no such run directory or log file")
    if path.suffix.lower() not in SUFFIXES:
        raise RunError(f"{path}: not a run directory or a CAN log ({', '.join(SUFFIXES)})")
    if car is None:
        raise RunError(f"{path}: a bare log needs a car parameter file (--car)")
    return RunSource(path.stem, path, car, _dbc(dbc_file), dbc_file, None, None, "unknown", None,
                     car_file(car, car_source or "--car"))


def _run_dbc(path: Path, record: RunRecord, meta_path: Path) -> Path | None:
    """The run's own DBC, its hash checked (a rig-run/1 run without a copy: the packaged DBC if it matches)."""
    try:
        dbc = record.path(path, record.dbc.file)
    except RunFormatError as exc:
        raise RunError(f"{meta_path}: dbc.file: {exc}") from None
    if dbc.is_file():
        digest = hashlib.sha256(dbc.read_bytes()).hexdigest()
        if record.dbc.sha256 and digest != record.dbc.sha256:
            raise RunError(f"{dbc}: SHA-256 {digest[:12]}... differs from the {record.dbc.sha256[:12]}... run.json "
                           f"recorded: the run's DBC was changed after the run")
        return dbc
    if record.schema != "rig-run/1":
        raise RunError(f"{meta_path}: the run's DBC {record.dbc.file!r} is missing from the run directory")
    packaged = hashlib.sha256(firmware_proto.dbc_text().encode("utf-8")).hexdigest()
    if record.dbc.sha256 and record.dbc.sha256 != packaged:
        raise RunError(f"{meta_path}: a rig-run/1 run recorded DBC SHA-256 {record.dbc.sha256[:12]}... and the packaged "
                       f"car.dbc is {packaged[:12]}...: give the run's DBC with --dbc")
    return None


def _from_run_dir(path: Path, car: sim.VehicleParams | None, dbc_file: Path | None,
                  car_source: str | None) -> RunSource:
    meta_path = path / "run.json"
    record = None
    if meta_path.is_file():
        try:
            record = read_run(path)
        except (JsonError, RunFormatError) as exc:
            raise RunError(str(exc)) from None
    log_path = None
    if record is not None:
        for name in (record.files.frames_log, record.files.frames_blf, record.files.frames_mf4):
            if name is None:
                continue
            try:
                candidate = record.path(path, name)
            except RunFormatError as exc:
                raise RunError(f"{meta_path}: files: {exc}") from None
            if candidate.is_file():
                log_path = candidate
                break
    else:
        log_path = next((p for p in (path / "frames.log", path / "frames.blf", path / "frames.mf4") if p.is_file()),
                        None)
    if log_path is None:
        raise RunError(f"{path}: no frames.log, frames.blf or frames.mf4 in the run directory")
    if car is None:
        if record is None:
            raise RunError(f"{path}: no run.json; give the car parameter file (--car)")
        car = _params(record.car.params, f"{meta_path} car.params")
        used = CarFile(record.car.name, f"run.json car ({record.car.source or 'unnamed'})", record.car.sha256)
    else:
        used = car_file(car, car_source or "--car")
    if record is None:
        return RunSource(path.name, log_path, car, _dbc(dbc_file), dbc_file, None, None, "unknown", None, used)
    if dbc_file is None:
        dbc_file = _run_dbc(path, record, meta_path)
    driven = (_params(record.driven_car.params, f"{meta_path} driven_car.params")
              if record.driven_car is not None else None)
    return RunSource(path.name, log_path, car, _dbc(dbc_file), dbc_file, record.t0_epoch_s,
                     _maneuver(record, str(meta_path)), record.status, record, used, driven)
