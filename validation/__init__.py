"""Sim-vs-measured validation: a logged run in, a report out.

    from validation import make_report, identify
    paths = make_report(["runs/<run>"], "report/")       # HTML, Markdown, scores.json, report.rrd
    result = identify(["runs/<run>"])                    # fitted parameters with confidence intervals

Pipeline (one module per step): logs (python-can logs to per-ID arrays) -> decode (vectorised DBC
decoding with E2E checks) -> measured (channels on uniform grids, offline roll estimate) -> resim
(the 8-DOF model with the measured inputs) -> align (cross-correlation offset) -> scores (RMSE,
peaks, Pearson r, iso18571 rating, pass rules from config) -> report; identify fits parameters.
"""
from .analysis import RunAnalysis, analyse
from .config import ConfigError, ValidationConfig, load_config
from .decode import LogDecoder
from .logs import LogError, read_log
from .report import make_report
from .rundir import RunError, load_source

__all__ = ["RunAnalysis", "analyse", "ConfigError", "ValidationConfig", "load_config", "LogDecoder", "LogError",
           "read_log", "make_report", "RunError", "load_source"]
