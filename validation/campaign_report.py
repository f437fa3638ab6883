"""The campaign report: a study's runs read back from their campaign directory, the controllers' effect
on the car next to the SIL's prediction, and the model's validation scores over the repeats.

    paths = make_campaign_report("runs/campaign/seed-study", "runs/campaign/seed-study/report")
    paths["html"], paths["markdown"], paths["json"], paths["plots"], paths["table"]

Reads manifest.json (runformat.campaign), each done run's run.json and trace.arrow (runformat), and
sil_prediction.json (runformat.sil_prediction, written by `rig campaign` before the runs); imports nothing of
the rig. Repeats are the manifest's entries of one test (maneuver, entry speed, controller); each run's run.json must
agree with its entry (controller, maneuver, speed), else the report refuses to group it.

Per test: the mean over the repeats of the maneuver phase's peak |roll|, peak |LTR|, peak |roll rate|
(the rig's estimates, what the car measured) and the speed lost over the phase, with a 95 % Student-t
interval (mean +- t(0.975, n-1) s / sqrt(n); none for a single run), and the SIL's prediction of the same
figures from the controller's estimates in the simulation of the rig's model car with the same maneuver.
Per controller the effect against `none` (difference of means in %, with a Welch-t interval of the
difference) on the car and in the SIL. Model validation: validation.report over all done runs; the
ISO/TS 18571 R per channel over each test's repeats (mean, t-interval), and whether validation.report's
own repeat grouping agrees with the campaign's.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

from rollover.outdir import make_output_dir  # noqa: E402
from runformat import read_run  # noqa: E402
from runformat.campaign import Manifest, read_manifest  # noqa: E402
from runformat.jsonio import read as read_json, write_atomic  # noqa: E402
from runformat.provenance import provenance  # noqa: E402
from runformat.run import RunFormatError  # noqa: E402
from runformat.sil_prediction import SilPrediction, SilTest, read as read_sil_prediction  # noqa: E402
from runformat.trace import read_trace  # noqa: E402

from .report_html import html_table, img_tag  # noqa: E402
from .report_markdown import md_table  # noqa: E402

SCHEMA = "rig-campaign-report/1"
METRICS = {  # key (a field of runformat.sil_prediction.Peaks) -> (title, display unit, factor from SI)
    "peak_roll_rad": ("peak roll", "deg", 180.0 / math.pi),
    "peak_abs_ltr": ("peak |LTR|", "1", 1.0),
    "peak_roll_rate_radps": ("peak roll rate", "deg/s", 180.0 / math.pi),
    "speed_lost_mps": ("speed lost", "km/h", 3.6),
}
SPEED_TOLERANCE = 0.02  # a run's entry speed within 2 % of its planned test's


def estimate_peaks(roll_rad, ltr, roll_rate_radps, speed_mps) -> dict[str, float]:
    """The campaign's figures of one maneuver phase: peak |roll|, |LTR|, |roll rate|; speed lost (first - last)."""
    roll, ltr, rate, speed = (np.asarray(x, dtype=float) for x in (roll_rad, ltr, roll_rate_radps, speed_mps))
    if roll.size == 0:
        return {k: math.nan for k in METRICS}
    return {"peak_roll_rad": float(np.nanmax(np.abs(roll))), "peak_abs_ltr": float(np.nanmax(np.abs(ltr))),
            "peak_roll_rate_radps": float(np.nanmax(np.abs(rate))), "speed_lost_mps": float(speed[0] - speed[-1])}


def maneuver_columns(run_dir: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """The named trace columns of a run's maneuver phase (empty arrays when it never reached it); the trace
    is the file run.json names, confined to the run directory."""
    record = read_run(run_dir)
    table = read_trace(record.path(run_dir, record.files.trace))
    sel = np.asarray(table.column("phase").to_pylist()) == "maneuver"
    return {n: table.column(n).to_numpy(zero_copy_only=False)[sel] for n in names}


def run_peaks(run_dir: Path) -> dict[str, float]:
    """estimate_peaks over a run's maneuver phase, from its trace (the rig's estimates)."""
    col = maneuver_columns(run_dir, ("roll_est_rad", "ltr_est", "roll_rate_est_radps", "speed_est_mps"))
    return estimate_peaks(col["roll_est_rad"], col["ltr_est"], col["roll_rate_est_radps"], col["speed_est_mps"])


@dataclass(frozen=True)
class Interval:
    """Mean over n values with a two-sided 95 % Student-t interval (None for n < 2)."""

    n: int
    mean: float
    std: float
    ci95: tuple[float, float] | None

    @classmethod
    def of(cls, values: Sequence[float]) -> "Interval":
        v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
        if v.size == 0:
            return cls(0, math.nan, math.nan, None)
        mean = float(np.mean(v))
        if v.size < 2:
            return cls(1, mean, math.nan, None)
        std = float(np.std(v, ddof=1))
        half = float(stats.t.ppf(0.975, v.size - 1)) * std / math.sqrt(v.size)
        return cls(int(v.size), mean, std, (mean - half, mean + half))

    def as_dict(self) -> dict:
        return {"n": self.n, "mean": _f(self.mean), "std": _f(self.std),
                "ci95": None if self.ci95 is None else [self.ci95[0], self.ci95[1]]}


def welch_difference(a: Sequence[float], b: Sequence[float]) -> dict:
    """mean(a) - mean(b) with a 95 % Welch-t interval (None when either has fewer than 2 values)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    diff = float(np.mean(a) - np.mean(b))
    if a.size < 2 or b.size < 2:
        return {"difference": diff, "ci95": None}
    va, vb = np.var(a, ddof=1) / a.size, np.var(b, ddof=1) / b.size
    se = math.sqrt(va + vb)
    if se == 0:
        return {"difference": diff, "ci95": [diff, diff]}
    dof = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    half = float(stats.t.ppf(0.975, dof)) * se
    return {"difference": diff, "ci95": [diff - half, diff + half]}


def _f(x) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


@dataclass(frozen=True)
class CampaignRun:
    """A done run of the campaign, checked against its entry."""

    id: str
    maneuver: str
    speed_kph: float
    controller: str
    repeat: int
    run_dir: Path
    peaks: dict[str, float]


def done_runs(campaign_dir: Path, manifest: Manifest) -> list[CampaignRun]:
    """Every done entry's run, its run.json checked against the entry (a mismatch is a RunFormatError)."""
    runs = []
    planned_speeds = {}
    for e in manifest.entries.values():
        if e.status != "done":
            continue
        run_dir = campaign_dir / e.run_dir
        rec = read_run(run_dir)
        man = rec.maneuver
        if rec.controller != e.controller or man is None or man.name != e.maneuver:
            raise RunFormatError(f"{run_dir}: run.json says {man.name if man else 'no maneuver'} with "
                                 f"{rec.controller}, its campaign entry {e.id} expected {e.maneuver} with {e.controller}")
        ref = planned_speeds.setdefault((e.maneuver, e.speed_kph), man.speed_mps)
        if abs(man.speed_mps - ref) > SPEED_TOLERANCE * ref:
            raise RunFormatError(f"{run_dir}: entry speed {man.speed_mps:.3f} m/s, expected {ref:.3f} m/s "
                                 f"(the other {e.speed_kph:g} km/h runs)")
        runs.append(CampaignRun(e.id, e.maneuver, e.speed_kph, e.controller, e.repeat, run_dir, run_peaks(run_dir)))
    return runs


def sil_prediction(campaign_dir: Path, manifest: Manifest) -> SilPrediction | None:
    """The campaign's SIL prediction (runformat.sil_prediction), or None when the campaign has none yet."""
    if not manifest.sil_prediction or not (campaign_dir / manifest.sil_prediction).exists():
        return None
    return read_sil_prediction(campaign_dir / manifest.sil_prediction)


def validation_scores(runs: list[CampaignRun], out_dir: Path) -> dict:
    """validation.report over the runs; R per channel over each test's repeats; does its grouping agree?"""
    from .report import make_report
    paths = make_report([str(r.run_dir) for r in runs], out_dir)
    doc = read_json(paths["scores"])
    labels = [d["label"] for d in doc["runs"]]
    by_test: dict[tuple, list[int]] = {}
    for i, r in enumerate(runs):
        by_test.setdefault((r.maneuver, r.speed_kph, r.controller), []).append(i)
    theirs = sorted(sorted(g["runs"]) for g in doc["repeat_groups"])
    ours = sorted(sorted(labels[i] for i in idx) for idx in by_test.values())
    tests = []
    for (maneuver, speed, controller), idx in by_test.items():
        channels = {}
        for ch in doc["runs"][idx[0]]["scores"]:
            r_values = [doc["runs"][i]["scores"][ch]["iso18571"]["overall"] for i in idx]
            channels[ch] = {"R": Interval.of(r_values).as_dict(), "key": doc["runs"][idx[0]]["scores"][ch]["key"],
                            "passed_runs": sum(bool(doc["runs"][i]["passed"]) for i in idx)}
        tests.append({"maneuver": maneuver, "speed_kph": speed, "controller": controller,
                      "runs": [labels[i] for i in idx], "channels": channels})
    return {"report": str(paths["html"]), "scores": str(paths["scores"]), "grouping_agrees": theirs == ours,
            "validation_groups": theirs, "tests": tests}


def campaign_document(campaign_dir: Path, manifest: Manifest, runs: list[CampaignRun], validation: dict | None) -> dict:
    """The whole campaign_report.json (SI units)."""
    prediction = sil_prediction(campaign_dir, manifest)

    def sil(maneuver: str, speed_kph: float, controller: str) -> SilTest | None:
        return prediction.test(maneuver, speed_kph, controller) if prediction else None

    groups: dict[tuple, list[CampaignRun]] = {}
    for r in runs:
        groups.setdefault((r.maneuver, r.speed_kph, r.controller), []).append(r)
    plan = manifest.plan
    tests = []
    for maneuver in plan["maneuvers"]:
        for speed in plan["speeds_kph"]:
            base = groups.get((maneuver, float(speed), "none"), [])
            base_sil = sil(maneuver, float(speed), "none")
            for controller in plan["controllers"]:
                g = groups.get((maneuver, float(speed), controller), [])
                pred = sil(maneuver, float(speed), controller)
                row = {"maneuver": maneuver, "speed_kph": float(speed), "controller": controller,
                       "runs": [r.id for r in sorted(g, key=lambda r: r.repeat)],
                       "run_dirs": [str(r.run_dir.relative_to(campaign_dir)) for r in sorted(g, key=lambda r: r.repeat)],
                       "metrics": {}}
                for key in METRICS:
                    values = [r.peaks[key] for r in g]
                    m = {"car": Interval.of(values).as_dict(), "values": values,
                         "sil": _f(getattr(pred.estimate, key)) if pred else None}
                    if controller != "none" and g and base:
                        bvals = [r.peaks[key] for r in base]
                        d = welch_difference(values, bvals)
                        bm = float(np.mean(bvals))
                        m["effect_vs_none"] = {**d, "pct": 100.0 * d["difference"] / bm if bm else None,
                                               "pct_ci95": [100.0 * x / bm for x in d["ci95"]]
                                               if d["ci95"] and bm else None}
                    if controller != "none" and pred and base_sil and getattr(base_sil.estimate, key):
                        m["sil_effect_pct"] = 100.0 * (getattr(pred.estimate, key) / getattr(base_sil.estimate, key)
                                                       - 1.0)
                    row["metrics"][key] = m
                tests.append(row)
    return {"schema": SCHEMA, "campaign": manifest.name, "model_car": plan["car"],
            "driven_car": plan.get("emulate_car"), "emulated": manifest.emulated, "counts": manifest.counts(),
            "order_seed": plan["seed"], "tests": tests, "validation": validation,
            "controllers": plan.get("controller_sources", {}),
            "provenance": provenance().as_dict(),
            "sil_note": "SIL: rig.studies.sil on the rig's model car, the same maneuver and controller settings; figures "
                        "from the controller's estimates, like the car's"}


def _cell(m: dict, key: str) -> str:
    _, unit, k = METRICS[key]
    car = m["car"]
    if car["mean"] is None:
        text = "-"
    else:
        text = f"{car['mean'] * k:.3g}"
        if car["ci95"]:
            text += f" ± {(car['ci95'][1] - car['mean']) * k:.2g}"
    if m.get("effect_vs_none"):
        e = m["effect_vs_none"]
        if e["pct"] is not None:
            text += f" ({e['pct']:+.0f} %" + (f" [{e['pct_ci95'][0]:+.0f}, {e['pct_ci95'][1]:+.0f}]" if e["pct_ci95"]
                                              else "") + ")"
    sil = m["sil"]
    text += " | " + ("-" if sil is None else f"{sil * k:.3g}" + (f" ({m['sil_effect_pct']:+.0f} %)"
                                                                  if "sil_effect_pct" in m else ""))
    return text


def table_columns() -> list[str]:
    cols = ["maneuver", "speed", "controller", "n"]
    for title, unit, _ in METRICS.values():
        cols += [f"{title} [{unit}] car", "SIL"]
    return cols


def table_rows(doc: dict) -> list[list[str]]:
    rows = []
    for t in doc["tests"]:
        row = [t["maneuver"], f"{t['speed_kph']:g} km/h", t["controller"], str(len(t["runs"]))]
        for key in METRICS:
            row += _cell(t["metrics"][key], key).split(" | ")
        rows.append(row)
    return rows


def validation_rows(doc: dict) -> tuple[list[str], list[list[str]]]:
    v = doc["validation"]
    if not v or not v["tests"]:
        return [], []
    channels = list(v["tests"][0]["channels"])
    cols = ["maneuver", "speed", "controller", "n"] + [c + (" *" if v["tests"][0]["channels"][c]["key"] else "")
                                                       for c in channels]
    rows = []
    for t in v["tests"]:
        cells = []
        for c in channels:
            r = t["channels"][c]["R"]
            cells.append("-" if r["mean"] is None else f"{r['mean']:.3f}" + (
                f" ± {r['ci95'][1] - r['mean']:.3f}" if r["ci95"] else ""))
        rows.append([t["maneuver"], f"{t['speed_kph']:g} km/h", t["controller"], str(len(t["runs"])), *cells])
    return cols, rows


def write_plots(doc: dict, plot_dir: Path) -> list[Path]:
    """Per maneuver and speed: each figure's car mean with its 95 % interval and the repeats, the SIL beside."""
    make_output_dir(plot_dir)
    out = []
    cases = list(dict.fromkeys((t["maneuver"], t["speed_kph"]) for t in doc["tests"]))
    for maneuver, speed in cases:
        tests = [t for t in doc["tests"] if t["maneuver"] == maneuver and t["speed_kph"] == speed]
        fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.6))
        x = np.arange(len(tests))
        for ax, (key, (title, unit, k)) in zip(axes, METRICS.items()):
            for i, t in enumerate(tests):
                m = t["metrics"][key]
                vals = np.asarray(m["values"], dtype=float) * k
                ax.scatter(np.full(vals.size, i - 0.12), vals, s=12, color="0.55", zorder=2,
                           label="car, each repeat" if i == 0 else None)
                if m["car"]["mean"] is not None:
                    ci = m["car"]["ci95"]
                    err = None if not ci else [[(m["car"]["mean"] - ci[0]) * k], [(ci[1] - m["car"]["mean"]) * k]]
                    ax.errorbar([i - 0.12], [m["car"]["mean"] * k], yerr=err, fmt="o", color="tab:blue", capsize=4,
                                zorder=3, label="car, mean ± 95 % CI" if i == 0 else None)
                if m["sil"] is not None:
                    ax.scatter([i + 0.12], [m["sil"] * k], marker="D", color="tab:orange", zorder=3,
                               label="SIL prediction" if i == 0 else None)
            ax.set_xticks(x, [t["controller"] for t in tests])
            ax.set_title(f"{title} [{unit}]")
            ax.set_xlim(-0.5, len(tests) - 0.5)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, loc="best")
        fig.suptitle(f"{maneuver} at {speed:g} km/h-equivalent: car ({doc.get('driven_car') or 'real car'}) vs "
                     f"SIL ({doc['model_car']})")
        fig.tight_layout()
        path = plot_dir / f"{maneuver}_{speed:g}kph.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        out.append(path)
    v = doc["validation"]
    if v and v["tests"]:
        channels = list(v["tests"][0]["channels"])
        grid = np.array([[t["channels"][c]["R"]["mean"] if t["channels"][c]["R"]["mean"] is not None else np.nan
                          for c in channels] for t in v["tests"]])
        fig, ax = plt.subplots(figsize=(1.0 + 0.9 * len(channels), 1.2 + 0.32 * len(v["tests"])))
        im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="RdYlGn", aspect="auto")
        for (i, j), value in np.ndenumerate(grid):
            r = v["tests"][i]["channels"][channels[j]]["R"]
            half = f"\n±{r['ci95'][1] - r['mean']:.2f}" if r["ci95"] else ""
            ax.text(j, i, f"{value:.2f}{half}", ha="center", va="center", fontsize=6)
        ax.set_xticks(np.arange(len(channels)), [c + (" *" if v["tests"][0]["channels"][c]["key"] else "")
                                                 for c in channels], rotation=30, ha="right", fontsize=7)
        ax.set_yticks(np.arange(len(v["tests"])), [f"{t['maneuver']} {t['speed_kph']:g} {t['controller']} "
                                                   f"(n={len(t['runs'])})" for t in v["tests"]], fontsize=7)
        ax.set_title("model validation: ISO/TS 18571 R, mean over the repeats ± 95 % half-width", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.03)
        fig.tight_layout()
        path = plot_dir / "validation_R.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        out.append(path)
    return out


def controller_rows(doc: dict) -> tuple[list[str], list[list[str]]]:
    """Each controller of the campaign: its name, spec, where its code is (module or file relative to the working
    directory), the SHA-256 of its source file and its settings (manifest.json's plan.controller_sources)."""
    import json
    rows = [[name, s["spec"], s["kind"], s["origin"], (s["sha256"] or "-")[:16],
             json.dumps(s["settings"], sort_keys=True) if s["settings"] else "-"]
            for name, s in doc["controllers"].items()]
    return ["controller", "spec", "kind", "source", "SHA-256 (16 of 64)", "settings"], rows


INTRO = ("Each cell: the car's mean over the repeats ± the half-width of its 95 % t-interval (none for one run), "
         "and for a controller its effect against `none` in % with the 95 % Welch interval; beside it the SIL's "
         "prediction (and its effect). Figures over the maneuver phase from the rig's estimates.")


def markdown(doc: dict, plots: list[Path], out_dir: Path) -> str:
    c = doc["counts"]
    lines = [f"# Campaign {doc['campaign']}", "",
             f"Car: {'emulated ' + doc['driven_car'] if doc['emulated'] else 'real car'}; rig model and SIL: "
             f"{doc['model_car']}; runs done {c['done']} of {sum(c.values())}; order seed {doc['order_seed']}.", "",
             INTRO, "", md_table(table_columns(), table_rows(doc)), ""]
    if doc.get("controllers"):
        cols, rows = controller_rows(doc)
        lines += ["## Controllers", "", md_table(cols, rows), ""]
    v = doc["validation"]
    if v:
        cols, rows = validation_rows(doc)
        lines += ["## Model validation over the repeats", "",
                  f"ISO/TS 18571 R per channel (* key), mean ± 95 % t half-width over each test's repeats. "
                  f"validation.report's own repeat grouping {'agrees' if v['grouping_agrees'] else 'DISAGREES'} "
                  f"with the campaign's. Full report: {Path(v['report']).relative_to(out_dir)}", "",
                  md_table(cols, rows), ""]
    lines += ["## Plots", ""] + [f"![{p.stem}]({p.relative_to(out_dir)})" for p in plots]
    return "\n".join(lines) + "\n"


def html_page(doc: dict, plots: list[Path]) -> str:
    import html as h
    c = doc["counts"]
    parts = [f"<!doctype html><meta charset='utf-8'><title>Campaign {h.escape(doc['campaign'])}</title>",
             "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:2px 6px;font-size:13px}img{max-width:100%}</style>",
             f"<h1>Campaign {h.escape(doc['campaign'])}</h1>",
             f"<p>Car: {h.escape('emulated ' + doc['driven_car'] if doc['emulated'] else 'real car')}; rig model and "
             f"SIL: {h.escape(doc['model_car'])}; runs done {c['done']} of {sum(c.values())}.</p>",
             f"<p>{h.escape(INTRO)}</p>", html_table(table_columns(), table_rows(doc))]
    if doc.get("controllers"):
        parts += ["<h2>Controllers</h2>", html_table(*controller_rows(doc))]
    if doc["validation"]:
        cols, rows = validation_rows(doc)
        parts += ["<h2>Model validation over the repeats</h2>",
                  f"<p>Repeat grouping of validation.report {'agrees' if doc['validation']['grouping_agrees'] else 'DISAGREES'}"
                  f" with the campaign's.</p>", html_table(cols, rows)]
    parts += ["<h2>Plots</h2>"] + [img_tag(p) for p in plots]
    return "\n".join(parts) + "\n"


def make_campaign_report(campaign_dir: str | Path, out_dir: str | Path, validate: bool = True) -> dict:
    """Write campaign_report.json, report.md, report.html and plots/ into out_dir; returns their paths and the
    text table (lines)."""
    campaign_dir, out_dir = Path(campaign_dir), Path(out_dir)
    manifest = read_manifest(campaign_dir)
    plan = manifest.plan
    runs = sorted(done_runs(campaign_dir, manifest), key=lambda r: (
        plan["maneuvers"].index(r.maneuver), plan["speeds_kph"].index(r.speed_kph),
        plan["controllers"].index(r.controller), r.repeat))  # the plan's order, repeats together
    make_output_dir(out_dir)
    validation = validation_scores(runs, out_dir / "validation") if validate and runs else None
    doc = campaign_document(campaign_dir, manifest, runs, validation)
    plots = write_plots(doc, out_dir / "plots") if runs else []
    paths = {"json": out_dir / "campaign_report.json", "markdown": out_dir / "report.md",
             "html": out_dir / "report.html", "plots": plots}
    write_atomic(paths["json"], doc)
    paths["markdown"].write_text(markdown(doc, plots, out_dir))
    paths["html"].write_text(html_page(doc, plots))
    cols, rows = table_columns(), table_rows(doc)
    widths = [max(len(r[i]) for r in [cols, *rows]) for i in range(len(cols))]
    paths["table"] = ["  ".join(x.ljust(w) for x, w in zip(r, widths)) for r in [cols, *rows]]
    return paths
