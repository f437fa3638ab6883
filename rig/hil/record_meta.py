"""run.json as the recorder fills it in: at the start, the rig's provenance; at the end, the status, the files,
the results, the twin's summary and the car's firmware identity.

run.json's fields, schema version and reader are runformat.run's (docs/run-format.md); this module only
decides which of the rig's values goes to which field, so RunRecorder keeps to owning the files.

    record = started(record, dbc, files)                          # "running", provenance filled in
    record = finished(record, status, final, files, results, twin)

The provenance (runformat.provenance: the project's version, git commit and dirty flag, every declared
dependency's installed version) is what validation's scores.json and the identification JSON record too,
so a run and the report made from it name their software the same way. It is read once per process (git
and the package metadata: tens of ms) before the loop starts, never during it.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from runformat.provenance import provenance
from runformat.run import DbcRecord, FilesRecord, RunRecord, RunState, RunStatus, TwinRecord

FINAL_FIELDS = ("ended_utc", "t0_epoch_s", "t0_mono_s")  # of the close's `final`: run.json fields of their own
SOFTWARE = "software"  # of `final`: merged into run.json's software (the car's FW_IDENT, heard during the run)


def started(record: RunRecord, dbc: DbcRecord, files: FilesRecord) -> RunRecord:
    """run.json at the start: status running, the DBC and files, and the provenance of the software running."""
    return dataclasses.replace(record, status=RunState.RUNNING.value, dbc=dbc, files=files,
                               provenance=record.provenance or provenance())


def results_of(final: Mapping[str, Any]) -> dict[str, Any]:
    """The close's `final` without its run.json fields of their own: the results (timing, safety, ...)."""
    return {k: v for k, v in final.items() if k not in FINAL_FIELDS and k != SOFTWARE}


def finished(record: RunRecord, status: str | RunStatus, final: Mapping[str, Any], files: FilesRecord,
             results: Mapping[str, Any], twin: TwinRecord | None) -> RunRecord:
    """run.json at the end: the status, ended_utc and t0 from `final`, the results added to the record's, the
    car's firmware identity (final["software"]["car_firmware"], FW_IDENT) added to its software."""
    return dataclasses.replace(
        record, status=str(status), files=files, results={**record.results, **results}, twin=twin,
        software={**record.software, **final.get(SOFTWARE, {})},
        **{k: final[k] for k in FINAL_FIELDS if k in final})
