"""scores.json, the validation report's document: per run the window, frames, alignment, scores (with each
channel's noise-floor R and corridor check), the verdict and the model-structure evidence; the repeat
groups with their summaries; the provenance. SI units throughout; the renderers (validation.report_view)
read it back into typed sections, so a report can be re-rendered from its scores.json.
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import math
from collections.abc import Sequence

import sim
from runformat.provenance import provenance

from .analysis import RunAnalysis
from .config import ValidationConfig
from .iso18571 import band_half_width
from .noise_floor import noise_floor
from .scores import corridor_check, summarise
from .structure import report_structure

SCHEMA = "rig-validation/1"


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
    floors = noise_floor(a, config)
    scores = {}
    for name, sc in a.scores.items():
        d = sc.as_dict()
        d["nrmse"] = _finite(d["nrmse"])
        d["iso18571"]["e_magnitude"] = _finite(d["iso18571"]["e_magnitude"])
        d["iso18571"]["e_slope"] = _finite(d["iso18571"]["e_slope"])
        d["key"] = name in config.channels.key
        d["noise_floor"] = floors[name].as_dict()
        grid, meas, _ = a.series[name]
        check = corridor_check(grid, meas, config.iso18571)
        d["corridor"] = {**check.as_dict(), "offset_ratio": _finite(check.offset_ratio),
                         "outer_over_range": _finite(check.outer_over_range), "caveat": check.sentence() or None}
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

