"""Validation reports: a logged run (or several repeats) in; HTML, Markdown, scores.json, series and an .rrd out.

    paths = make_report(["runs/2024..._fishhook_pid"], "report/")
    paths["html"], paths["markdown"], paths["scores"], paths["rrd"], paths["plots"], paths["figures"], paths["series"]

Layout of out_dir: report.html (self-contained, figures inlined as PNG with links to their SVG and PDF),
report.md (the same sections, figures from plots/), plots/<stem>.png, .svg and .pdf (validation.report_figures),
series/run<N>_<rate>Hz.csv and .parquet (the aligned series as scored, validation.report_series),
scores.json (SI units, validation.report_document), report.rrd (validation.report_rerun). The pieces:
report_document builds scores.json from the analyses, report_view lays it out as typed sections,
report_html and report_markdown print those. Angles and rates are shown in degrees at the edges only.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import sim
from rollover.outdir import make_output_dir
from runformat import jsonio

from .analysis import RunAnalysis, analyse
from .config import ValidationConfig, load_config
from .report_document import SCHEMA, scores_document  # noqa: F401  (the document's schema, re-exported)
from .report_figures import TITLES, axis_label, display, write_figures  # noqa: F401
from .report_html import html_page
from .report_markdown import markdown
from .report_rerun import write_rrd
from .report_series import write_series
from .report_view import alignment_sentence, build_view, summary_lines  # noqa: F401
from .rundir import load_source


def analyse_runs(run_dirs: Sequence[str | Path], config: ValidationConfig, car: sim.VehicleParams | None = None,
                 dbc: str | Path | None = None, reference: str = "car",
                 car_source: str | None = None, log_window_s: tuple[float, float] | None = None) -> list[RunAnalysis]:
    """Analyse every run; labels are made unique. `log_window_s` (T0, T1): the window by hand, seconds from
    each log's first frame (`rig report --window T0:T1`)."""
    analyses = [analyse(load_source(d, car, dbc, car_source), config, reference, log_window_s=log_window_s)
                for d in run_dirs]
    seen: dict[str, int] = {}
    out = []
    for a in analyses:
        label = a.source.label
        seen[label] = seen.get(label, 0) + 1
        if seen[label] > 1:
            a = dataclasses.replace(a, source=dataclasses.replace(a.source, label=f"{label}_{seen[label]}"))
        out.append(a)
    return out




def make_report(run_dirs: Sequence[str | Path], out_dir: str | Path, config: ValidationConfig | None = None,
                car: sim.VehicleParams | None = None, dbc: str | Path | None = None,
                reference: str = "car", car_source: str | None = None,
                log_window_s: tuple[float, float] | None = None) -> dict:
    """Analyse the runs and write the report files; returns their paths. `car` overrides the model car of
    every run (`car_source`: the file or preset it came from, shown in the report with its hash);
    `log_window_s` (T0, T1) sets the window by hand, seconds from each log's first frame."""
    if not run_dirs:
        raise ValueError("make_report needs at least one run directory or log")
    config = config or load_config()
    analyses = analyse_runs(run_dirs, config, car, dbc, reference, car_source, log_window_s)
    out = Path(out_dir)
    make_output_dir(out / "plots")
    make_output_dir(out / "series")
    doc = scores_document(analyses, config, reference)
    figures = write_figures(analyses, config, out / "plots")
    series = write_series(analyses, out / "series")
    view = build_view(doc, figures, series, out)
    paths = {"scores": out / "scores.json", "html": out / "report.html", "markdown": out / "report.md",
             "rrd": out / "report.rrd", "plots": [f.png for f in figures], "figures": figures, "series": series}
    paths["scores"].write_text(jsonio.dumps(doc))
    paths["markdown"].write_text(markdown(view))
    paths["html"].write_text(html_page(view))
    write_rrd(analyses, config, paths["rrd"])
    return paths
