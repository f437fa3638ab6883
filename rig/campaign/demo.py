"""The demo's measurements: peaks of a run's maneuver phase from its trace, the sim-vs-measured report,
and the study's second half: identify the driven car from the runs and report again with it.

Used by `rig demo` (which prints them) and the HIL tests (which assert on them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import sim
from runformat import jsonio
from rollover.outdir import make_output_dir


@dataclass(frozen=True)
class BeforeAfter:
    """The model before and after identification: reports, the identified car file, R per run and channel."""

    report_before: dict
    report_after: dict
    car_file: Path
    identified: object  # validation.identify.IdentifyResult
    rows: list[dict]  # run, channel, key, R_before, grade_before, R_after, grade_after
    verdicts: dict  # run -> (passed before, passed after)
    passed_before: bool
    passed_after: bool


def identify_and_report(run_dirs: list[Path], out_dir: Path, report_before: dict | None = None) -> BeforeAfter:
    """Identify the car from the runs (their model car as the start), write <car>_identified.toml in out_dir,
    and the report with it (out_dir/report_identified); `report_before`: the nominal model's report, if made."""
    import json

    from validation.identify import identify
    from validation.report import make_report
    out_dir = Path(out_dir)
    make_output_dir(out_dir)
    result = identify([str(d) for d in run_dirs])
    car_file = out_dir / f"{result.params.name}.toml"
    car_file.write_text(sim.params_to_toml(result.params))
    (car_file.with_suffix(".json")).write_text(_dumps(result.as_dict()))
    if report_before is None:
        report_before = make_report([str(d) for d in run_dirs], str(out_dir / "report_nominal"))
    after = make_report([str(d) for d in run_dirs], str(out_dir / "report_identified"), car=result.params,
                        car_source=str(car_file))
    doc_b = json.loads(Path(report_before["scores"]).read_text())
    doc_a = json.loads(Path(after["scores"]).read_text())
    rows = []
    for rb, ra in zip(doc_b["runs"], doc_a["runs"]):
        for name, sb in rb["scores"].items():
            sa = ra["scores"][name]
            rows.append({"run": rb["label"], "channel": name, "key": sb["key"],
                         "R_before": sb["iso18571"]["overall"], "grade_before": sb["iso18571"]["grade"],
                         "R_after": sa["iso18571"]["overall"], "grade_after": sa["iso18571"]["grade"]})
    verdicts = {rb["label"]: (bool(rb["passed"]), bool(ra["passed"])) for rb, ra in zip(doc_b["runs"], doc_a["runs"])}
    return BeforeAfter(report_before, after, car_file, result, rows, verdicts, bool(doc_b["passed"]),
                       bool(doc_a["passed"]))


def _dumps(doc) -> str:
    return jsonio.dumps(doc)


def validation_report(run_dirs: list[Path], out_dir: Path) -> dict:
    """The sim-vs-measured report of the runs (validation.report.make_report): paths of html, markdown, rrd."""
    from validation.report import make_report
    return make_report([str(d) for d in run_dirs], str(out_dir))


def maneuver_peaks(run_dir: Path) -> dict:
    """The campaign report's peaks of the rig's estimates over the maneuver phase (one rule,
    validation.campaign_report.run_peaks), and the peak commanded brake torque."""
    from validation.campaign_report import maneuver_columns, run_peaks
    torque = maneuver_columns(run_dir, [f"brake_torque_cmd_{w}_Nm" for w in sim.WHEELS])
    peak_torque = max((float(np.nanmax(t)) for t in torque.values() if t.size), default=math.nan)
    return {**run_peaks(run_dir), "peak_brake_torque_Nm": peak_torque}


