"""The car side of the CAN contract: the DBC, frame integrity, and the car's firmware reference.

`database()` loads the packaged `car.dbc`, the single source of truth for frame IDs, layouts,
scaling, units and rates. The rig talks to the car through `firmware_proto.codec` (encode and
decode with counter and CRC) and `firmware_proto.rx_check` (per-frame validity).
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path

import cantools
from cantools.database.can import Database

DBC_NAME = "car.dbc"


def dbc_text() -> str:
    """Text of the packaged DBC, read through importlib.resources so it works from a wheel too."""
    return importlib.resources.files(__name__).joinpath(DBC_NAME).read_text(encoding="utf-8")


def database(path: str | Path | None = None) -> Database:
    """A fresh cantools database of the packaged car.dbc, or of the DBC file at `path`."""
    if path is None:
        return cantools.database.load_string(dbc_text(), database_format="dbc", strict=True)
    return cantools.database.load_file(str(path), database_format="dbc", strict=True)
