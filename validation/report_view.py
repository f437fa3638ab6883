"""What a validation report shows, as typed sections the HTML and Markdown renderers print alike.

build_view reads the scores document (validation.report_document, what scores.json holds) with the figures
and series files and lays it out: the title and the overall verdict first (a report with a failing run says
FAIL before anything else), the summary across runs (per test: each run's verdict, the measured roll and LTR
peaks with the simulation's peak error, each key channel's R beside its noise floor, mean +/- spread over
repeats), then the repeated runs' sections and one section per run. Values are in display units (degrees
for angles and rates); times are seconds since each run's t = 0; paths are relative to the report.
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runformat.provenance import describe

from .report_figures import DEG, TITLES, Figure, display
from .report_series import SeriesFile


@dataclass(frozen=True)
class Table:
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class FigureRef:
    """A figure as the report shows it: the PNG to inline, the three files' paths relative to the report."""

    stem: str
    png: Path
    png_rel: str
    svg_rel: str
    pdf_rel: str


@dataclass(frozen=True)
class Section:
    title: str
    facts: tuple[tuple[str, str], ...] = ()
    tables: tuple[Table, ...] = ()
    notes: tuple[str, ...] = ()
    figures: tuple[FigureRef, ...] = ()


@dataclass(frozen=True)
class ReportView:
    title: str
    passed: bool
    verdict: str  # "FAIL: 1 of 2 runs pass"
    rule: str
    generated_utc: str
    summary: Table
    summary_notes: tuple[str, ...]
    sections: tuple[Section, ...]


# ---- sentences of one run (scores.json's run entry) ----------------------------------------------------

def fmt(x, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(x)
    return f"{x:.{digits}g}"


def relative(path: str | Path, out_dir: Path | None) -> str:
    """A path as seen from the report's directory (as given when there is none)."""
    if out_dir is None:
        return str(path)
    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(out_dir).resolve())).as_posix()
    except ValueError:  # another drive
        return str(path)


def window_sentence(run: dict) -> str:
    """The scored window after t = 0 and in the log's own time, and how it was found."""
    w = run.get("window") or {}
    text = f"{run['window_s'][0]:.3f} .. {run['window_s'][1]:.3f} s after t = 0, first steer at {run['steer_onset_s']:.3f} s"
    if w:
        a, b = w["scored_from_log_start_s"]
        text += (f"; {a:.3f} .. {b:.3f} s of the log's {w['log_duration_s']:.3f} s (from its first frame); "
                 f"found from {w['source']}")
    return text


def structure_sentence(run: dict) -> str:
    """The model-structure verdict of a run with its evidence (the model as given, parameters not fitted)."""
    ms = run.get("model_structure")
    if not ms:
        return "not assessed"
    worst = {}
    for w in ms["whiteness"]:
        if w["channel"] not in worst or w["ratio"] > worst[w["channel"]]["ratio"]:
            worst[w["channel"]] = w
    text = ("adequate" if ms["adequate"] else "NOT adequate: " + "; ".join(ms["reasons"]))
    text += (" (the model with these parameters; residuals' Ljung-Box Q against the sensors' noise floor: "
             + ", ".join(f"{c} x{w['ratio']:.2f}" for c, w in worst.items())
             + f"; cost x{ms['cost']['ratio']:.2f} its floor; `rig identify` tells the parameters' share from the "
               f"structure's)")
    return text


def gaps_sentence(per_message: dict, t0_epoch_s: float = 0.0) -> str:
    """Per frame with gaps: how many, and the longest (its start after t = 0, its length)."""
    parts = [f"{name} {m['gaps']} (longest {m['max_gap_s'] * 1e3:.1f} ms at t = "
             f"{m['longest_gaps'][0]['start_s'] - t0_epoch_s:.3f} s)"
             for name, m in per_message.items() if m.get("gaps")]
    return "; ".join(parts) or "none"


def alignment_sentence(al: dict) -> str:
    """The offset, and which way the simulation was moved (its sign)."""
    off = al["offset_s"]
    if off > 0:
        how = f"the measurement lags the simulation: the simulation was moved {off * 1e3:.2f} ms later"
    elif off < 0:
        how = f"the measurement leads the simulation: the simulation was moved {-off * 1e3:.2f} ms earlier"
    else:
        how = "no shift"
    return f"offset {off * 1e3:+.2f} ms on {al['channel']} (correlation {al['correlation']:.4f}); {how}"


def verdict_sentence(run: dict) -> str:
    text = "PASS" if run["passed"] else "FAIL: " + "; ".join(run["failures"])
    if run.get("warnings"):
        text += " (WARNING: " + "; ".join(run["warnings"]) + ")"
    return text


def scoring_sentence(run: dict) -> str:
    parts = []
    for name, n in run["scoring"].items():
        filt = f", low-pass {n['lowpass_hz']:g} Hz" if n["lowpass_hz"] else ""
        parts.append(f"{name}: {n['n_samples']} samples at {n['scored_rate_hz']:.0f} Hz{filt}, "
                     f"DTW band +/-{n['dtw_band_samples']} samples ({n['dtw_band_s'] * 1e3:.0f} ms)")
    first = next(iter(run["scoring"].values()))
    return (f"Resampling: {first['resampling']}. Band: {first['dtw_band_rule'].split(' (')[0]}. "
            + "; ".join(parts) + ".")


FLOOR_NOTE = ("R floor: the noise floor, the R a model identical to the car reaches given the sensors (the model's "
              "own output through the sensors' noise at the level the log shows, scored as the run; mean [min, max] "
              "over {draws} draws).")


def floor_cell(sc: dict) -> str:
    f = sc.get("noise_floor")
    if not f:
        return "-"
    return f"{f['r_mean']:.3f} [{f['r_min']:.3f}, {f['r_max']:.3f}]"


def caveats(run: dict) -> list[str]:
    """A sentence per channel whose corridor is wider than its variation."""
    return [f"{name}: {sc['corridor']['caveat']}" for name, sc in run["scores"].items()
            if sc.get("corridor", {}).get("caveat")]


SCORE_COLUMNS = ("channel", "unit", "RMSE", "NRMSE", "peak meas", "peak sim", "peak t err (s)", "r",
                 "Z", "E_P", "E_M", "E_S", "R", "R floor", "grade", "corridor")


def score_rows(run: dict) -> list[list[str]]:
    """Rows of one run's score table, in display units."""
    rows = []
    for name, sc in run["scores"].items():
        unit, k = display(name, sc["unit"])
        iso = sc["iso18571"]
        cor = sc.get("corridor") or {}
        rows.append([name + (" *" if sc["key"] else ""), unit, fmt(sc["rmse"] * k), fmt(sc["nrmse"], 3),
                     fmt(sc["peak_measured"] * k), fmt(sc["peak_simulated"] * k), fmt(sc["peak_time_error_s"], 3),
                     fmt(sc["pearson_r"], 4), fmt(iso["corridor"], 3), fmt(iso["phase"], 3),
                     fmt(iso["magnitude"], 3), fmt(iso["slope"], 3), fmt(iso["overall"], 3), floor_cell(sc),
                     iso["grade"], ("wider than the variation, see below" if cor.get("meaningless") else "ok")])
    return rows


SUMMARY_COLUMNS = ("channel", "unit", "RMSE mean", "RMSE std", "R mean", "R std", "R min", "R floor mean",
                   "r mean", "peak t err mean (s)")


def summary_rows(doc: dict, summary: dict, labels: Sequence[str]) -> list[list[str]]:
    runs = [r for r in doc["runs"] if r["label"] in set(labels)]
    rows = []
    for name, figs in summary.items():
        unit, k = display(name, runs[0]["scores"][name]["unit"])
        r, rm = figs["iso_overall"], figs["rmse"]
        floor = [x["scores"][name]["noise_floor"]["r_mean"] for x in runs if "noise_floor" in x["scores"][name]]
        rows.append([name, unit, fmt(rm["mean"] * k), fmt(rm["std"] * k), fmt(r["mean"], 3), fmt(r["std"], 3),
                     fmt(r["min"], 3), fmt(float(np.mean(floor)), 3) if floor else "-",
                     fmt(figs["pearson_r"]["mean"], 4), fmt(figs["peak_time_error_s"]["mean"], 3)])
    return rows


def run_facts(run: dict, out_dir: Path | None = None) -> list[tuple[str, str]]:
    fr = run["frames"]["total"]
    drops = ", ".join(f"{k} {fr[k]}" for k in ("wrong_length", "bad_crc", "out_of_range", "counter_repeated",
                                                "counter_jump", "not_valid") if fr[k]) or "none"
    skipped = ", ".join(f"{k} {v}" for k, v in run["frames"]["log_skipped"].items() if v) or "none"
    return [
        ("this run's verdict", verdict_sentence(run)),
        ("log", relative(run["log"], out_dir)), ("status", run["status"]),
        ("model car", (f"{run['car']} from {run['car_file']['source']}, parameters SHA-256 "
                       f"{run['car_file']['sha256'][:16]}" if run.get("car_file") else run["car"])),
        ("driven car", run["driven_car"] or "not recorded (a real car)"),
        ("DBC", run["dbc"] if run["dbc"] == "packaged car.dbc" else relative(run["dbc"], out_dir)),
        ("model", f"{run['model']} ({'car parameters' if run['reference'] == 'car' else 'full-size reference, Froude-scaled'})"),
        ("maneuver", str(run["maneuver"])),
        ("window", window_sentence(run)),
        ("entry speed", f"{run['entry_speed_mps'] * 3.6:.2f} km/h"),
        ("roll estimate", f"{run['roll_method']}, gyro bias {run['roll_bias_radps'] * DEG:.3f} deg/s"),
        ("alignment", alignment_sentence(run["alignment"])),
        ("frames", f"{fr['received_from_car']} received from the car, {fr['accepted_from_car']} of them accepted; "
                   f"{fr['sent_by_rig']} sent by the rig (logged); dropped: {drops}; "
                   f"unknown IDs {fr['unknown_id']}; log lines skipped: {skipped}"),
        ("gaps", gaps_sentence(run["frames"]["per_message"], (run.get("window") or {}).get("t0_epoch_s", 0.0))),
        ("model structure", structure_sentence(run)),
    ]


# ---- the summary across runs ---------------------------------------------------------------------------

PEAK_CHANNELS = ("roll_rad", "ltr_est")


def mean_spread(values: Sequence[float | None], digits: int = 3) -> str:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "-"
    if len(v) == 1:
        return f"{v[0]:.{digits}f}"
    return f"{np.mean(v):.{digits}f} ± {np.std(v, ddof=1):.{digits}f}"


def run_verdict(run: dict) -> str:
    if run["passed"]:
        return "PASS"
    failing = [name for name in run["scores"] if any(f.startswith(name) for f in run["failures"])]
    return "FAIL" + (f" ({', '.join(failing)})" if failing else "")


def overview(doc: dict) -> tuple[list[str], list[list[str]]]:
    """The first table of a report: per test (maneuver, speed, controller), its runs with their verdicts,
    the measured peaks of roll and LTR with the simulation's error, and each key channel's R with its noise
    floor (mean ± spread over the runs when there are several; "corridor > variation" where the corridor
    says nothing)."""
    runs = {r["label"]: r for r in doc["runs"]}
    key = doc["key_channels"]
    first = doc["runs"][0]["scores"]
    columns = ["test", "runs: verdict"]
    for ch in PEAK_CHANNELS:
        unit = display(ch, first[ch]["unit"])[0] if ch in first else ""
        columns += [f"{TITLES[ch]} peak ({unit})", f"peak error sim - meas ({unit})"]
    columns += [f"R {TITLES.get(ch, ch)} (floor)" for ch in key]
    rows = []
    for g in doc["repeat_groups"]:
        members = [runs[label] for label in g["runs"]]
        t = g["test"]
        test = (f"{t['maneuver'] or 'unknown maneuver'} at {t['speed_mps'] * 3.6:.1f} km/h, "
                f"controller {t['controller'] or 'unknown'}")
        row = [test, "; ".join(f"{r['label']}: {run_verdict(r)}" for r in members)]
        for ch in PEAK_CHANNELS:
            if ch not in members[0]["scores"]:
                row += ["-", "-"]
                continue
            _, k = display(ch, members[0]["scores"][ch]["unit"])
            row.append(mean_spread([r["scores"][ch]["peak_measured"] * k for r in members]))
            row.append(mean_spread([(r["scores"][ch]["peak_simulated"] - r["scores"][ch]["peak_measured"]) * k
                                    for r in members]))
        for ch in key:
            cell = mean_spread([r["scores"][ch]["iso18571"]["overall"] for r in members])
            floors = [r["scores"][ch].get("noise_floor", {}).get("r_mean") for r in members]
            if any(f is not None for f in floors):
                cell += f" ({mean_spread(floors)})"
            if any((r["scores"][ch].get("corridor") or {}).get("meaningless") for r in members):
                cell += " corridor > variation"
            row.append(cell)
        rows.append(row)
    return columns, rows


def verdict_line(doc: dict) -> str:
    n_fail = sum(not r["passed"] for r in doc["runs"])
    return (f"{'PASS' if doc['passed'] else 'FAIL'}: {len(doc['runs']) - n_fail} of {len(doc['runs'])} "
            f"run{'s' if len(doc['runs']) > 1 else ''} pass")


def rule_sentence(doc: dict) -> str:
    rules = doc["pass_rules"]
    return (f"every key channel * at ISO/TS 18571 grade {rules['min_grade']} or better"
            + (f", NRMSE <= {rules['max_nrmse']}" if rules['max_nrmse'] is not None else "")
            + (f", r >= {rules['min_pearson_r']}" if rules['min_pearson_r'] is not None else "")
            + f", no gap longer than {rules['max_gap_s'] * 1e3:g} ms in a key channel's frames")


def summary_lines(doc: dict) -> list[str]:
    """What `rig report` prints: the overall verdict first, then per run its verdict, the window and how it
    was found, the scores with their noise floors and caveats, the failures and the model-structure verdict."""
    lines = [f"overall: {verdict_line(doc)}"]
    for run in doc["runs"]:
        lines.append(f"{run['label']}: {'PASS' if run['passed'] else 'FAIL'} "
                     f"(offset {run['alignment']['offset_s'] * 1e3:.2f} ms)")
        lines.append(f"  window: {window_sentence(run)}")
        for name, sc in run["scores"].items():
            iso = sc["iso18571"]
            floor = sc.get("noise_floor")
            lines.append(f"  {'*' if sc['key'] else ' '} {name:<22} R = {iso['overall']:.3f} {iso['grade']:<9} "
                         + (f"(floor {floor['r_mean']:.3f}) " if floor else "")
                         + f"r = {sc['pearson_r']:.4f}  NRMSE = "
                         f"{sc['nrmse'] if sc['nrmse'] is None else round(sc['nrmse'], 4)}"
                         + ("  [corridor wider than the variation]" if (sc.get("corridor") or {}).get("meaningless")
                            else ""))
        lines += [f"    {failure}" for failure in run["failures"]]
        lines.append(f"  model structure {structure_sentence(run)}")
    return lines


# ---- the whole view --------------------------------------------------------------------------------------

def _refs(figures: Sequence[Figure], section: str, out_dir: Path) -> tuple[FigureRef, ...]:
    return tuple(FigureRef(f.stem, f.png, relative(f.png, out_dir), relative(f.svg, out_dir), relative(f.pdf, out_dir))
                 for f in figures if f.section == section)


def _series_note(files: Sequence[SeriesFile], run: int, out_dir: Path) -> str | None:
    mine = [f for f in files if f.run == run]
    if not mine:
        return None
    return ("Aligned series as scored (time_s since t = 0, measured_<channel> and simulated_<channel> in SI units): "
            + "; ".join(f"{relative(f.csv, out_dir)} and {relative(f.parquet, out_dir)} ({f.rows} rows at "
                        f"{f.rate_hz:.0f} Hz: {', '.join(f.channels)})" for f in mine) + ".")


def build_view(doc: dict, figures: Sequence[Figure], series: Sequence[SeriesFile], out_dir: Path) -> ReportView:
    """The report's sections from the scores document, its figures and series files (see the module docstring)."""
    n = len(doc["runs"])
    notes = ["Peaks are the measured ones; the error is the simulation's peak in the same lobe minus it. "
             "R (floor): the run's ISO/TS 18571 R and, in parentheses, its noise floor. "
             "Times are seconds since each run's t = 0 (its maneuver's start)."]
    if "not_averaged" in doc:
        notes.append(f"Not averaged: {doc['not_averaged']}.")
    notes.append(f"Software: {describe(doc['provenance'])} (scores.json lists them).")
    if "similitude" in doc:
        s = doc["similitude"]
        notes.append(f"Model: {s['reference']} Froude-scaled by lambda_L = {s['length_ratio']:g}, lambda_m = "
                     f"{s['mass_ratio']:.4g}; Pi groups that differ from the car by more than 5 %: "
                     f"{', '.join(s['mismatched_pi_groups']) or 'none'}.")
    sections = []
    if "summary" in doc:
        sections.append(Section("Repeated runs", tables=(Table(SUMMARY_COLUMNS, _rows(summary_rows(
            doc, doc["summary"], [r["label"] for r in doc["runs"]]))),), figures=_refs(figures, "corridor", out_dir)))
    if "not_averaged" in doc:
        for k, g in enumerate(x for x in doc["repeat_groups"] if "summary" in x):
            sections.append(Section(f"Repeated runs: {', '.join(g['runs'])}",
                                    tables=(Table(SUMMARY_COLUMNS, _rows(summary_rows(doc, g["summary"], g["runs"]))),),
                                    figures=_refs(figures, f"corridor{k + 1}", out_dir)))
    draws = next((sc["noise_floor"]["draws"] for r in doc["runs"] for sc in r["scores"].values()
                  if sc.get("noise_floor")), 0)
    for i, run in enumerate(doc["runs"]):
        run_notes = [scoring_sentence(run), FLOOR_NOTE.format(draws=draws)] + caveats(run)
        series_note = _series_note(series, i + 1, out_dir)
        if series_note:
            run_notes.append(series_note)
        sections.append(Section(f"Run {i + 1}: {run['label']}", tuple(run_facts(run, out_dir)),
                                (Table(SCORE_COLUMNS, _rows(score_rows(run))),), tuple(run_notes),
                                _refs(figures, f"run{i + 1}", out_dir)))
    columns, rows = overview(doc)
    return ReportView(f"Sim-vs-measured validation ({n} run{'s' if n > 1 else ''})", bool(doc["passed"]),
                      verdict_line(doc), rule_sentence(doc), doc["generated_utc"], Table(tuple(columns), _rows(rows)),
                      tuple(notes), tuple(sections))


def _rows(rows: Sequence[Sequence[str]]) -> tuple[tuple[str, ...], ...]:
    return tuple(tuple(str(c) for c in r) for r in rows)
