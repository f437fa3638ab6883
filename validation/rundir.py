"""What to analyse: a run directory of the loop (rig-run/1) or a bare CAN log with a car file.

A run directory supplies, through run.json, the car parameters, the maneuver and t0; its frames
come from frames.log (written while the run goes, so a crashed run still has it) or, failing
that, frames.blf. A bare log needs the car given separately; its maneuver start is then found
from the steering and t = 0 is the first frame.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from cantools.database.can import Database

import firmware_proto
import sim

from .logs import SUFFIXES

SCHEMA = "rig-run/1"


class RunError(sim.InputError, ValueError):
    """A run directory or log that cannot be analysed; the message names the file and the problem."""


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
    run_json: dict | None


def _maneuver(doc: dict | None, where: str) -> sim.Maneuver | None:
    if doc is None or doc == {}:
        return None
    if not isinstance(doc, dict):
        raise RunError(f"{where}: config.maneuver must be an object (sim.Maneuver's fields) or null, got {doc!r}")
    fields = {k: (math.nan if v is None else v) for k, v in doc.items()}
    try:
        return sim.Maneuver(**fields)
    except (TypeError, ValueError) as exc:
        raise RunError(f"{where}: config.maneuver is not a sim.Maneuver: {exc}") from None


def _table(doc: dict, key: str, where: str) -> dict:
    """doc[key] as an object ({} when missing), or a RunError naming the key."""
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise RunError(f"{where}: {key} must be an object, got {type(value).__name__} {value!r}"[:300])
    return value


def _file_name(table: dict, key: str, default: str, where: str, what: str) -> str:
    """A file named in run.json: one plain name inside the run directory, never a path out of it."""
    name = table.get(key, default)
    if not isinstance(name, str) or not name or Path(name).name != name or name in (".", ".."):
        raise RunError(f"{where}: {what} must be a file name inside the run directory, got {name!r}")
    return name


def _car_from(doc: dict, where: str) -> sim.VehicleParams:
    try:
        return sim.params_from_dict(doc["car"]["params"], f"{where} car.params")
    except (KeyError, TypeError):
        raise RunError(f"{where}: missing car.params; expected the car as sim.params_to_dict writes it") from None
    except sim.ConfigError as exc:
        raise RunError(str(exc)) from None


def _dbc(path: Path | None) -> Database:
    try:
        return firmware_proto.database(path)
    except Exception as exc:
        raise RunError(f"{path}: cannot load the DBC: {exc}") from None


def load_source(path: str | Path, car: sim.VehicleParams | None = None, dbc_path: str | Path | None = None) -> RunSource:
    """A run directory (run.json + frames) or a log file (then `car` is required)."""
    path = Path(path)
    dbc_file = Path(dbc_path) if dbc_path is not None else None
    if path.is_dir():
        return _from_run_dir(path, car, dbc_file)
    if not path.exists():
        raise RunError(f"{path}: no such run directory or log file")
    if path.suffix.lower() not in SUFFIXES:
        raise RunError(f"{path}: not a run directory or a CAN log ({', '.join(SUFFIXES)})")
    if car is None:
        raise RunError(f"{path}: a bare log needs a car parameter file (--car)")
    return RunSource(path.stem, path, car, _dbc(dbc_file), dbc_file, None, None, "unknown", None)


def _from_run_dir(path: Path, car: sim.VehicleParams | None, dbc_file: Path | None) -> RunSource:
    meta_path = path / "run.json"
    doc = None
    if meta_path.is_file():
        try:
            doc = json.loads(meta_path.read_text(encoding="utf-8"))
        except UnicodeDecodeError as exc:
            raise RunError(f"{meta_path}: expected UTF-8 JSON, got byte 0x{exc.object[exc.start]:02x} at offset "
                           f"{exc.start}") from None
        except json.JSONDecodeError as exc:
            raise RunError(f"{meta_path}: not valid JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise RunError(f"{meta_path}: expected a JSON object (the rig-run/1 record), got "
                           f"{type(doc).__name__} {doc!r}"[:300])
        if doc.get("schema") != SCHEMA:
            raise RunError(f"{meta_path}: schema {doc.get('schema')!r}, expected {SCHEMA!r}")
    files = _table(doc or {}, "files", str(meta_path))
    candidates = [path / _file_name(files, key, default, str(meta_path), f"files.{key}")
                  for key, default in (("frames_log", "frames.log"), ("frames_blf", "frames.blf"))]
    log_path = next((p for p in candidates if p.is_file()), None)
    if log_path is None:
        raise RunError(f"{path}: no frames.log or frames.blf in the run directory")
    if car is None:
        if doc is None:
            raise RunError(f"{path}: no run.json; give the car parameter file (--car)")
        car = _car_from(doc, str(meta_path))
    if dbc_file is None and doc is not None:
        dbc = _table(doc, "dbc", str(meta_path))
        if "file" in dbc and (path / _file_name(dbc, "file", "", str(meta_path), "dbc.file")).is_file():
            dbc_file = path / dbc["file"]
    t0 = None
    maneuver = None
    status = "unknown"
    if doc is not None:
        t0 = doc.get("t0_epoch_s")
        if t0 is not None and not isinstance(t0, (int, float)):
            raise RunError(f"{meta_path}: t0_epoch_s must be a number, got {t0!r}")
        maneuver = _maneuver(_table(doc, "config", str(meta_path)).get("maneuver"), str(meta_path))
        status = str(doc.get("status", "unknown"))
    return RunSource(path.name, log_path, car, _dbc(dbc_file), dbc_file, t0, maneuver, status, doc)
