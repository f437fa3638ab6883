"""manifest.json: the campaign directory's record of a study, written by `rig campaign`, read by the report.

    manifest = read_manifest(campaign_dir)          # -> Manifest (schema rig-campaign/1)
    manifest.entries["fishhook-40kph-none-r1"].status   # "pending" | "running" | "done" | "failed" | ...

One entry per planned run, in the campaign's (seeded, randomised) order. `done` is the only final
status: a run that failed, was skipped by the operator, was interrupted (Ctrl-C) or was left `running`
by a crash stays to be done and is attempted again when the same campaign command runs again; every
attempt is kept in the entry's `attempts`. The file is rewritten atomically (temporary file, fsync,
rename: runformat.jsonio.write_atomic) after every change, so a crash never loses a finished run.
Run directories are named relative to the campaign directory and confined to it.

This module knows the file only; `rig.campaign.campaign` decides what to run, `validation.campaign_report`
reads the runs it names.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .jsonio import read, write_atomic
from .run import RunFormatError, confined

SCHEMA = "rig-campaign/1"
MANIFEST = "manifest.json"
STATUSES = ("pending", "running", "done", "failed", "skipped", "interrupted")


@dataclass(frozen=True)
class Attempt:
    """One try at a planned run."""

    status: str  # running | done | failed | skipped | interrupted
    started_utc: str
    run_dir: str | None = None  # relative to the campaign directory
    detail: str = ""
    duration_s: float | None = None
    check: dict[str, Any] | None = None  # the pre-run check's findings


@dataclass
class Entry:
    """A planned run: what it is, its status and its attempts."""

    id: str
    maneuver: str
    speed_kph: float
    controller: str
    repeat: int
    status: str = "pending"
    run_dir: str | None = None  # the done attempt's run directory
    attempts: list[Attempt] = field(default_factory=list)

    @property
    def test(self) -> tuple[str, float, str]:
        """What makes two entries repeats of one test in this campaign."""
        return self.maneuver, self.speed_kph, self.controller


@dataclass
class Manifest:
    """The whole manifest.json."""

    name: str
    plan: dict[str, Any]  # the plan as loaded (its TOML as a table)
    plan_sha256: str
    emulated: bool
    entries: dict[str, Entry]  # in the campaign's run order
    created_utc: str
    sil_prediction: str | None = None  # file in the campaign directory
    schema: str = SCHEMA

    @property
    def order(self) -> list[str]:
        return list(self.entries)

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in STATUSES}
        for e in self.entries.values():
            out[e.status] += 1
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"schema": self.schema, "name": self.name, "created_utc": self.created_utc,
                "plan_sha256": self.plan_sha256, "emulated": self.emulated, "plan": self.plan,
                "sil_prediction": self.sil_prediction, "order": self.order, "counts": self.counts(),
                "entries": [dataclasses.asdict(e) for e in self.entries.values()]}


def manifest_path(campaign_dir: str | Path) -> Path:
    return Path(campaign_dir) / MANIFEST


def write_manifest(campaign_dir: str | Path, manifest: Manifest) -> Path:
    """Atomically (re)write the manifest."""
    path = manifest_path(campaign_dir)
    write_atomic(path, manifest.to_dict())
    return path


def read_manifest(campaign_dir: str | Path) -> Manifest:
    """The campaign directory's manifest; RunFormatError names the file and what is wrong."""
    path = manifest_path(campaign_dir)
    if not path.is_file():
        raise RunFormatError(f"{path}: no campaign manifest (expected a directory written by `rig campaign`)")
    doc = read(path)
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise RunFormatError(f"{path}: schema {doc.get('schema') if isinstance(doc, dict) else doc!r}, "
                             f"expected {SCHEMA!r}")
    try:
        entries = {}
        for raw in doc["entries"]:
            attempts = [Attempt(**a) for a in raw.get("attempts", [])]
            entry = Entry(**{**raw, "attempts": attempts})
            if entry.status not in STATUSES:
                raise RunFormatError(f"{path}: entry {entry.id}: status {entry.status!r}, expected one of {STATUSES}")
            if entry.run_dir is not None:
                confined(entry.run_dir, f"{path}: entry {entry.id}: run_dir")
            entries[entry.id] = entry
        return Manifest(name=doc["name"], plan=doc["plan"], plan_sha256=doc["plan_sha256"], emulated=doc["emulated"],
                        entries=entries, created_utc=doc["created_utc"], sil_prediction=doc.get("sil_prediction"))
    except (KeyError, TypeError) as exc:
        raise RunFormatError(f"{path}: not a {SCHEMA} manifest ({type(exc).__name__}: {exc})") from None
