"""The per-tick trace's schema: its columns (name -> Arrow type), the typed row the loop fills each tick
(`TraceRow`, one field per column, in column order; `TraceRowSlots`, filled by column name), phase
dictionaries, the batch (a numpy structured array of TRACE_DTYPE: each tick's row one C-level assignment
after the tick's commands, ~1.6 us, where filling 47 column arrays by name cost ~20 us; it crosses to the
record writer as the array's bytes, split into columns there) and the Arrow record batch the writer
appends to trace.arrow.

Part of the run format: imported by the loop (it fills rows), the record writer process (it writes
batches) and rig.hil.telemetry (it plots columns); it imports none of the rig, nor sim, so the writer
process stays light.
"""
from __future__ import annotations

import enum
import keyword
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from runformat.run import SCHEMA  # the run format version, also stamped in trace.arrow's schema metadata
WHEELS = ("fl", "fr", "rl", "rr")  # sim.WHEELS, spelled out so the record writer process need not import sim


def _wheel(prefix: str, suffix: str) -> list[str]:
    return [f"{prefix}_{w}{suffix}" for w in WHEELS]


class SessionPhase(enum.StrEnum):
    """A phase of a run's session (rig.hil.session), as the trace's `phase` column and the loop's TickPlan name it.

    A str-valued enum: its values are the trace's dictionary, so trace.arrow's bytes are what plain strings
    gave. The order is the dictionary's and a phase's code is its index: a new phase goes last, so the codes
    of old traces keep their meaning."""

    CONNECT = "connect"
    CALIBRATE = "calibrate"
    ARM = "arm"
    APPROACH = "approach"
    MANEUVER = "maneuver"
    STOP = "stop"
    DONE = "done"
    BRAKE = "brake"


# Per-tick trace columns: name -> Arrow type. Phases are dictionary-encoded strings.
SESSION_PHASES = tuple(p.value for p in SessionPhase)
MANEUVER_PHASES = ("none", "wait", "ramp", "dwell", "countersteer", "hold", "return", "done")
_F, _B = pa.float64(), pa.bool_()
_DICT = pa.dictionary(pa.int8(), pa.string())
TRACE_COLUMNS: dict[str, pa.DataType] = {
    "tick": pa.int64(), "t_s": _F, "t_mono_s": _F,
    "wake_lateness_s": _F, "compute_s": _F, "overrun": _B, "skipped_deadlines": pa.int32(),
    "sensor_age_s": _F, "sensor_to_brake_s": _F,
    "phase": _DICT, "maneuver_phase": _DICT, "car_state": pa.int8(),
    "sensors_valid": _B, "sensors_fresh": _B, "controller_active": _B, "brakes_released_by_safety": _B,
    "rx_frames": pa.int16(), "rx_rejected": pa.int16(),
    "gyro_x_radps": _F, "gyro_y_radps": _F, "gyro_z_radps": _F,
    "accel_x_mps2": _F, "accel_y_mps2": _F, "accel_z_mps2": _F,
    **{n: _F for n in _wheel("wheel_speed", "_radps")}, "steer_meas_rad": _F,
    "roll_est_rad": _F, "roll_rate_est_radps": _F, "yaw_rate_est_radps": _F, "ay_est_mps2": _F,
    "speed_est_mps": _F, "ltr_est": _F,
    "brake_request_Nm": _F,  # signed: > 0 asks for the right (outer in a left turn) side
    **{n: _F for n in _wheel("brake_torque_cmd", "_Nm")}, **{n: _F for n in _wheel("brake_duty", "")},
    "steer_cmd_rad": _F, "throttle_cmd": _F, "speed_target_mps": _F,
}
DICTIONARIES = {"phase": SESSION_PHASES, "maneuver_phase": MANEUVER_PHASES}
TRACE_SCHEMA = pa.schema([pa.field(name, typ) for name, typ in TRACE_COLUMNS.items()],
                         metadata={"schema": SCHEMA, "units": "SI; names carry the unit"})


class TraceRow(NamedTuple):
    """One tick of the trace, field for column (phases as their dictionary codes, car_state -1: unknown)."""

    tick: int
    t_s: float
    t_mono_s: float
    wake_lateness_s: float
    compute_s: float
    overrun: bool
    skipped_deadlines: int
    sensor_age_s: float
    sensor_to_brake_s: float
    phase: int
    maneuver_phase: int
    car_state: int
    sensors_valid: bool
    sensors_fresh: bool
    controller_active: bool
    brakes_released_by_safety: bool
    rx_frames: int
    rx_rejected: int
    gyro_x_radps: float
    gyro_y_radps: float
    gyro_z_radps: float
    accel_x_mps2: float
    accel_y_mps2: float
    accel_z_mps2: float
    wheel_speed_fl_radps: float
    wheel_speed_fr_radps: float
    wheel_speed_rl_radps: float
    wheel_speed_rr_radps: float
    steer_meas_rad: float
    roll_est_rad: float
    roll_rate_est_radps: float
    yaw_rate_est_radps: float
    ay_est_mps2: float
    speed_est_mps: float
    ltr_est: float
    brake_request_Nm: float
    brake_torque_cmd_fl_Nm: float
    brake_torque_cmd_fr_Nm: float
    brake_torque_cmd_rl_Nm: float
    brake_torque_cmd_rr_Nm: float
    brake_duty_fl: float
    brake_duty_fr: float
    brake_duty_rl: float
    brake_duty_rr: float
    steer_cmd_rad: float
    throttle_cmd: float
    speed_target_mps: float


if TraceRow._fields != tuple(TRACE_COLUMNS):
    raise ImportError("runformat.trace_schema: TraceRow's fields must be TRACE_COLUMNS, in order")


def _compiled_values() -> Any:
    """TraceRowSlots.values, compiled from TRACE_COLUMNS as namedtuple compiles its methods: one tuple display
    of the slots in column order (~2 us less than operator.attrgetter over 47 slots, whose C calls are not
    specialised as the display's slot loads are)."""
    bad = [n for n in TRACE_COLUMNS if not n.isidentifier() or keyword.iskeyword(n)]
    if bad:
        raise ImportError(f"runformat.trace_schema: column {bad[0]!r} is not a Python identifier")
    source = "def values(self):\n    return (" + ", ".join(f"self.{n}" for n in TRACE_COLUMNS) + ",)\n"
    namespace: dict[str, Any] = {}
    exec(compile(source, "<runformat.trace_schema: TraceRowSlots.values>", "exec"), namespace)  # noqa: S102
    return namespace["values"]


class TraceRowSlots:
    """One tick's row, filled by column name: `row.tick = ...`, a slot per TRACE_COLUMNS column.

    The loop takes a fresh row each tick, fills every column by its name and appends `row.values()`, the
    values in column order: the order is the schema's, never a hand-kept tuple's, and a column left
    unfilled is an AttributeError naming it at the first tick, never last tick's value.
    bench/bench_trace_row.py measures the per-tick cost against the positional tuple it replaced."""

    __slots__ = tuple(TRACE_COLUMNS)
    values = _compiled_values()  # (self) -> the row's values as a tuple in TRACE_COLUMNS (TraceRow's) order


# dictionary value -> code; a SessionPhase finds its code too (a str-valued enum hashes and compares as its value)
PHASE_CODES = {name: {v: i for i, v in enumerate(values)} for name, values in DICTIONARIES.items()}


class TraceBuffer:
    """One batch of ticks in a numpy structured array of TRACE_DTYPE: the loop appends a row's values per tick
    (TraceRowSlots.values(), or a TraceRow: a tuple in the columns' order) after the tick's commands are sent
    (one C-level row assignment, ~1.6 us); a full batch travels to the record writer as the array's bytes
    (`rows`), split into columns in that process (`columns_of`). Converting and pickling 47 columns in the
    loop's slack cost 0.3-1.1 ms a batch, more than the slack: the job was forced past its deadline (bench_loop:
    756 of 1806 jobs forced in 60 s) and made the next wake late. `columns` are writable views."""

    def __init__(self, rows: int):
        self.capacity = rows
        self.n = 0
        self.array = np.zeros(rows, dtype=TRACE_DTYPE)

    @property
    def dtype(self) -> np.dtype:
        return TRACE_DTYPE

    @property
    def columns(self) -> dict[str, np.ndarray]:
        """Every column as a (writable) view of the batch."""
        return {name: self.array[name] for name in TRACE_COLUMNS}

    @property
    def full(self) -> bool:
        return self.n >= self.capacity

    def append(self, row: tuple[Any, ...]) -> None:
        self.array[self.n] = row
        self.n += 1

    def rows(self) -> np.ndarray:
        """The filled rows (a view of the batch's structured array)."""
        return self.array[: self.n]

    def take(self) -> dict[str, np.ndarray]:
        """The filled rows as contiguous columns, and a fresh buffer for the next batch."""
        out = columns_of(self.rows())
        self.array = np.zeros(self.capacity, dtype=TRACE_DTYPE)
        self.n = 0
        return out


def columns_of(rows: np.ndarray) -> dict[str, np.ndarray]:
    """Contiguous numpy columns of trace rows (a structured array of TRACE_DTYPE)."""
    return {name: np.ascontiguousarray(rows[name]) for name in TRACE_COLUMNS}


def rows_of(columns: Mapping[str, np.ndarray]) -> np.ndarray:
    """Trace rows (a structured array of TRACE_DTYPE) from numpy columns of equal length."""
    n = len(columns["tick"])
    rows = np.zeros(n, dtype=TRACE_DTYPE)
    for name in TRACE_COLUMNS:
        rows[name] = columns[name]
    return rows


def rows_from_bytes(payload: bytes) -> np.ndarray:
    """Trace rows from the bytes of a TRACE_DTYPE array (the record writer's pipe)."""
    if len(payload) % TRACE_DTYPE.itemsize:
        raise ValueError(f"trace rows: {len(payload)} bytes is not a whole number of {TRACE_DTYPE.itemsize}-byte rows")
    return np.frombuffer(payload, dtype=TRACE_DTYPE)


def _numpy_type(typ: pa.DataType) -> Any:
    if pa.types.is_dictionary(typ):
        return np.int8
    return typ.to_pandas_dtype()


TRACE_DTYPE = np.dtype([(name, _numpy_type(typ)) for name, typ in TRACE_COLUMNS.items()])


def record_batch(columns: Mapping[str, np.ndarray]) -> pa.RecordBatch:
    """An Arrow record batch of the trace schema from numpy columns (dictionary columns as codes)."""
    arrays = []
    for field in TRACE_SCHEMA:
        col = columns[field.name]
        if field.name in DICTIONARIES:
            arrays.append(pa.DictionaryArray.from_arrays(pa.array(col, pa.int8()), _DICTIONARY_ARRAYS[field.name]))
        else:
            arrays.append(pa.array(col, field.type))
    return pa.RecordBatch.from_arrays(arrays, schema=TRACE_SCHEMA)


_DICTIONARY_ARRAYS = {name: pa.array(values, pa.string()) for name, values in DICTIONARIES.items()}


def warm_up_arrow() -> None:
    """Build and write one batch in memory: the first of each costs 10-20 ms, too much inside the loop."""
    buffer = TraceBuffer(1)
    buffer.n = 1
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, TRACE_SCHEMA) as writer:
        writer.write_batch(record_batch(buffer.columns))
