"""The demo's measurements: peaks of a run's maneuver phase from its trace, and the sim-vs-measured report.

Used by `rig demo` (which prints them) and the HIL tests (which assert on them).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import sim
from rig.record import read_trace


def validation_report(run_dirs: list[Path], out_dir: Path) -> dict:
    """The sim-vs-measured report of the runs (validation.report.make_report): paths of html, markdown, rrd."""
    from validation.report import make_report
    return make_report([str(d) for d in run_dirs], str(out_dir))


def maneuver_peaks(run_dir: Path) -> dict:
    """Peaks of the rig's measured estimates over the maneuver phase of a run."""
    table = read_trace(run_dir / "trace.arrow")
    phase = np.asarray(table.column("phase").to_pylist())
    sel = phase == "maneuver"
    if not sel.any():
        return {"peak_roll_rad": math.nan, "peak_abs_ltr": math.nan, "peak_roll_rate_radps": math.nan,
                "speed_lost_mps": math.nan, "peak_brake_torque_Nm": math.nan}
    col = {n: table.column(n).to_numpy(zero_copy_only=False)[sel] for n in
           ("roll_est_rad", "ltr_est", "roll_rate_est_radps", "speed_est_mps", *(
               f"brake_torque_cmd_{w}_Nm" for w in sim.WHEELS))}
    torque = np.column_stack([col[f"brake_torque_cmd_{w}_Nm"] for w in sim.WHEELS])
    return {"peak_roll_rad": float(np.nanmax(np.abs(col["roll_est_rad"]))),
            "peak_abs_ltr": float(np.nanmax(np.abs(col["ltr_est"]))),
            "peak_roll_rate_radps": float(np.nanmax(np.abs(col["roll_rate_est_radps"]))),
            "speed_lost_mps": float(col["speed_est_mps"][0] - col["speed_est_mps"][-1]),
            "peak_brake_torque_Nm": float(np.nanmax(torque))}
