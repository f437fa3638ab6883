"""SIL studies: the seed study's compare table (both cars) and the rollover-speed sweep.

Runs go to an executor of rig.studies.engine (a Dask LocalCluster of both cores, or an existing Dask scheduler)
with a tqdm progress bar: compare runs one run_sil per case (its plots need the series), the sweep runs
chunks of batched lanes (rig.studies.sil_batch). Results are written as Markdown, JSON and PNG plots. Speeds are
full-scale-equivalent (Froude) speeds; each car runs at its own.
"""
from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

import sim
from runformat import jsonio
from rig.control.config import ControllerConfig
from rig.control.laws import LAW_NAMES
from rig.studies.engine import make_executor, map_ordered
from rig.studies.sil import KPH, path_deviation_m, run_sil
from rig.studies.sil_batch import Lane, run_lanes
from rollover.outdir import make_output_dir

log = logging.getLogger(__name__)

DEG = math.degrees(1.0)
REDUCED = ("peak_roll_rad", "peak_roll_rate_radps", "peak_abs_ltr")


@dataclass(frozen=True)
class Case:
    """One closed-loop run to do: car preset or file, maneuver, full-scale-equivalent speed, controller."""

    car: str
    maneuver: str
    speed_kph: float
    controller: str
    seed: int = 0


@functools.lru_cache(maxsize=None)
def _car(spec: str):
    params = sim.load_car(spec)
    return params, sim.delta_03g(params)


def maneuver_for(case: Case):
    """The case's maneuver on its car, at the car's Froude-equivalent speed."""
    params, hw = _car(case.car)
    return sim.build_maneuver(case.maneuver, params, sim.car_speed_mps(params, case.speed_kph / KPH),
                              handwheel_03g_rad=hw)


def _run_case(job: tuple) -> tuple[Case, dict, dict]:
    """Worker: run one case; returns its metrics and the series needed for paths and plots.

    job: (case, config, stop at lift[, {name: LoadedController} of plain-Python controllers])."""
    case, config, stop, *custom = job
    params, _ = _car(case.car)
    controller = custom[0].get(case.controller, case.controller) if custom else case.controller
    run = run_sil(params, maneuver_for(case), controller, config=config, seed=case.seed,
                  stop_at_two_wheel_lift=stop)
    keep = ("t_s", "roll_rad", "ltr", "x_m", "y_m", "speed_mps")
    series = {k: run[k] for k in keep}
    series["outer_front_torque_Nm"] = np.max(run["brake_torque_Nm"][:, :2], axis=1)
    return case, run.metrics(), series


def _run_batched(job: tuple) -> list[tuple[Case, dict, dict]]:
    """Worker: a chunk of cases as lanes of one batched SIL (peaks only, no series); a plain-Python controller's
    cases run as Python lanes of it (rig.studies.sil_batch).

    job: (cases, config, stop at lift[, {name: LoadedController} of plain-Python controllers])."""
    cases, config, stop, *custom = job
    own = custom[0] if custom else {}
    lanes = [Lane(_car(c.car)[0], maneuver_for(c), own.get(c.controller, c.controller), config=config, seed=c.seed)
             for c in cases]
    result = run_lanes(lanes, stop_at_two_wheel_lift=stop)
    return [(c, result.metrics(i), {}) for i, c in enumerate(cases)]


def run_cases(cases: list[Case], config: ControllerConfig | None = None, processes: int = 2,
              stop_at_two_wheel_lift: bool = True, desc: str = "SIL runs", executor=None,
              series: bool = True, chunk_size: int = 64, custom: dict | None = None) -> list[tuple[Case, dict, dict]]:
    """All cases, in the given order, with a progress bar: one run_sil each when the series are needed,
    else chunks of batched lanes. executor: rig.studies.engine's (default: make_executor(processes)); custom: the
    plain-Python controllers (rig.control.loading.LoadedController) by the name the cases give."""
    own = executor is None
    executor = executor or make_executor(processes)
    # the bar is progress information: shown when this module logs at INFO (the CLI's default), not under -q
    bar = tqdm(total=len(cases), desc=desc, unit="run", disable=not log.isEnabledFor(logging.INFO))
    try:
        if series:
            return map_ordered(executor, _run_case, [(c, config, stop_at_two_wheel_lift, custom or {})
                                                     for c in cases], bar.update)
        jobs = [(cases[i:i + chunk_size], config, stop_at_two_wheel_lift, custom or {})
                for i in range(0, len(cases), chunk_size)]
        done = map_ordered(executor, _run_batched, jobs, lambda _: None)
        bar.update(len(cases))
        return [row for part in done for row in part]
    finally:
        bar.close()
        if own:
            executor.close()


class _PathRun:
    """Adapter so path_deviation_m can read the kept series."""

    def __init__(self, series: dict) -> None:
        self.series = series

    def __getitem__(self, name: str) -> np.ndarray:
        return self.series[name]


def dimensionless(metrics: dict, params) -> dict[str, float | None]:
    """Froude-dimensionless figures: angles and LTR as they are, rates × √(L/g), speeds / √(gL), lengths / L."""
    L, g = params.geometry.wheelbase_m, sim.G_MPS2
    dev = metrics.get("path_deviation_m")
    return {"roll_rad": metrics["peak_roll_rad"],
            "roll_rate": metrics["peak_roll_rate_radps"] * math.sqrt(L / g),
            "abs_ltr": metrics["peak_abs_ltr"],
            "speed_lost": metrics["speed_lost_mps"] / math.sqrt(g * L),
            "path_deviation": None if dev is None else dev / L}


def compare(cars=("suv", "scale10"), maneuvers=("fishhook", "jturn"), speeds_kph=(40.0, 50.0),
            controllers=LAW_NAMES, config: ControllerConfig | None = None, processes: int = 2,
            seed: int = 0, executor=None) -> dict:
    """Every controller against none on every car, maneuver and speed; rows with reductions in %.

    controllers: built-in names and plain-Python controllers (rig.control.loading.LoadedController)."""
    custom = {k.name: k for k in controllers if not isinstance(k, str)}
    controllers = tuple(k if isinstance(k, str) else k.name for k in controllers)
    if "none" not in controllers:
        controllers = ("none", *controllers)
    cases = [Case(c, m, s, k, seed) for c in cars for m in maneuvers for s in speeds_kph for k in controllers]
    results = run_cases(cases, config, processes, stop_at_two_wheel_lift=False, desc="compare", executor=executor,
                        custom=custom)
    by_key = {(c.car, c.maneuver, c.speed_kph, c.controller): (m, s) for c, m, s in results}
    rows, traces = [], {}
    for case, metrics, series in results:
        base_metrics, base_series = by_key[(case.car, case.maneuver, case.speed_kph, "none")]
        metrics = dict(metrics, path_deviation_m=path_deviation_m(_PathRun(series), _PathRun(base_series)))
        params, _ = _car(case.car)
        row = {"car": case.car, "maneuver": case.maneuver, "speed_kph": case.speed_kph,
               "car_speed_kph": sim.car_speed_mps(params, case.speed_kph / KPH) * KPH,
               "controller": case.controller, **metrics,
               "reduction_pct": {k: 100.0 * (1.0 - metrics[k] / base_metrics[k]) for k in REDUCED},
               "dimensionless": dimensionless(metrics, params)}
        rows.append(row)
        traces[(case.car, case.maneuver, case.speed_kph, case.controller)] = series
    return {"rows": rows, "traces": traces, "cars": list(cars), "maneuvers": list(maneuvers),
            "speeds_kph": list(speeds_kph), "controllers": list(controllers),
            "controller_sources": {name: k.source.as_dict() for name, k in custom.items()}}


def similitude_mismatch(study: dict, reference: str = "suv") -> list[dict]:
    """Per case, the largest relative difference of the dimensionless figures between each car and reference."""
    ref = {(r["maneuver"], r["speed_kph"], r["controller"]): r["dimensionless"]
           for r in study["rows"] if r["car"] == reference}
    out = []
    for r in study["rows"]:
        if r["car"] == reference:
            continue
        base = ref[(r["maneuver"], r["speed_kph"], r["controller"])]
        diffs = {k: abs(v - base[k]) / max(abs(base[k]), 1e-9) for k, v in r["dimensionless"].items()
                 if v is not None and base[k] is not None and abs(base[k]) > 1e-3}
        worst = max(diffs, key=diffs.get)
        out.append({"car": r["car"], "maneuver": r["maneuver"], "speed_kph": r["speed_kph"],
                    "controller": r["controller"], "worst_figure": worst, "relative_difference": diffs[worst],
                    "car_values": r["dimensionless"], "reference_values": base})
    return out


def _pct(row: dict, key: str) -> str:
    return "" if row["controller"] == "none" else f" ({-row['reduction_pct'][key]:+.1f} %)"


def compare_markdown(study: dict) -> str:
    """The compare tables (one per car), the dimensionless match and the acceptance checks."""
    lines = ["# SIL compare: active braking against no control", "",
             "Peak values of the model's true states over the whole run; in brackets the change against "
             "`none`. Speeds are full-scale equivalent (Froude); path deviation is the largest distance "
             "from the uncontrolled path. Controllers see modelled sensors (noise, bias, quantisation, latency).",
             ""]
    for car in study["cars"]:
        rows = [r for r in study["rows"] if r["car"] == car]
        lines += [f"## {car}", "",
                  "| maneuver | speed (km/h) | controller | peak roll (deg) | peak roll rate (deg/s) | peak abs LTR "
                  "| speed lost (km/h) | path deviation (m) | peak brake (N·m) | two-wheel lift |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            speed = f"{r['speed_kph']:g}" + ("" if abs(r["car_speed_kph"] - r["speed_kph"]) < 1e-9
                                             else f" ({r['car_speed_kph']:.2f} on car)")
            lines.append(
                f"| {r['maneuver']} | {speed} | {r['controller']} "
                f"| {r['peak_roll_rad'] * DEG:.2f}{_pct(r, 'peak_roll_rad')} "
                f"| {r['peak_roll_rate_radps'] * DEG:.1f}{_pct(r, 'peak_roll_rate_radps')} "
                f"| {r['peak_abs_ltr']:.3f}{_pct(r, 'peak_abs_ltr')} | {r['speed_lost_mps'] * KPH:.2f} "
                f"| {r['path_deviation_m']:.3g} | {r['peak_brake_torque_Nm']:.4g} "
                f"| {'yes' if r['two_wheel_lift'] else 'no'} |")
        lines.append("")
    mismatch = similitude_mismatch(study)
    if mismatch:
        worst = max(mismatch, key=lambda m: m["relative_difference"])
        lines += ["## Similitude: the 1/10 car against the SUV in dimensionless terms", "",
                  "Roll and LTR as they are, roll rate × √(L/g), speed lost / √(gL), path deviation / L.", "",
                  "| car | maneuver | speed | controller | roll (car / SUV) | roll rate* | abs LTR | speed lost* "
                  "| path dev.* | worst rel. diff. |", "|---|---|---|---|---|---|---|---|---|---|"]
        for m in mismatch:
            c, s = m["car_values"], m["reference_values"]
            cell = lambda k, fmt, c=c, s=s: (f"{c[k]:{fmt}} / {s[k]:{fmt}}" if c[k] is not None else "-")  # noqa: E731
            lines.append(f"| {m['car']} | {m['maneuver']} | {m['speed_kph']:g} | {m['controller']} "
                         f"| {cell('roll_rad', '.5f')} | {cell('roll_rate', '.5f')} | {cell('abs_ltr', '.4f')} "
                         f"| {cell('speed_lost', '.4f')} | {cell('path_deviation', '.4f')} "
                         f"| {100 * m['relative_difference']:.2f} % ({m['worst_figure']}) |")
        lines += ["", f"Largest relative difference over all cases: {100 * worst['relative_difference']:.2f} % "
                      f"({worst['worst_figure']}, {worst['car']} {worst['maneuver']} {worst['speed_kph']:g} "
                      f"{worst['controller']}).", ""]
    lines += ["## Acceptance: PID-LTR at 50 km/h on the SUV cuts peak roll and peak abs LTR by >= 10 %", ""]
    for r in study["rows"]:
        if r["car"] == "suv" and r["controller"] == "pid-ltr" and r["speed_kph"] == 50.0:
            red = r["reduction_pct"]
            ok = red["peak_roll_rad"] >= 10.0 and red["peak_abs_ltr"] >= 10.0
            lines.append(f"- {r['maneuver']}: roll -{red['peak_roll_rad']:.1f} %, abs LTR "
                         f"-{red['peak_abs_ltr']:.1f} %: {'PASS' if ok else 'FAIL'}")
    return "\n".join(lines) + "\n"


def plot_compare(study: dict, out: Path, car: str = "suv") -> list[Path]:
    """One PNG per maneuver and speed: roll, LTR and outer-front brake torque against time, per controller."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    written = []
    for man in study["maneuvers"]:
        for speed in study["speeds_kph"]:
            fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
            for ctrl in study["controllers"]:
                s = study["traces"].get((car, man, speed, ctrl))
                if s is None:
                    continue
                axes[0].plot(s["t_s"], s["roll_rad"] * DEG, label=ctrl)
                axes[1].plot(s["t_s"], s["ltr"], label=ctrl)
                axes[2].plot(s["t_s"], s["outer_front_torque_Nm"], label=ctrl)
            axes[0].set_ylabel("roll (deg)")
            axes[1].set_ylabel("LTR")
            axes[2].set_ylabel("front brake torque (N·m)")
            axes[2].set_xlabel("time (s)")
            axes[0].legend(loc="best", fontsize="small")
            axes[0].set_title(f"{car}: {man} at {speed:g} km/h (SIL, modelled sensors)")
            for ax in axes:
                ax.grid(True, alpha=0.3)
            path = out / f"{car}_{man}_{speed:g}kph.png"
            fig.tight_layout()
            fig.savefig(path, dpi=110)
            plt.close(fig)
            written.append(path)
    return written


def write_compare(study: dict, out: Path) -> list[Path]:
    """compare.md, compare.json and the plots in `out`."""
    make_output_dir(out)
    (out / "compare.md").write_text(compare_markdown(study))
    doc = {k: v for k, v in study.items() if k != "traces"}
    doc["similitude"] = similitude_mismatch(study)
    (out / "compare.json").write_text(jsonio.dumps(doc))
    return [out / "compare.md", out / "compare.json", *plot_compare(study, out)]


SWEEP_SPEEDS_KPH = tuple(float(v) for v in np.arange(30.0, 80.01, 2.5))


def sweep(car: str = "suv", maneuvers=("fishhook", "jturn"), controllers=LAW_NAMES,
          speeds_kph=SWEEP_SPEEDS_KPH, resolution_kph: float = 0.5,
          config: ControllerConfig | None = None, processes: int = 2, executor=None) -> dict:
    """Lowest full-scale-equivalent entry speed with two-wheel lift, per maneuver and controller.

    A grid over speeds_kph, then bisection below the first lifting grid speed down to resolution_kph.
    controllers: built-in names and plain-Python controllers (rig.control.loading.LoadedController, run as
    Python lanes of the batched SIL; the study's `controller_sources` records where each came from).
    """
    custom = {k.name: k for k in controllers if not isinstance(k, str)}
    controllers = tuple(k if isinstance(k, str) else k.name for k in controllers)
    if "none" not in controllers:
        controllers = ("none", *controllers)
    own = executor is None
    executor = executor or make_executor(processes)
    try:
        study = _sweep(car, maneuvers, controllers, speeds_kph, resolution_kph, config, executor, custom)
    finally:
        if own:
            executor.close()
    study["controller_sources"] = {name: k.source.as_dict() for name, k in custom.items()}
    return study


def _sweep(car, maneuvers, controllers, speeds_kph, resolution_kph, config, executor, custom=None) -> dict:
    combos = [(m, k) for m in maneuvers for k in controllers]
    grid = run_cases([Case(car, m, s, k) for m, k in combos for s in speeds_kph], config, desc="sweep grid",
                     executor=executor, series=False, custom=custom)
    peaks = {(c.maneuver, c.controller, c.speed_kph): m for c, m, _ in grid}
    brackets = {}
    for m, k in combos:
        lifting = [s for s in speeds_kph if peaks[(m, k, s)]["two_wheel_lift"]]
        if lifting:
            first = lifting[0]
            below = max((s for s in speeds_kph if s < first), default=None)
            brackets[(m, k)] = [below, first]
    while True:
        todo = {key: 0.5 * (lo + hi) for key, (lo, hi) in brackets.items() if lo is not None and hi - lo > resolution_kph}
        if not todo:
            break
        for case, metrics, _ in run_cases([Case(car, m, s, k) for (m, k), s in todo.items()], config,
                                          desc="sweep refine", executor=executor, series=False, custom=custom):
            peaks[(case.maneuver, case.controller, case.speed_kph)] = metrics
            lo, hi = brackets[(case.maneuver, case.controller)]
            brackets[(case.maneuver, case.controller)] = [lo, case.speed_kph] if metrics["two_wheel_lift"] \
                else [case.speed_kph, hi]
    results = []
    for m, k in combos:
        lo_hi = brackets.get((m, k))
        results.append({"maneuver": m, "controller": k,
                        "rollover_speed_kph": None if lo_hi is None else lo_hi[1],
                        "highest_safe_kph": None if lo_hi is None else lo_hi[0]})
    for r in results:
        base = next(x for x in results if x["maneuver"] == r["maneuver"] and x["controller"] == "none")
        r["raise_kph"] = (None if r["rollover_speed_kph"] is None or base["rollover_speed_kph"] is None
                          else r["rollover_speed_kph"] - base["rollover_speed_kph"])
    points = [{"maneuver": m, "controller": k, "speed_kph": s, **metrics}
              for (m, k, s), metrics in sorted(peaks.items())]
    return {"car": car, "speeds_kph": list(speeds_kph), "resolution_kph": resolution_kph,
            "results": results, "points": points}


def sweep_markdown(study: dict) -> str:
    """The rollover-speed table: lowest speed with two-wheel lift and how far each controller raises it."""
    top = max(study["speeds_kph"])
    lines = [f"# SIL sweep: lowest entry speed with two-wheel lift ({study['car']})", "",
             f"Full-scale-equivalent entry speed from {min(study['speeds_kph']):g} to {top:g} km/h, "
             f"bisected to {study['resolution_kph']:g} km/h. '> {top:g}' means no lift in the range.", "",
             "| maneuver | controller | two-wheel lift from (km/h) | highest speed without (km/h) | raise vs none (km/h) |",
             "|---|---|---|---|---|"]
    for r in study["results"]:
        lift = f"{r['rollover_speed_kph']:.2f}" if r["rollover_speed_kph"] is not None else f"> {top:g}"
        safe = f"{r['highest_safe_kph']:.2f}" if r["highest_safe_kph"] is not None else "-"
        if r["controller"] == "none":
            raise_ = "-"
        elif r["raise_kph"] is not None:
            raise_ = f"{r['raise_kph']:+.2f}"
        else:
            raise_ = "beyond the range" if r["rollover_speed_kph"] is None else "-"
        lines.append(f"| {r['maneuver']} | {r['controller']} | {lift} | {safe} | {raise_} |")
    for name, src in study.get("controller_sources", {}).items():
        lines += ["", f"{name}: {src['spec']} ({src['kind']} {src['origin']}, SHA-256 {src['sha256']}), settings "
                      f"{src['settings'] or 'none (its defaults)'}"]
    return "\n".join(lines) + "\n"


def write_sweep(study: dict, out: Path) -> list[Path]:
    """sweep.md, sweep.json and a plot of peak abs LTR against speed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    make_output_dir(out)
    (out / "sweep.md").write_text(sweep_markdown(study))
    (out / "sweep.json").write_text(jsonio.dumps(study))
    maneuvers = sorted({p["maneuver"] for p in study["points"]})
    fig, axes = plt.subplots(1, len(maneuvers), figsize=(6 * len(maneuvers), 4.5), squeeze=False)
    for ax, man in zip(axes[0], maneuvers):
        for ctrl in dict.fromkeys(p["controller"] for p in study["points"]):
            pts = sorted((p["speed_kph"], p["peak_abs_ltr"], p["two_wheel_lift"]) for p in study["points"]
                         if p["maneuver"] == man and p["controller"] == ctrl)
            line, = ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=".", label=ctrl)
            lift = [p for p in pts if p[2]]
            if lift:
                ax.plot(lift[0][0], lift[0][1], "x", color=line.get_color(), markersize=10)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_title(f"{study['car']}: {man} (x = first two-wheel lift)")
        ax.set_xlabel("entry speed, full-scale equivalent (km/h)")
        ax.set_ylabel("peak abs LTR")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(out / "sweep.png", dpi=110)
    plt.close(fig)
    return [out / "sweep.md", out / "sweep.json", out / "sweep.png"]
