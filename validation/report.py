"""Validation reports: a logged run (or several repeats) in; HTML, Markdown, scores.json and an .rrd out.

    paths = make_report(["runs/2024..._fishhook_pid"], "report/")
    paths["html"], paths["markdown"], paths["scores"], paths["rrd"], paths["plots"]

Layout of out_dir: report.html (self-contained, plots inlined as PNG), report.md (the same
tables, plots from plots/), plots/*.png, scores.json (SI units), report.rrd (measured under
/measured/<channel>, simulated under /simulated/<channel>, with /<run label> appended when there
are several runs; one timeline "time" in seconds since t = 0; a blueprint with one time-series
view per channel). Angles and rates are shown in degrees at this edge only.
"""
from __future__ import annotations

import base64
import dataclasses
import datetime as dt
import html
import math
import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

import sim  # noqa: E402
from rollover.outdir import make_output_dir  # noqa: E402
from runformat import jsonio  # noqa: E402
from runformat.provenance import describe, provenance  # noqa: E402

from .analysis import RunAnalysis, analyse  # noqa: E402
from .config import ValidationConfig, load_config  # noqa: E402
from .iso18571 import band_half_width  # noqa: E402
from .rundir import load_source  # noqa: E402
from .scores import summarise  # noqa: E402
from .structure import ModelStructure, report_structure  # noqa: E402

SCHEMA = "rig-validation/1"
DEG = 180.0 / math.pi
DISPLAY = {"roll_rad": ("deg", DEG), "roll_rate_radps": ("deg/s", DEG), "yaw_rate_radps": ("deg/s", DEG)}
TITLES = {"roll_rad": "roll angle", "roll_rate_radps": "roll rate", "ay_mps2": "lateral acceleration",
          "yaw_rate_radps": "yaw rate", "ltr_est": "LTR estimate",
          **{f"wheel_speed_{w}_radps": f"wheel speed {w}" for w in sim.WHEELS}}


def display(channel: str, unit: str) -> tuple[str, float]:
    """(unit shown, factor from SI) of a channel; a ratio's unit "1" is shown as "-"."""
    unit, k = DISPLAY.get(channel, (unit, 1.0))
    return ("-" if unit == "1" else unit), k


def axis_label(channel: str, unit: str) -> str:
    """'roll angle [deg]', 'LTR estimate [-]': the channel's name and its display unit."""
    return f"{TITLES.get(channel, channel)} [{display(channel, unit)[0]}]"


TIME_LABEL = "time since the maneuver's start, t = 0 [s]"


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
    doc = scores_document(analyses, config, reference)
    plots = write_plots(analyses, config, out / "plots")
    paths = {"scores": out / "scores.json", "html": out / "report.html", "markdown": out / "report.md",
             "rrd": out / "report.rrd", "plots": plots}
    paths["scores"].write_text(jsonio.dumps(doc))
    paths["markdown"].write_text(markdown(doc, plots, out))
    paths["html"].write_text(html_report(doc, plots, out))
    write_rrd(analyses, config, paths["rrd"])
    return paths


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def scoring_notes(a: RunAnalysis, config: ValidationConfig) -> dict:
    """Per channel: the grid, resampling, filter and DTW band the scores were computed with."""
    notes = {}
    for name, sc in a.scores.items():
        native = a.measured[name].rate_hz
        n_shift = sc.n_samples - abs(sc.iso.shift_samples)
        notes[name] = {
            "native_rate_hz": native, "scored_rate_hz": sc.rate_hz, "n_samples": sc.n_samples,
            "resampling": ("none: the frame's DBC rate, frames interpolated linearly onto a uniform grid"
                           if config.scoring.resample_hz <= 0 else
                           f"linear onto a uniform {config.scoring.resample_hz:g} Hz grid"),
            "lowpass_hz": a.filtered_hz[name],
            "dtw_band_samples": sc.iso.band_samples, "dtw_band_s": sc.iso.band_samples / sc.rate_hz,
            "dtw_band_fraction": sc.iso.band_samples / max(n_shift, 1),
            "dtw_band_rule": (f"Sakoe-Chiba half-width {config.iso18571.band_fraction:g} x N, at most "
                              f"{config.iso18571.max_band_samples} samples "
                              f"(= {band_half_width(n_shift, config.iso18571)} here)"),
        }
    return notes


def run_document(a: RunAnalysis, config: ValidationConfig) -> dict:
    """The scores.json entry of one run."""
    m = a.measured
    scores = {}
    for name, sc in a.scores.items():
        d = sc.as_dict()
        d["nrmse"] = _finite(d["nrmse"])
        d["iso18571"]["e_magnitude"] = _finite(d["iso18571"]["e_magnitude"])
        d["iso18571"]["e_slope"] = _finite(d["iso18571"]["e_slope"])
        d["key"] = name in config.channels.key
        scores[name] = d
    return {
        "label": a.source.label, "log": str(a.source.log_path), "status": a.source.status,
        "car": a.source.car.name, "model": a.simulated.params.name, "reference": a.simulated.reference,
        "car_file": dataclasses.asdict(a.source.car_file) if a.source.car_file else None,
        "driven_car": a.source.record.driven_car.name if a.source.record and a.source.record.driven_car else None,
        "dbc": str(a.source.dbc_path) if a.source.dbc_path else "packaged car.dbc",
        "maneuver": a.source.maneuver.name if a.source.maneuver else None,
        "window_s": [m.t_start_s, m.t_end_s], "steer_onset_s": m.steer_onset_s,
        "window": window_document(a),
        "entry_speed_mps": m.inputs.speed0_mps, "roll_method": m.roll_method, "roll_bias_radps": m.roll_bias_radps,
        "alignment": dataclasses.asdict(a.alignment), "frames": frame_counts(a),
        "scores": scores, "scoring": scoring_notes(a, config), "passed": a.passed, "failures": a.failures,
        "warnings": run_warnings(a),
        "model_structure": report_structure(a, config).as_dict(),
        "timings_s": a.timings_s,
    }


def window_document(a: RunAnalysis) -> dict:
    """Where t = 0 is and how the scored window was found, in log time too (seconds from the first frame)."""
    w, m = a.window, a.measured
    log0 = w.log_start_s if w is not None else float(a.decoded.log.t_range_s[0])
    t0 = w.t0_epoch_s if w is not None else log0
    return {"source": w.source if w is not None else "unknown",
            "t0_epoch_s": t0, "t0_from_log_start_s": t0 - log0,
            "scored_s": [m.t_start_s, m.t_end_s],
            "scored_from_log_start_s": [m.t_start_s + t0 - log0, m.t_end_s + t0 - log0],
            "log_duration_s": float(a.decoded.log.t_range_s[1]) - log0}


def frame_counts(a: RunAnalysis) -> dict:
    """decode's drop summary, with the frames split by sender: received from the car, sent by the rig.

    The sender of a frame the DBC knows is its transmitter node (BO_ ... CAR / RIG): a log recorded by a
    third node (python-can's Logger, candump) marks every frame received, and some formats carry no
    direction at all. Only frames of IDs the DBC does not know count by the log's direction flag."""
    out = a.decoded.drop_summary()
    senders = {m.frame_id: tuple(m.senders) for m in a.source.dbc.messages}
    from_car = rig_sent = 0
    for fid, frames in a.decoded.log.frames.items():
        who = senders.get(fid, ())
        if "CAR" in who:
            from_car += len(frames)
        elif "RIG" in who:
            rig_sent += len(frames)
        else:
            from_car += int(frames.is_rx.sum())
            rig_sent += int((~frames.is_rx).sum())
    by_name = {m.name: tuple(m.senders) for m in a.source.dbc.messages}
    out["total"]["received_from_car"] = from_car
    out["total"]["sent_by_rig"] = rig_sent
    out["total"]["accepted_from_car"] = int(sum(int(m.t_s.size) for name, m in a.decoded.messages.items()
                                                if "CAR" in by_name.get(name, ())))
    out["attribution"] = ("senders: the DBC's transmitter node of each frame ID (the log's direction flag for IDs "
                          "it does not know)")
    return out


def run_warnings(a: RunAnalysis) -> list[str]:
    """What the verdict must say besides the scores: a cut log, a run that did not complete."""
    out = []
    skipped = a.decoded.log.skipped
    if skipped.get("truncated_lines"):
        out.append(f"the log ends in a cut line ({skipped['truncated_lines']} skipped): the run did not close "
                   f"cleanly, and what came after it is missing")
    if a.source.status not in ("complete", "unknown"):
        out.append(f"run status {a.source.status!r}")
    return out


def repeat_key(a: RunAnalysis) -> dict:
    """What makes two runs repeats of one test: the model and driven car, maneuver, entry speed, controller."""
    rec = a.source.record
    man = a.source.maneuver
    return {"model_car": a.source.car_file.sha256 if a.source.car_file else a.source.car.name,
            "model_car_name": a.source.car.name,
            "driven_car": rec.driven_car.sha256 if rec is not None and rec.driven_car is not None else None,
            "maneuver": f"{man.name} {'left' if man.direction > 0 else 'right'}" if man is not None else None,
            "speed_mps": man.speed_mps if man is not None else a.measured.inputs.speed0_mps,
            "controller": rec.controller if rec is not None else None}


def _same_test(a: dict, b: dict) -> bool:
    known = a["maneuver"] is not None and a["controller"] is not None
    return (known and all(a[k] == b[k] for k in ("model_car", "driven_car", "maneuver", "controller"))
            and abs(a["speed_mps"] - b["speed_mps"]) <= 0.02 * max(abs(a["speed_mps"]), 1e-9))


def repeat_groups(analyses: Sequence[RunAnalysis]) -> list[list[int]]:
    """Indices of the runs grouped into repeats (same car, maneuver, speed within 2 %, controller);
    a run whose maneuver or controller is unknown (a bare log) is a group of its own."""
    groups: list[list[int]] = []
    keys = [repeat_key(a) for a in analyses]
    for i, k in enumerate(keys):
        for g in groups:
            if _same_test(keys[g[0]], k):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def not_averaged_sentence(analyses: Sequence[RunAnalysis], groups: list[list[int]]) -> str:
    """Why the runs are reported side by side rather than averaged."""
    keys = [repeat_key(analyses[g[0]]) for g in groups]
    differ = [k for k, label in (("model_car", "model car"), ("driven_car", "driven car"), ("maneuver", "maneuver"),
                                 ("speed_mps", "entry speed"), ("controller", "controller"))
              if len({str(x[k]) if k != "speed_mps" else round(x[k], 2) for x in keys}) > 1]
    tests = "; ".join(f"{', '.join(analyses[i].source.label for i in g)}: {keys[n]['maneuver'] or 'unknown maneuver'}"
                      f" at {keys[n]['speed_mps']:.2f} m/s, controller {keys[n]['controller'] or 'unknown'}"
                      for n, g in enumerate(groups))
    return (f"{len(groups)} different tests (they differ in {', '.join(differ) or 'what the logs do not say'}), "
            f"reported side by side, not averaged: {tests}")


def scores_document(analyses: Sequence[RunAnalysis], config: ValidationConfig, reference: str) -> dict:
    """The whole scores.json."""
    runs = [run_document(a, config) for a in analyses]
    doc = {
        "schema": SCHEMA, "generated_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "reference": reference, "key_channels": list(config.channels.key),
        "pass_rules": dataclasses.asdict(config.pass_rules), "config": dataclasses.asdict(config),
        "runs": runs, "passed": all(r["passed"] for r in runs),
        "provenance": provenance().as_dict(),
    }
    groups = repeat_groups(analyses)
    doc["repeat_groups"] = [{"runs": [analyses[i].source.label for i in g], "test": repeat_key(analyses[g[0]]),
                             **({"summary": summarise([analyses[i].scores for i in g])} if len(g) > 1 else {})}
                            for g in groups]
    if len(groups) == 1 and len(analyses) > 1:
        doc["summary"] = doc["repeat_groups"][0]["summary"]
    if len(groups) > 1:
        doc["not_averaged"] = not_averaged_sentence(analyses, groups)
    if reference == "full-scale":
        car = analyses[0].source.car
        doc["similitude"] = {"reference": car.scale.reference, "length_ratio": car.scale.length_ratio,
                             "mass_ratio": car.scale.mass_ratio,
                             "mismatched_pi_groups": sim.mismatched_groups(car, analyses[0].simulated.params)}
    return doc


# ---- plots ---------------------------------------------------------------------------------------

def _plot_channel(a: RunAnalysis, name: str, config: ValidationConfig, path: Path) -> Path:
    grid, m, s = a.series[name]
    unit, k = display(name, a.measured[name].unit)
    norm = float(np.max(np.abs(m)))
    inner, outer = config.iso18571.a0 * norm, config.iso18571.b0 * norm
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(8, 4.6), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    ax.fill_between(grid, (m - outer) * k, (m + outer) * k, color="0.92", label="ISO outer corridor")
    ax.fill_between(grid, (m - inner) * k, (m + inner) * k, color="0.78", label="ISO inner corridor")
    ax.plot(grid, m * k, color="C0", lw=1.0, label="measured")
    ax.plot(grid, s * k, color="C3", lw=1.0, ls="--", label="simulated")
    sc = a.scores[name]
    ax.set_title(f"{TITLES.get(name, name)} - {a.source.label}: R = {sc.iso.overall:.3f} ({sc.iso.grade})", fontsize=10)
    ax.set_ylabel(axis_label(name, a.measured[name].unit))
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    ax_err.plot(grid, (s - m) * k, color="C2", lw=0.8)
    ax_err.axhline(0, color="0.5", lw=0.6)
    ax_err.set_ylabel(f"sim - meas [{unit}]", fontsize=8)
    ax_err.set_xlabel(TIME_LABEL)
    ax_err.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _plot_corridor(analyses: Sequence[RunAnalysis], name: str, path: Path) -> Path:
    """Repeated runs: every measured run, their mean +/- 2 sigma, and the simulations' mean."""
    grid = analyses[0].series[name][0]
    meas = np.stack([np.interp(grid, a.series[name][0], a.series[name][1]) for a in analyses])
    simu = np.stack([np.interp(grid, a.series[name][0], a.series[name][2]) for a in analyses])
    unit, k = display(name, analyses[0].measured[name].unit)
    mean, std = meas.mean(0), meas.std(0, ddof=1)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.fill_between(grid, (mean - 2 * std) * k, (mean + 2 * std) * k, color="C0", alpha=0.2,
                    label="measured mean +/- 2 sigma")
    for i, row in enumerate(meas):
        ax.plot(grid, row * k, color="C0", lw=0.5, alpha=0.6, label="measured runs" if i == 0 else None)
    ax.plot(grid, mean * k, color="C0", lw=1.2, label="measured mean")
    ax.plot(grid, simu.mean(0) * k, color="C3", lw=1.2, ls="--", label="simulated mean")
    ax.set_title(f"{TITLES.get(name, name)}: {len(analyses)} runs", fontsize=10)
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(axis_label(name, analyses[0].measured[name].unit))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_plots(analyses: Sequence[RunAnalysis], config: ValidationConfig, plot_dir: Path) -> list[Path]:
    """All plots: per run and channel, and corridors over repeated runs."""
    paths = []
    for i, a in enumerate(analyses):
        for name in config.channels.report:
            paths.append(_plot_channel(a, name, config, plot_dir / f"run{i + 1}_{name}.png"))
    groups = [g for g in repeat_groups(analyses) if len(g) > 1]
    for n, g in enumerate(groups):
        prefix = "corridor_" if len(groups) == 1 and len(g) == len(analyses) else f"corridor{n + 1}_"
        for name in config.channels.report:
            paths.append(_plot_corridor([analyses[i] for i in g], name, plot_dir / f"{prefix}{name}.png"))
    return paths


# ---- text ----------------------------------------------------------------------------------------

def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(x)
    return f"{x:.{digits}g}"


SCORE_COLUMNS = ("channel", "unit", "RMSE", "NRMSE", "peak meas", "peak sim", "peak t err [s]", "r",
                 "Z", "E_P", "E_M", "E_S", "R", "grade")


def score_rows(run: dict) -> list[list[str]]:
    """Rows of one run's score table, in display units."""
    rows = []
    for name, sc in run["scores"].items():
        unit, k = display(name, sc["unit"])
        iso = sc["iso18571"]
        rows.append([name + (" *" if sc["key"] else ""), unit, _fmt(sc["rmse"] * k), _fmt(sc["nrmse"], 3),
                     _fmt(sc["peak_measured"] * k), _fmt(sc["peak_simulated"] * k), _fmt(sc["peak_time_error_s"], 3),
                     _fmt(sc["pearson_r"], 4), _fmt(iso["corridor"], 3), _fmt(iso["phase"], 3),
                     _fmt(iso["magnitude"], 3), _fmt(iso["slope"], 3), _fmt(iso["overall"], 3), iso["grade"]])
    return rows


def summary_rows(doc: dict, summary: dict | None = None) -> list[list[str]]:
    rows = []
    for name, figs in (summary if summary is not None else doc["summary"]).items():
        unit, k = display(name, doc["runs"][0]["scores"][name]["unit"])
        r, rm = figs["iso_overall"], figs["rmse"]
        rows.append([name, unit, _fmt(rm["mean"] * k), _fmt(rm["std"] * k), _fmt(r["mean"], 3), _fmt(r["std"], 3),
                     _fmt(r["min"], 3), _fmt(figs["pearson_r"]["mean"], 4), _fmt(figs["peak_time_error_s"]["mean"], 3)])
    return rows


SUMMARY_COLUMNS = ("channel", "unit", "RMSE mean", "RMSE std", "R mean", "R std", "R min", "r mean", "peak t err mean [s]")


def _relative(path: str, out_dir: Path | None) -> str:
    """A path as seen from the report's directory (as given when there is none)."""
    if out_dir is None:
        return path
    try:
        return os.path.relpath(Path(path).resolve(), Path(out_dir).resolve())
    except ValueError:  # another drive
        return path


def _run_facts(run: dict, out_dir: Path | None = None) -> list[tuple[str, str]]:
    fr = run["frames"]["total"]
    drops = ", ".join(f"{k} {fr[k]}" for k in ("wrong_length", "bad_crc", "out_of_range", "counter_repeated",
                                                "counter_jump", "not_valid") if fr[k]) or "none"
    skipped = ", ".join(f"{k} {v}" for k, v in run["frames"]["log_skipped"].items() if v) or "none"
    return [
        ("log", _relative(run["log"], out_dir)), ("status", run["status"]),
        ("model car", (f"{run['car']} from {run['car_file']['source']}, parameters SHA-256 "
                       f"{run['car_file']['sha256'][:16]}" if run.get("car_file") else run["car"])),
        ("driven car", run["driven_car"] or "not recorded (a real car)"),
        ("DBC", run["dbc"] if run["dbc"] == "packaged car.dbc" else _relative(run["dbc"], out_dir)),
        ("model", f"{run['model']} ({'car parameters' if run['reference'] == 'car' else 'full-size reference, Froude-scaled'})"),
        ("maneuver", str(run["maneuver"])),
        ("window", window_sentence(run)),
        ("entry speed", f"{run['entry_speed_mps'] * 3.6:.2f} km/h"),
        ("roll estimate", f"{run['roll_method']}, gyro bias {run['roll_bias_radps'] * DEG:.3f} deg/s"),
        ("alignment", alignment_sentence(run["alignment"])),
        ("frames", f"{fr['received_from_car']} received from the car, {fr['accepted_from_car']} of them accepted; "
                   f"{fr['sent_by_rig']} sent by the rig (logged); dropped: {drops}; "
                   f"unknown IDs {fr['unknown_id']}; log lines skipped: {skipped}"),
        ("gaps", _gaps_sentence(run["frames"]["per_message"], (run.get("window") or {}).get("t0_epoch_s", 0.0))),
        ("this run's verdict", verdict_sentence(run)),
        ("model structure", structure_sentence(run)),
    ]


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


def summary_lines(doc: dict) -> list[str]:
    """What `rig report` prints: per run the verdict, the window and how it was found, the scores, the
    failures and the model-structure verdict."""
    lines = []
    for run in doc["runs"]:
        lines.append(f"{run['label']}: {'PASS' if run['passed'] else 'FAIL'} "
                     f"(offset {run['alignment']['offset_s'] * 1e3:.2f} ms)")
        lines.append(f"  window: {window_sentence(run)}")
        for name, sc in run["scores"].items():
            iso = sc["iso18571"]
            lines.append(f"  {'*' if sc['key'] else ' '} {name:<22} R = {iso['overall']:.3f} {iso['grade']:<9} "
                         f"r = {sc['pearson_r']:.4f}  NRMSE = "
                         f"{sc['nrmse'] if sc['nrmse'] is None else round(sc['nrmse'], 4)}")
        lines += [f"    {failure}" for failure in run["failures"]]
        lines.append(f"  model structure {structure_sentence(run)}")
    return lines


def _gaps_sentence(per_message: dict, t0_epoch_s: float = 0.0) -> str:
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


def _scoring_sentence(run: dict) -> str:
    parts = []
    for name, n in run["scoring"].items():
        filt = f", low-pass {n['lowpass_hz']:g} Hz" if n["lowpass_hz"] else ""
        parts.append(f"{name}: {n['n_samples']} samples at {n['scored_rate_hz']:.0f} Hz{filt}, "
                     f"DTW band +/-{n['dtw_band_samples']} samples ({n['dtw_band_s'] * 1e3:.0f} ms)")
    first = next(iter(run["scoring"].values()))
    return (f"Resampling: {first['resampling']}. Band: {first['dtw_band_rule'].split(' (')[0]}. "
            + "; ".join(parts) + ".")


PEAK_CHANNELS = ("roll_rad", "ltr_est")


def _mean_spread(values: Sequence[float], digits: int = 3) -> str:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "-"
    if len(v) == 1:
        return f"{v[0]:.{digits}f}"
    return f"{np.mean(v):.{digits}f} ± {np.std(v, ddof=1):.{digits}f}"


def _run_verdict(run: dict) -> str:
    if run["passed"]:
        return "PASS"
    failing = [name for name in run["scores"] if any(f.startswith(name) for f in run["failures"])]
    return "FAIL" + (f" ({', '.join(failing)})" if failing else "")


def overview(doc: dict) -> tuple[list[str], list[list[str]]]:
    """The first table of a report: per test (maneuver, speed, controller), its runs with their verdicts,
    the measured peaks of roll and LTR with the simulation's error, and each key channel's R (mean ± spread
    over the runs when there are several)."""
    runs = {r["label"]: r for r in doc["runs"]}
    key = doc["key_channels"]
    columns = ["test", "runs: verdict"]
    for ch in PEAK_CHANNELS:
        unit, _ = display(ch, doc["runs"][0]["scores"][ch]["unit"]) if ch in doc["runs"][0]["scores"] else ("", 1)
        columns += [f"{TITLES[ch]} peak [{unit}]", f"peak error sim - meas [{unit}]"]
    columns += [f"R {TITLES.get(ch, ch)}" for ch in key]
    rows = []
    for g in doc["repeat_groups"]:
        members = [runs[label] for label in g["runs"]]
        t = g["test"]
        test = (f"{t['maneuver'] or 'unknown maneuver'} at {t['speed_mps'] * 3.6:.1f} km/h, "
                f"controller {t['controller'] or 'unknown'}")
        row = [test, "; ".join(f"{r['label']}: {_run_verdict(r)}" for r in members)]
        for ch in PEAK_CHANNELS:
            if ch not in members[0]["scores"]:
                row += ["-", "-"]
                continue
            _, k = display(ch, members[0]["scores"][ch]["unit"])
            row.append(_mean_spread([r["scores"][ch]["peak_measured"] * k for r in members]))
            row.append(_mean_spread([(r["scores"][ch]["peak_simulated"] - r["scores"][ch]["peak_measured"]) * k
                                     for r in members]))
        row += [_mean_spread([r["scores"][ch]["iso18571"]["overall"] for r in members]) for ch in key]
        rows.append(row)
    return columns, rows


def _verdict_line(doc: dict) -> str:
    n_fail = sum(not r["passed"] for r in doc["runs"])
    return (f"{'PASS' if doc['passed'] else 'FAIL'}: {len(doc['runs']) - n_fail} of {len(doc['runs'])} "
            f"run{'s' if len(doc['runs']) > 1 else ''} pass")


def _md_table(columns, rows) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def markdown(doc: dict, plots: Sequence[Path], out_dir: Path) -> str:
    """The report in Markdown; plots referenced relative to out_dir."""
    lines = [f"# Sim-vs-measured validation ({len(doc['runs'])} run{'s' if len(doc['runs']) > 1 else ''})", "",
             f"Generated {doc['generated_utc']}. Verdict: **{_verdict_line(doc)}** "
             f"(rule: every key channel * at ISO/TS 18571 grade {doc['pass_rules']['min_grade']} or better"
             + (f", NRMSE <= {doc['pass_rules']['max_nrmse']}" if doc['pass_rules']['max_nrmse'] is not None else "")
             + (f", r >= {doc['pass_rules']['min_pearson_r']}" if doc['pass_rules']['min_pearson_r'] is not None else "")
             + ").", "", "## Summary", "", _md_table(*overview(doc)), "",
             "Peaks are the measured ones; the error is the simulation's peak in the same lobe minus it. "
             "Times below are seconds since each run's t = 0 (its maneuver's start).", "",
             f"Software: {describe(doc['provenance'])} (scores.json lists them).", ""]
    if "similitude" in doc:
        s = doc["similitude"]
        lines += [f"Model: {s['reference']} scaled by lambda_L = {s['length_ratio']:g}, lambda_m = {s['mass_ratio']:.4g}; "
                  f"Pi groups that differ from the car by more than 5 %: {', '.join(s['mismatched_pi_groups']) or 'none'}.", ""]
    if "summary" in doc:
        lines += ["## Repeated runs", "", _md_table(SUMMARY_COLUMNS, summary_rows(doc)), ""]
        lines += [f"![{p.stem}]({p.relative_to(out_dir)})" for p in plots if p.stem.startswith("corridor_")] + [""]
    if "not_averaged" in doc:
        lines += [f"**Not averaged:** {doc['not_averaged']}.", ""]
        for n, g in enumerate(x for x in doc["repeat_groups"] if "summary" in x):
            lines += [f"## Repeated runs: {', '.join(g['runs'])}", "", _md_table(SUMMARY_COLUMNS, summary_rows(doc, g["summary"])), ""]
            lines += [f"![{p.stem}]({p.relative_to(out_dir)})" for p in plots if p.stem.startswith(f"corridor{n + 1}_")]
            lines += [""]
    for i, run in enumerate(doc["runs"]):
        lines += [f"## Run {i + 1}: {run['label']}", ""]
        lines += [f"- **{k}**: {v}" for k, v in _run_facts(run, out_dir)] + [""]
        lines += [_md_table(SCORE_COLUMNS, score_rows(run)), "", _scoring_sentence(run), ""]
        lines += [f"![{p.stem}]({p.relative_to(out_dir)})" for p in plots if p.stem.startswith(f"run{i + 1}_")] + [""]
    return "\n".join(lines)


def _html_table(columns, rows) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}">'


def html_report(doc: dict, plots: Sequence[Path], out_dir: Path | None = None) -> str:
    """The report as one self-contained HTML page (plots inlined; paths relative to out_dir)."""
    verdict = "PASS" if doc["passed"] else "FAIL"
    parts = [f"<h1>Sim-vs-measured validation</h1><p>Generated {doc['generated_utc']}. Verdict: "
             f"<b class='{verdict.lower()}'>{html.escape(_verdict_line(doc))}</b> (every key channel * at ISO/TS "
             f"18571 grade {html.escape(doc['pass_rules']['min_grade'])} or better).</p>"
             "<h2>Summary</h2>" + _html_table(*overview(doc))
             + "<p class='note'>Peaks are the measured ones; the error is the simulation's peak in the same lobe "
               "minus it. Times below are seconds since each run's t = 0 (its maneuver's start).</p>"
             f"<p class='note'>Software: {html.escape(describe(doc['provenance']))}.</p>"]
    if "similitude" in doc:
        s = doc["similitude"]
        parts.append(f"<p>Model: {html.escape(s['reference'])} Froude-scaled (lambda_L = {s['length_ratio']:g}, "
                     f"lambda_m = {s['mass_ratio']:.4g}); mismatched Pi groups: "
                     f"{html.escape(', '.join(s['mismatched_pi_groups']) or 'none')}.</p>")
    if "summary" in doc:
        parts.append("<h2>Repeated runs</h2>" + _html_table(SUMMARY_COLUMNS, summary_rows(doc)))
        parts += [_img(p) for p in plots if p.stem.startswith("corridor_")]
    if "not_averaged" in doc:
        parts.append(f"<p><b>Not averaged:</b> {html.escape(doc['not_averaged'])}.</p>")
        for n, g in enumerate(x for x in doc["repeat_groups"] if "summary" in x):
            parts.append(f"<h2>Repeated runs: {html.escape(', '.join(g['runs']))}</h2>"
                         + _html_table(SUMMARY_COLUMNS, summary_rows(doc, g["summary"])))
            parts += [_img(p) for p in plots if p.stem.startswith(f"corridor{n + 1}_")]
    for i, run in enumerate(doc["runs"]):
        parts.append(f"<h2>Run {i + 1}: {html.escape(run['label'])}</h2><ul>"
                     + "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>" for k, v in _run_facts(run, out_dir))
                     + "</ul>")
        parts.append(_html_table(SCORE_COLUMNS, score_rows(run)))
        parts.append(f"<p class='note'>{html.escape(_scoring_sentence(run))}</p>")
        parts += [_img(p) for p in plots if p.stem.startswith(f"run{i + 1}_")]
    style = ("body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
             "table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}"
             "img{max-width:100%;display:block;margin:8px 0}.pass{color:#080}.fail{color:#b00}.note{font-size:12px}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Validation report</title>"
            f"<style>{style}</style></head><body>{''.join(parts)}</body></html>\n")


# ---- rerun -----------------------------------------------------------------------------------------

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
