"""Sim-vs-measured validation: a logged run in, a report out.

    from validation import make_report, identify
    paths = make_report(["runs/<run>"], "report/")       # HTML, Markdown, scores.json, report.rrd
    result = identify(["runs/<run>"])                    # fitted parameters with confidence intervals

Pipeline (one module per step): logs (python-can logs to per-ID arrays) -> decode (vectorised DBC
decoding with E2E checks) -> window (t = 0 and the scored window; found in a bare log) -> measured
(channels on uniform grids, offline roll estimate) -> resim (the 8-DOF model with the measured inputs)
-> align (cross-correlation offset) -> scores (RMSE, peaks, Pearson r, iso18571 rating, pass rules
from config) -> report; identify fits parameters; structure says whether the model's structure is
adequate (residuals against the sensors' noise floor).
"""
import importlib

# Loaded on first use, so `import validation.iso18571` (or .decode) alone does not pull in the report's
# matplotlib and Rerun, nor scipy's optimiser (seconds and hundreds of MB).
_EXPORTS = {"RunAnalysis": "analysis", "analyse": "analysis", "ConfigError": "config", "ValidationConfig": "config",
            "load_config": "config", "LogDecoder": "decode", "LogError": "logs", "read_log": "logs",
            "make_report": "report", "RunError": "rundir", "load_source": "rundir", "identify": "identify"}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
