"""run.json, the written contract of a run directory (schema "rig-run/4"), and the files it names.

    record = RunRecord(status="running", car=CarRecord.of(params_dict, source="scale10"), ...)
    write_run(run_dir, record)                  # run.json, atomically, strict JSON
    record = read_run(run_dir)                  # the same dataclasses back; bad fields named
    record.path(run_dir, record.files.frames_log)   # a file of the run, confined to run_dir

One module writes and reads it: the rig's recorder, the test factory and validation all go through
`RunRecord.to_dict` / `RunRecord.from_dict`, so a field cannot mean one thing to the writer and
another to the reader. Layout of run.json (every time in seconds, every angle in radians, SI):

    schema         "rig-run/4"
    status         "running" while the run goes, then "complete" or "aborted: <why>" (RunStatus: a RunState and
                   the reason; RunRecord.run_status reads it typed, any other text is refused)
    started_utc, ended_utc, t0_epoch_s (epoch time of the maneuver's t = 0), t0_mono_s
    car            the rig's model car: {name, source, sha256, params} (params: sim.params_to_dict)
    driven_car     the car that was driven, when known: the emulated car's parameter set ({emulated: true,
                   ...} as `car`), or null for a real car (its parameters are what a validation tests)
    config         {maneuver: the sim.Maneuver's fields or null (human driver), controller: {name, ...settings},
                    driver, speed_note, ... informative settings (bus, rate_hz, loop, session)}
    dbc            {file, sha256}: the DBC the run used, copied into the run directory at start
    files          {frames_log, frames_blf, frames_mf4, trace, trace_format, rrd}: names relative to the run
                   directory (frames_blf / frames_mf4: the frames.log converted when the run closed, if asked for)
    software       {car_firmware: the car's FW_IDENT (version and source hash), heard during the run}
    provenance     the rig's software at the start (runformat.provenance.Provenance.as_dict): project, version,
                   source {commit, dirty} or null, python, dependencies {name: installed version or null}
    metadata       the operator's (RunMetadata): {site, surface, temperature_C, tires, notes}, from the run
                   config's [metadata] table and `rig run --note`
    twin           the model's twin (rig.hil.twin) or null (none ran): {status (off | waiting | running |
                   complete | dropped | failed), model (the car's name), dt_s, t_start_s, t_end_s, speed0_mps,
                   samples, model_s, compute_s, max_batch_compute_s, batches, dropped_at_s, reason,
                   backlog_max_batches, rerun_samples}: its series are in run.rrd under /twin/
    anything else  results of the loop (timing, safety, frames, ticks, ...), informative

Paths in `files` and `dbc.file` are plain relative names inside the run directory: an absolute path
or one with `..` is refused when written and when read. NaN is written as null (strict JSON).
A "rig-run/1" document (before the DBC copy and the driven car) is read too: its DBC is the
packaged one if the hashes agree, and its driven car is unknown. A "rig-run/2" document (before the
twin and MF4) reads with twin null and no frames_mf4. A "rig-run/3" document (before the provenance and
the metadata; its `software` held the rig's library versions as well) reads with provenance None and empty
metadata. The version goes up when a field of its own is added: a reader of the older version would take
the new field for a result, so it is told instead that it cannot read the document.
"""
from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from rollover.errors import InputError
from rollover.settings import ConfigError, bounded, check_fields

from . import jsonio
from .provenance import Provenance

SCHEMA = "rig-run/4"
READABLE_SCHEMAS = ("rig-run/1", "rig-run/2", "rig-run/3", SCHEMA)
RUN_JSON = "run.json"
DBC_FILE = "car.dbc"
TRACE_FORMATS = ("arrow-ipc-file", "arrow-ipc-stream")


class RunFormatError(InputError, ValueError):
    """A run.json (or a value for one) that breaks the contract; the message names the field."""


class RunState(enum.StrEnum):
    """How a run stands. run.json's `status` is the state's value, an aborted run's followed by ": <why>"
    (RunStatus); a str-valued enum, so the text written is what plain strings gave and a reader may
    compare the status with "complete"."""

    RUNNING = "running"
    COMPLETE = "complete"
    ABORTED = "aborted"


@dataclass(frozen=True)
class RunStatus:
    """A run's status, typed: its state and, for an aborted run, why (`str()` is run.json's text).

        RunStatus.parse("aborted: lost the car")  ->  RunStatus(RunState.ABORTED, "lost the car")
        str(RunStatus.aborted("stopped: Ctrl-C"))  ->  "aborted: stopped: Ctrl-C"
    """

    state: RunState
    reason: str = ""

    def __post_init__(self) -> None:
        if (self.state is RunState.ABORTED) != bool(self.reason):
            raise RunFormatError(f"status: {self.state.value!r} with reason {self.reason!r}; expected a reason "
                                 "for an aborted run and none otherwise")

    @classmethod
    def aborted(cls, reason: str) -> RunStatus:
        return cls(RunState.ABORTED, reason)

    @property
    def ok(self) -> bool:
        return self.state is RunState.COMPLETE

    def __str__(self) -> str:
        return f"{self.state.value}: {self.reason}" if self.reason else self.state.value

    @classmethod
    def parse(cls, text: Any, where: str = "status") -> RunStatus:
        """The status of run.json's text. "complete; <why>" (a run whose disarm met a bus error, as rig-run/3
        and older wrote it) reads as aborted for that reason."""
        if isinstance(text, str):
            state, sep, reason = text.partition(": ")
            if not sep and text in (RunState.RUNNING, RunState.COMPLETE):
                return cls(RunState(text))
            if sep and state == RunState.ABORTED and reason:
                return cls.aborted(reason)
            state, sep, reason = text.partition("; ")
            if sep and state == RunState.COMPLETE and reason:
                return cls.aborted(reason)
        raise RunFormatError(f"{where}: {text!r}; expected \"running\", \"complete\" or \"aborted: <why>\"")


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def params_sha256(params: Mapping[str, Any]) -> str:
    """Content hash of a car parameter set (canonical JSON of sim.params_to_dict): formatting-independent."""
    return sha256_text(json.dumps(jsonio.to_jsonable(params), sort_keys=True, separators=(",", ":"),
                                  allow_nan=False))


def confined(name: str, what: str) -> str:
    """`name` if it is a plain relative path (no root, no '..'), else RunFormatError."""
    if not isinstance(name, str) or not name:
        raise RunFormatError(f"{what}: expected a file name inside the run directory, got {name!r}")
    if any(ord(c) < 32 for c in name):
        raise RunFormatError(f"{what}: {name!r} has a control character; expected a plain file name inside the run "
                             "directory")
    p = PurePosixPath(name)
    if p.is_absolute() or "\\" in name or ".." in p.parts or (len(name) > 1 and name[1] == ":"):
        raise RunFormatError(f"{what}: {name!r} leaves the run directory; expected a relative name inside it")
    return name


def _where(where: str, key: str) -> str:
    if not where:
        return key
    return f"{where} {key}" if where.endswith(":") else f"{where}.{key}"


def _fields_of(cls: type, doc: Mapping[str, Any], where: str, what: str = "field") -> list[str]:
    """The dataclass's field names, once doc is an object with none but them (else a RunFormatError)."""
    if not isinstance(doc, Mapping):
        raise RunFormatError(f"{where}: expected an object, got {doc!r}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(doc) - set(names))
    if unknown:
        raise RunFormatError(f"{where}: unknown {what} {unknown[0]!r}; expected {', '.join(names)}")
    return names


def _take(doc: Mapping[str, Any], key: str, types: type | tuple[type, ...], where: str, required: bool = True,
          default: Any = None) -> Any:
    if key not in doc or doc[key] is None:
        if required:
            raise RunFormatError(f"{_where(where, key)}: missing")
        return default
    value = doc[key]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise RunFormatError(f"{_where(where, key)}: expected {_names(types)}, got {value!r}")
    if not isinstance(value, types):
        raise RunFormatError(f"{_where(where, key)}: expected {_names(types)}, got {value!r}")
    return value


def _names(types: type | tuple[type, ...]) -> str:
    types = types if isinstance(types, tuple) else (types,)
    return " or ".join({"str": "a string", "int": "an integer", "float": "a number", "dict": "an object",
                        "bool": "true/false", "list": "a list"}.get(t.__name__, t.__name__) for t in types)


def _number(doc: Mapping[str, Any], key: str, where: str, required: bool = False) -> float | None:
    value = _take(doc, key, (int, float), where, required)
    return None if value is None else float(value)


@dataclass(frozen=True)
class CarRecord:
    """A car parameter set as recorded: name, where it came from, its content hash, the parameters."""

    name: str
    params: Mapping[str, Any]  # sim.params_to_dict
    source: str | None = None  # the preset name or file path it was loaded from
    sha256: str = ""  # params_sha256(params); filled in when empty

    def __post_init__(self) -> None:
        if not self.sha256:
            object.__setattr__(self, "sha256", params_sha256(self.params))

    @classmethod
    def of(cls, params: Mapping[str, Any], source: str | None = None) -> CarRecord:
        return cls(str(params["name"]), dict(params), source)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "source": self.source, "sha256": self.sha256, "params": dict(self.params)}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], where: str) -> CarRecord:
        if not isinstance(doc, Mapping):
            raise RunFormatError(f"{where}: expected an object, got {doc!r}")
        params = _take(doc, "params", dict, where)
        record = cls(_take(doc, "name", str, where), params, _take(doc, "source", str, where, False),
                     _take(doc, "sha256", str, where, False, ""))
        if record.sha256 != params_sha256(params):
            raise RunFormatError(f"{where}.sha256: {record.sha256[:12]}... does not match its params "
                                 f"({params_sha256(params)[:12]}...): the parameters were edited")
        return record


@dataclass(frozen=True)
class ManeuverRecord:
    """The scripted maneuver: the fields of sim.Maneuver (NaN trigger written as null)."""

    name: str
    kind: str
    speed_mps: float
    duration_s: float
    direction: int = 1
    start_s: float = 0.5
    amplitude_rad: float = 0.0
    rate_radps: float = 1.0
    trigger_roll_rate_radps: float | None = None
    dwell_s: float = 1.0
    hold_s: float = 3.0
    return_s: float = 2.0
    cruise: bool = False
    cruise_gain_per_s: float = 2.0
    steer_table: tuple[tuple[float, float], ...] = ()  # (t_s, road-wheel angle rad) of a table maneuver
    brake_program: tuple[tuple[float, float, float], ...] = ()  # (on_s, off_s, duty) pulses played open loop

    @classmethod
    def of(cls, maneuver: Any) -> ManeuverRecord:
        """From a sim.Maneuver (any dataclass with these fields; an unknown field is refused)."""
        values = dataclasses.asdict(maneuver)
        return cls.from_dict(values, "maneuver")

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments of sim.Maneuver (null trigger back to NaN)."""
        out = dataclasses.asdict(self)
        if out["trigger_roll_rate_radps"] is None:
            out["trigger_roll_rate_radps"] = math.nan
        return out

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = jsonio.to_jsonable(dataclasses.asdict(self))
        return out

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], where: str) -> ManeuverRecord:
        names = _fields_of(cls, doc, where)
        values: dict[str, Any] = {}
        for name in names:
            if name in ("name", "kind"):
                values[name] = _take(doc, name, str, where)
            elif name == "direction":
                values[name] = _take(doc, name, int, where, False, 1)
                if values[name] not in (1, -1):
                    raise RunFormatError(f"{where}.direction: expected 1 or -1, got {values[name]!r}")
            elif name == "cruise":
                values[name] = _take(doc, name, bool, where, False, False)
            elif name == "steer_table":
                rows = _take(doc, name, (list, tuple), where, False, [])
                if not all(isinstance(row, (list, tuple)) and len(row) == 2 and all(
                        isinstance(v, (int, float)) and not isinstance(v, bool) for v in row) for row in rows):
                    raise RunFormatError(f"{where}.steer_table: expected a list of [t_s, steer_rad] pairs")
                values[name] = tuple((float(t), float(a)) for t, a in rows)
            elif name == "brake_program":
                rows = _take(doc, name, (list, tuple), where, False, [])
                if not all(isinstance(row, (list, tuple)) and len(row) == 3 and all(
                        isinstance(v, (int, float)) and not isinstance(v, bool) for v in row) for row in rows):
                    raise RunFormatError(f"{where}.brake_program: expected a list of [on_s, off_s, duty] triples")
                values[name] = tuple((float(on), float(off), float(d)) for on, off, d in rows)
            elif name in doc and doc[name] is not None:
                v = _number(doc, name, where)
                values[name] = None if (v is None or not math.isfinite(v)) else v
            elif name in ("speed_mps", "duration_s"):
                raise RunFormatError(f"{_where(where, name)}: missing")
        return cls(**values)


@dataclass(frozen=True)
class DbcRecord:
    file: str  # inside the run directory
    sha256: str

    def __post_init__(self) -> None:
        confined(self.file, "dbc.file")


@dataclass(frozen=True)
class FilesRecord:
    """The run's files, by name relative to the run directory (None: not written)."""

    frames_log: str | None = "frames.log"
    frames_blf: str | None = None
    frames_mf4: str | None = None
    trace: str | None = "trace.arrow"
    trace_format: str | None = "arrow-ipc-stream"  # while running; "arrow-ipc-file" once closed cleanly
    rrd: str | None = None

    def __post_init__(self) -> None:
        for f in ("frames_log", "frames_blf", "frames_mf4", "trace", "rrd"):
            if getattr(self, f) is not None:
                confined(getattr(self, f), f"files.{f}")
        if self.trace_format is not None and self.trace_format not in TRACE_FORMATS:
            raise RunFormatError(f"files.trace_format: {self.trace_format!r}; expected one of {', '.join(TRACE_FORMATS)}")

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], where: str) -> FilesRecord:
        names = _fields_of(cls, doc, where, "file")
        return cls(**{n: _take(doc, n, str, where, False) for n in names})


_TOP = ("schema", "status", "started_utc", "ended_utc", "t0_epoch_s", "t0_mono_s", "car", "driven_car", "config",
        "dbc", "files", "software", "twin", "provenance", "metadata")


class TwinStatus(enum.StrEnum):
    """What the model's twin (rig.hil.twin) did: run.json's twin.status (str-valued, so the text is unchanged)."""

    OFF = "off"
    WAITING = "waiting"
    RUNNING = "running"
    COMPLETE = "complete"
    DROPPED = "dropped"
    FAILED = "failed"


TWIN_STATUSES = tuple(s.value for s in TwinStatus)


@dataclass(frozen=True)
class TwinRecord:
    """run.json's "twin": what the model's twin did in this run (see the module docstring)."""

    status: str
    model: str
    dt_s: float
    t_start_s: float | None = None
    t_end_s: float | None = None
    speed0_mps: float | None = None
    samples: int = 0
    model_s: float = 0.0
    compute_s: float = 0.0
    max_batch_compute_s: float = 0.0
    batches: int = 0
    dropped_at_s: float | None = None
    reason: str = ""
    backlog_max_batches: int = 0
    rerun_samples: int = 0

    def __post_init__(self) -> None:
        if self.status not in TWIN_STATUSES:
            raise RunFormatError(f"twin.status: {self.status!r}; expected one of {', '.join(TWIN_STATUSES)}")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = jsonio.to_jsonable(dataclasses.asdict(self))
        return out

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], where: str) -> TwinRecord:
        fields = _fields_of(cls, doc, where)
        kinds = {"status": str, "model": str, "reason": str, "samples": int, "batches": int,
                 "backlog_max_batches": int, "rerun_samples": int}
        out: dict[str, Any] = {}
        for name in fields:
            value: Any
            if kinds.get(name) is None:
                value = _number(doc, name, where, required=name == "dt_s")
            else:
                value = _take(doc, name, kinds[name], where, name in ("status", "model"))
            if value is not None:
                out[name] = value
        return cls(**out)


@dataclass(frozen=True)
class RunMetadata:
    """What the operator says of a run's conditions: run.json's "metadata", from the run config's [metadata]
    table and `rig run --note` (informative: validation reports it, no score depends on it)."""

    site: str = ""  # where the car ran: a lab, a track
    surface: str = ""  # what it ran on: "dry asphalt", "carpet"
    temperature_C: float | None = field(default=None, metadata=bounded(
        -40.0, 60.0, "degC", "the air or track temperature at the run; the car's LiPo pack is not driven outside it"))
    tires: str = ""  # which tyres, their wear
    notes: tuple[str, ...] = ()  # free text, one note an item (the config file's first, then each --note)

    def __post_init__(self) -> None:
        for name in ("site", "surface", "tires"):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"metadata.{name}: expected a string, got {getattr(self, name)!r}")
        if not isinstance(self.notes, tuple) or not all(isinstance(n, str) for n in self.notes):
            raise ConfigError(f"metadata.notes: expected a list of strings, got {self.notes!r}")
        if isinstance(self.temperature_C, bool) or not isinstance(self.temperature_C, (int, float, type(None))):
            raise ConfigError(f"metadata.temperature_C: expected a number, got {self.temperature_C!r}")
        check_fields(self, "metadata")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = jsonio.to_jsonable(dataclasses.asdict(self))
        return out

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], where: str) -> RunMetadata:
        names = _fields_of(cls, doc, where, "key")
        values: dict[str, Any] = {}
        for name in names:
            if name == "temperature_C":
                values[name] = _number(doc, name, where)
            elif name == "notes":
                values[name] = tuple(_take(doc, name, list, where, False, []))
            else:
                values[name] = _take(doc, name, str, where, False, "")
        try:
            return cls(**values)
        except ConfigError as exc:
            raise RunFormatError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class RunRecord:
    """Everything run.json says (see the module docstring)."""

    status: str
    car: CarRecord
    dbc: DbcRecord | None = None  # filled in by write_dbc when the run directory is made; required in run.json
    driven_car: CarRecord | None = None
    emulated: bool = False  # the driven car is the in-process or separate-process emulator
    maneuver: ManeuverRecord | None = None
    driver: str = "scripted"
    controller: str = "none"
    controller_settings: Mapping[str, Any] = field(default_factory=dict)
    speed_note: str = ""
    started_utc: str | None = None
    ended_utc: str | None = None
    t0_epoch_s: float | None = None
    t0_mono_s: float | None = None
    files: FilesRecord = field(default_factory=FilesRecord)
    settings: Mapping[str, Any] = field(default_factory=dict)  # bus, rate_hz, loop, session: informative
    software: Mapping[str, str] = field(default_factory=dict)  # car_firmware: the car's FW_IDENT
    results: Mapping[str, Any] = field(default_factory=dict)  # timing, safety, frames, ...: informative
    twin: TwinRecord | None = None
    provenance: Provenance | None = None  # the rig's software (None: a rig-run/3 or older run.json)
    metadata: RunMetadata = field(default_factory=RunMetadata)
    schema: str = SCHEMA

    def __post_init__(self) -> None:
        RunStatus.parse(self.status)

    @property
    def run_status(self) -> RunStatus:
        """`status`, typed (RunStatus.parse)."""
        return RunStatus.parse(self.status)

    def path(self, run_dir: str | Path, name: str) -> Path:
        """A file of this run: run_dir / name, refused if it would leave run_dir."""
        root = Path(run_dir).resolve()
        target = (root / confined(name, "file")).resolve()
        if root != target and root not in target.parents:
            raise RunFormatError(f"{name!r} resolves outside the run directory {run_dir}")
        return target

    def to_dict(self) -> dict[str, Any]:
        if self.dbc is None:
            raise RunFormatError("RunRecord.dbc: missing; copy the DBC into the run directory (write_dbc) first")
        config = {"maneuver": self.maneuver.to_dict() if self.maneuver else None,
                  "controller": {"name": self.controller, **dict(self.controller_settings)},
                  "driver": self.driver, "speed_note": self.speed_note, **dict(self.settings)}
        driven = None
        if self.driven_car is not None:
            driven = {"emulated": self.emulated, **self.driven_car.to_dict()}
        doc = {"schema": self.schema, "status": self.status, "started_utc": self.started_utc,
               "ended_utc": self.ended_utc, "t0_epoch_s": self.t0_epoch_s, "t0_mono_s": self.t0_mono_s,
               "car": self.car.to_dict(), "driven_car": driven, "config": config,
               "dbc": {"file": self.dbc.file, "sha256": self.dbc.sha256}, "files": self.files.to_dict(),
               "software": dict(self.software), "twin": self.twin.to_dict() if self.twin is not None else None,
               "provenance": self.provenance.as_dict() if self.provenance is not None else None,
               "metadata": self.metadata.to_dict()}
        clash = sorted(set(self.results) & set(doc))
        if clash:
            raise RunFormatError(f"results key {clash[0]!r} is a run.json field of its own")
        doc.update(self.results)
        out: dict[str, Any] = jsonio.to_jsonable(doc)
        return out

    @classmethod
    def from_dict(cls, doc: Any, where: str = RUN_JSON) -> RunRecord:
        if not isinstance(doc, Mapping):
            raise RunFormatError(f"{where}: expected a JSON object")
        schema = doc.get("schema")
        if schema not in READABLE_SCHEMAS:
            raise RunFormatError(f"{where}: schema {schema!r}; expected one of {', '.join(READABLE_SCHEMAS)}")
        w = where + ":"
        config = _take(doc, "config", dict, w, False, {})
        controller = dict(_take(config, "controller", dict, w + " config", False, {}))
        controller_name = controller.pop("name", "none")
        man = config.get("maneuver")
        driven_doc = _take(doc, "driven_car", dict, w, False)
        driven, emulated = None, False
        if driven_doc is not None:
            driven_doc = dict(driven_doc)
            emulated = bool(driven_doc.pop("emulated", False))
            driven = CarRecord.from_dict(driven_doc, w + " driven_car")
        dbc_doc = _take(doc, "dbc", dict, w, schema == SCHEMA, {"file": DBC_FILE, "sha256": ""})
        twin_doc = _take(doc, "twin", dict, w, False)
        provenance = None
        if doc.get("provenance") is not None:
            try:
                provenance = Provenance.from_dict(doc["provenance"])
            except ValueError as exc:
                raise RunFormatError(f"{w} provenance: {exc}") from None
        try:
            metadata = RunMetadata.from_dict(_take(doc, "metadata", dict, w, False, {}), w + " metadata")
            twin = TwinRecord.from_dict(twin_doc, w + " twin") if twin_doc is not None else None
            dbc = DbcRecord(_take(dbc_doc, "file", str, w + " dbc"), _take(dbc_doc, "sha256", str, w + " dbc"))
            files = FilesRecord.from_dict(_take(doc, "files", dict, w, False, {}), w + " files")
        except RunFormatError as exc:
            raise RunFormatError(str(exc) if str(exc).startswith(w) else f"{w} {exc}") from None
        status = _take(doc, "status", str, w)
        RunStatus.parse(status, f"{w} status")
        return cls(
            status=status, car=CarRecord.from_dict(_take(doc, "car", dict, w), w + " car"),
            dbc=dbc, driven_car=driven, emulated=emulated,
            maneuver=ManeuverRecord.from_dict(man, w + " config.maneuver") if man is not None else None,
            driver=str(config.get("driver", "scripted")), controller=str(controller_name),
            controller_settings=controller, speed_note=str(config.get("speed_note", "")),
            started_utc=_take(doc, "started_utc", str, w, False), ended_utc=_take(doc, "ended_utc", str, w, False),
            t0_epoch_s=_number(doc, "t0_epoch_s", w), t0_mono_s=_number(doc, "t0_mono_s", w), files=files,
            settings={k: v for k, v in config.items() if k not in ("maneuver", "controller", "driver", "speed_note")},
            software=_take(doc, "software", dict, w, False, {}),
            results={k: v for k, v in doc.items() if k not in _TOP}, twin=twin, provenance=provenance,
            metadata=metadata, schema=schema)


def write_run(run_dir: str | Path, record: RunRecord) -> Path:
    """Write run_dir/run.json atomically; returns its path."""
    path = Path(run_dir) / RUN_JSON
    jsonio.write_atomic(path, record.to_dict())
    return path


def read_run(run_dir: str | Path) -> RunRecord:
    """The RunRecord of run_dir/run.json (RunFormatError or jsonio.JsonError naming the problem)."""
    path = Path(run_dir) / RUN_JSON
    return RunRecord.from_dict(jsonio.read(path), str(path))


def write_dbc(run_dir: str | Path, text: str, name: str = DBC_FILE) -> DbcRecord:
    """Copy the DBC the run uses into the run directory; its record (name and SHA-256 of the text)."""
    (Path(run_dir) / confined(name, "dbc.file")).write_text(text, encoding="utf-8")
    return DbcRecord(name, sha256_text(text))
