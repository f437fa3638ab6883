"""The on-disk contract between the rig (which records runs) and validation (which reads them).

`runformat.run` is run.json (schema dataclasses, one writer and reader), `runformat.jsonio` the one
strict-JSON helper, `runformat.trace` the trace.arrow file, `runformat.trace_schema` its columns and
rows. This package imports neither `rig` nor `validation` nor `sim`, so both sides and the test factory
can use it without importing each other.
"""
from .jsonio import JsonError, dumps, read as read_json, write_atomic
from .run import (DBC_FILE, RUN_JSON, SCHEMA, CarRecord, DbcRecord, FilesRecord, ManeuverRecord, RunFormatError,
                  RunRecord, confined, params_sha256, read_run, sha256_text, write_dbc, write_run)

__all__ = ["JsonError", "dumps", "read_json", "write_atomic", "DBC_FILE", "RUN_JSON", "SCHEMA", "CarRecord",
           "DbcRecord", "FilesRecord", "ManeuverRecord", "RunFormatError", "RunRecord", "confined", "params_sha256",
           "read_run", "sha256_text", "write_dbc", "write_run"]
