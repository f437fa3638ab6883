"""The validation report's .rrd: measured under /measured/<channel>, simulated under /simulated/<channel>
(with /<run label> appended when there are several runs), one timeline "time" in seconds since t = 0, and a
blueprint with one time-series view per channel."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from .analysis import RunAnalysis
from .config import ValidationConfig
from .report_figures import TITLES


def entity_paths(channel: str, label: str | None) -> tuple[str, str]:
    """(/measured/<channel>[/<label>], /simulated/<channel>[/<label>])."""
    suffix = f"/{label}" if label else ""
    return f"/measured/{channel}{suffix}", f"/simulated/{channel}{suffix}"


def blueprint(channels: Sequence[str]) -> rrb.Blueprint:
    """One time-series view per channel, measured and simulated together."""
    views = [rrb.TimeSeriesView(origin="/", contents=[f"/measured/{c}/**", f"/simulated/{c}/**"],
                                name=TITLES.get(c, c)) for c in channels]
    return rrb.Blueprint(rrb.Grid(*views), collapse_panels=True)


def write_rrd(analyses: Sequence[RunAnalysis], config: ValidationConfig, path: Path) -> Path:
    """Measured and simulated signals of every run on one timeline, with the per-channel blueprint."""
    rec = rr.RecordingStream("rig_validation_report")
    channels = list(config.channels.report)
    rec.save(str(path), default_blueprint=blueprint(channels))
    several = len(analyses) > 1
    for a in analyses:
        label = a.source.label if several else None
        for name in channels:
            meas_path, sim_path = entity_paths(name, label)
            ch = a.measured[name]
            rec.send_columns(meas_path, indexes=[rr.TimeColumn("time", duration=ch.t_s)],
                             columns=rr.Scalars.columns(scalars=ch.values))
            t_sim = a.simulated.t_s + a.alignment.offset_s
            rec.send_columns(sim_path, indexes=[rr.TimeColumn("time", duration=t_sim)],
                             columns=rr.Scalars.columns(scalars=a.simulated.series[name]))
    rec.flush()
    rec.disconnect()
    return path
