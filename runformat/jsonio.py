"""The project's one JSON writer and reader: strict JSON (RFC 8259), no NaN or Infinity, atomic writes.

    text = dumps({"x": np.float64(1.5), "t": (1, 2), "nan": float("nan")})   # NaN -> null
    write_atomic(path, doc)                    # temporary file, fsync, rename: readers never see half a file
    doc = read(path)                           # refuses NaN / Infinity tokens and names the file

numpy scalars and arrays, tuples, paths and dataclasses are converted; a non-finite float becomes
null (JSON has no NaN: Python's default `NaN` token is not JSON and strict parsers refuse it).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from rollover.errors import InputError


class JsonError(InputError, ValueError):
    """A document that is not strict JSON; the message names the file."""


def to_jsonable(obj: Any) -> Any:
    """A copy of obj made of dict, list, str, int, float (finite), bool and None."""
    if obj is None or isinstance(obj, (str, bool)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, np.bool_):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [to_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text of obj (see to_jsonable), with a final newline."""
    return json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n"


def write_atomic(path: str | Path, obj: Any) -> None:
    """Write dumps(obj) to a temporary file next to `path` and rename it over `path`."""
    path = Path(path)
    text = dumps(obj)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _refuse(token: str) -> NoReturn:
    raise ValueError(f"{token} is not JSON")


def loads(text: str, where: str = "<json>") -> Any:
    """Parse strict JSON; NaN, Infinity and -Infinity are refused."""
    try:
        return json.loads(text, parse_constant=_refuse)
    except ValueError as exc:  # JSONDecodeError is a ValueError
        raise JsonError(f"{where}: not strict JSON: {exc}") from None


def read(path: str | Path) -> Any:
    """The strict JSON document in the file at `path`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise JsonError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise JsonError(f"{path}: not UTF-8 text; expected JSON") from None
    return loads(text, str(path))
