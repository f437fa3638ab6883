"""Monte Carlo SIL study: P(two-wheel lift) and peak distributions over parameter uncertainty.

N variants of one car are drawn (seeded) from an Uncertainty (rig.studies.uncertainty); every variant runs every
maneuver, speed and controller with the same sensor-noise seed (common random numbers: the controllers
are compared on the same cars). Runs are cut into chunks of lanes; each chunk is one batched SIL call
(rig.studies.sil_batch.run_lanes) on an executor (rig.studies.engine: in-process or Dask). A lane's numbers
do not depend on its chunk or neighbours, so the table is the same whatever the chunking or worker count. Output: a
Parquet table (one row per run), a summary (P(lift) with Wilson 95 % intervals, percentiles) as JSON,
Markdown and HTML, and CDF/histogram plots.
"""
from __future__ import annotations

import base64
import functools
import json
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import sim
from runformat import jsonio
from rollover.settings import ConfigError
from rig.control.config import ControllerConfig
from rig.control.laws import LAW_NAMES
from rig.control.sensors import reference_sensors
from rig.studies.sil import KPH
from rig.studies.sil_batch import METRICS, Lane, run_lanes
from rig.studies.uncertainty import Uncertainty, apply, check_relative
from rollover.outdir import make_output_dir

log = logging.getLogger(__name__)
DEG = math.degrees(1.0)
Z95 = 1.959963984540054
PERCENTILES = (5.0, 50.0, 95.0)
TABLE_FORMAT = "rig-monte-carlo/1"


@dataclass(frozen=True)
class Study:
    """What to run: N variants of a car x maneuvers x full-scale-equivalent speeds x controllers."""

    car: str
    uncertainty: Uncertainty
    n_variants: int
    maneuvers: tuple[str, ...] = ("fishhook",)
    speeds_kph: tuple[float, ...] = (50.0,)
    controllers: tuple[str, ...] = ("none", "pid-ltr", "fuzzy")
    seed: int = 0
    config: ControllerConfig | None = None
    stop_at_two_wheel_lift: bool = True
    duration_s: float | None = None         # full-scale-equivalent maneuver length (default: the maneuver's)
    # plain-Python controllers (rig.control.loading.LoadedController) that `controllers` names: each lane of one
    # runs its class on the worker (rig.studies.sil_batch's Python lanes); the built-in laws keep the batched kernel
    custom: tuple = ()

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ConfigError(f"maneuver duration {self.duration_s!r} s must be > 0")
        if self.n_variants < 1:
            raise ConfigError(f"Monte Carlo needs >= 1 variants, got {self.n_variants}")
        custom = {c.name for c in self.custom}
        for k in self.controllers:
            if k not in LAW_NAMES and k not in custom:
                raise ConfigError(f"unknown controller {k!r}; expected one of {', '.join((*LAW_NAMES, *custom))}")
        for m in self.maneuvers:
            try:
                sim.catalog.check(m)
            except sim.ManeuverError as exc:
                raise ConfigError(str(exc)) from None
        for s in self.speeds_kph:
            if not (math.isfinite(s) and s > 0.0):
                raise ConfigError(f"speed {s!r} km/h must be > 0")
        if not (self.maneuvers and self.speeds_kph and self.controllers):
            raise ConfigError("a study needs at least one maneuver, speed and controller")

    @property
    def cases(self) -> list[tuple[str, float, str]]:
        return [(m, s, k) for m in self.maneuvers for s in self.speeds_kph for k in self.controllers]

    @property
    def n_runs(self) -> int:
        return self.n_variants * len(self.cases)


@dataclass(frozen=True)
class Chunk:
    """A batch of runs of a study: per lane its variant, case (maneuver, speed, controller), values and seed."""

    index: int
    study: Study
    variants: np.ndarray = field(repr=False)
    cases: tuple[tuple[str, float, str], ...] = field(repr=False)
    values: np.ndarray = field(repr=False)      # the sampled values of each lane's variant
    seeds: np.ndarray = field(repr=False)

    @property
    def count(self) -> int:
        return len(self.cases)


def variant_seed(seed: int, variant: int) -> int:
    """The sensor-noise seed of one variant (independent streams from the study seed)."""
    return int(np.random.SeedSequence([seed, variant]).generate_state(1)[0])


@dataclass(frozen=True)
class _Draws:
    """The study's sampled variants: values (n, parameters) and noise seeds."""

    values: np.ndarray
    seeds: np.ndarray

    @classmethod
    def of(cls, study: Study) -> "_Draws":
        values = study.uncertainty.sample(study.n_variants, study.seed)
        check_variants(study, values)
        return cls(values, np.array([variant_seed(study.seed, v) for v in range(study.n_variants)], dtype=np.uint64))


def check_variants(study: Study, values: np.ndarray) -> None:
    """Every sampled variant is a valid car and sensor set, checked before any chunk is sent out (about 1 ms a
    variant): a distribution that reaches an impossible car (a negative CG height, roll stiffness below
    m_s g h, ...) is a one-line ConfigError naming the variant and its values, not a worker's failure
    minutes into a study that then loses every finished chunk."""
    nominal, _ = _nominal(study.car)
    sensors = reference_sensors(nominal)
    check_relative(nominal, sensors, study.uncertainty)
    for v, row in enumerate(values):
        try:
            apply(nominal, sensors, study.uncertainty, row)
        except (ConfigError, ValueError) as exc:
            drawn = ", ".join(f"{p.name} = {'x' if p.relative else ''}{x:.6g}"
                              for p, x in zip(study.uncertainty.parameter, row.tolist()))
            raise ConfigError(f"uncertainty: variant {v} of {study.n_variants} (seed {study.seed}: {drawn}) is no "
                              f"valid car: {exc}; narrow the distributions or give them min/max") from None


def _split(study: Study, draws: _Draws, runs: list[tuple[int, str, float, str]], chunk_size: int) -> list[Chunk]:
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    out = []
    for i, first in enumerate(range(0, len(runs), chunk_size)):
        part = runs[first:first + chunk_size]
        variants = np.array([r[0] for r in part], dtype=np.int64)
        out.append(Chunk(i, study, variants, tuple(r[1:] for r in part), draws.values[variants],
                         draws.seeds[variants]))
    return out


def chunks(study: Study, chunk_size: int) -> list[Chunk]:
    """The study's runs in order (variant-major, then its cases), cut into chunks of at most chunk_size lanes."""
    runs = [(v, *case) for v in range(study.n_variants) for case in study.cases]
    return _split(study, _Draws.of(study), runs, chunk_size)


@functools.lru_cache(maxsize=8)
def _nominal(car: str):
    params = sim.load_car(car)
    return params, sim.delta_03g(params)


@functools.lru_cache(maxsize=64)
def _maneuver(car: str, name: str, speed_kph: float, duration_s: float | None):
    """The steering program of the nominal car (every variant is driven the same way)."""
    params, hw = _nominal(car)
    kw = {} if duration_s is None else {"duration_s": duration_s * params.scale.time_ratio}
    return sim.build_maneuver(name, params, sim.car_speed_mps(params, speed_kph / KPH), handwheel_03g_rad=hw, **kw)


def run_chunk(chunk: Chunk) -> tuple[int, np.ndarray]:
    """Worker: the chunk's lanes, batched; returns (chunk index, METRICS rows + speed lost, in lane order)."""
    study = chunk.study
    nominal, _ = _nominal(study.car)
    sensors = reference_sensors(nominal)
    built: dict[int, tuple] = {}
    custom = {c.name: c for c in study.custom}
    lanes = []
    for r, (m, s, k) in enumerate(chunk.cases):
        variant = int(chunk.variants[r])
        if variant not in built:
            built[variant] = apply(nominal, sensors, study.uncertainty, chunk.values[r])
        params, sens = built[variant]
        lanes.append(Lane(params, _maneuver(study.car, m, s, study.duration_s), custom.get(k, k), config=study.config,
                          sensors=sens, seed=int(chunk.seeds[r])))
    result = run_lanes(lanes, stop_at_two_wheel_lift=study.stop_at_two_wheel_lift)
    speed_lost = result.entry_speed_mps - result.column("speed_end_mps")
    return chunk.index, np.column_stack([result.values, speed_lost])


def _execute(parts: list[Chunk], executor, bar) -> np.ndarray:
    """Every chunk on the executor, each exactly once; the rows in chunk order."""
    results: dict[int, np.ndarray] = {}
    for index, rows in executor.map_unordered(run_chunk, parts):
        if index in results:
            raise RuntimeError(f"chunk {index} came back twice")
        results[index] = rows
        if bar is not None:
            bar.update(parts[index].count)
    missing = [c.index for c in parts if c.index not in results]
    if missing:
        raise RuntimeError(f"chunks {missing[:5]} never came back")
    return np.concatenate([results[c.index] for c in parts])


def run_study(study: Study, executor=None, chunk_size: int = 256, progress: bool = True) -> pa.Table:
    """Every run of the study on the executor (default in-process); the table in run order."""
    from rig.studies.engine import InProcess
    executor = executor or InProcess()
    parts = chunks(study, chunk_size)
    log.info("Monte Carlo: %d variants x %d cases = %d runs in %d chunks of <= %d on %s", study.n_variants,
             len(study.cases), study.n_runs, len(parts), chunk_size, executor)
    bar = _progress(study.n_runs, progress)
    try:
        rows = _execute(parts, executor, bar)
    finally:
        if bar is not None:
            bar.close()
    return _table(study, parts, rows)


def _progress(total: int, enabled: bool):
    """A bar when asked for and this module logs at INFO (the CLI's default; not under -q)."""
    if not (enabled and log.isEnabledFor(logging.INFO)):
        return None
    from tqdm import tqdm
    return tqdm(total=total, unit="run", desc="Monte Carlo", smoothing=0.1)


def _table(study: Study, parts: list[Chunk], rows: np.ndarray) -> pa.Table:
    run = np.arange(rows.shape[0])
    cases = [case for c in parts for case in c.cases]
    variants = np.concatenate([c.variants for c in parts])
    values = np.concatenate([c.values for c in parts])
    seeds = np.concatenate([c.seeds for c in parts])
    col = {name: rows[:, i] for i, name in enumerate(METRICS)}
    lift_t = col["two_wheel_lift_time_s"]
    data = {
        "run": pa.array(run, pa.int64()), "variant": pa.array(variants, pa.int64()),
        "seed": pa.array(seeds, pa.uint64()),
        "maneuver": pa.array([c[0] for c in cases]), "speed_kph": pa.array([c[1] for c in cases], pa.float64()),
        "controller": pa.array([c[2] for c in cases]),
    }
    data.update(_parameter_columns(study, values))
    for name in ("peak_roll_rad", "peak_roll_rate_radps", "peak_abs_ltr", "peak_ay_mps2"):
        data[name] = pa.array(col[name], pa.float64())
    data["speed_lost_mps"] = pa.array(rows[:, len(METRICS)], pa.float64())
    for name in ("peak_brake_torque_Nm", "min_slip_ratio", "peak_roll_est_error_rad"):
        data[name] = pa.array(col[name], pa.float64())
    data["two_wheel_lift"] = pa.array(~np.isnan(lift_t))
    data["two_wheel_lift_time_s"] = pa.array(lift_t, pa.float64(), mask=np.isnan(lift_t))
    data["ticks"] = pa.array(col["ticks"].astype(np.int64), pa.int64())
    return pa.table(data).replace_schema_metadata(_metadata(study))


def _parameter_columns(study: Study, values: np.ndarray) -> dict:
    return {p.name + ("/nominal" if p.relative else ""): pa.array(values[:, i], pa.float64())
            for i, p in enumerate(study.uncertainty.parameter)}


def _metadata(study: Study) -> dict[str, str]:
    return {"format": TABLE_FORMAT, "car": study.car, "n_variants": str(study.n_variants), "seed": str(study.seed),
            "stop_at_two_wheel_lift": str(study.stop_at_two_wheel_lift),
            "uncertainty": json.dumps([p.__dict__ for p in study.uncertainty.parameter]),
            "correlation": json.dumps([c.__dict__ for c in study.uncertainty.correlation]),
            "controller_sources": json.dumps({c.name: c.source.as_dict() for c in study.custom})}


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95 % by default)."""
    if n <= 0:
        raise ValueError(f"a proportion needs n >= 1 trials, got {n}")
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(table: pa.Table) -> list[dict]:
    """Per maneuver, speed and controller: runs, lifts, P(lift) with its Wilson 95 % interval, percentiles."""
    cols = {name: table.column(name).to_numpy(zero_copy_only=False)
            for name in ("maneuver", "speed_kph", "controller", "two_wheel_lift", "peak_abs_ltr", "peak_roll_rad")}
    keys = list(dict.fromkeys(zip(cols["maneuver"], cols["speed_kph"], cols["controller"])))
    out = []
    for m, s, k in keys:
        sel = (cols["maneuver"] == m) & (cols["speed_kph"] == s) & (cols["controller"] == k)
        n, lifts = int(sel.sum()), int(cols["two_wheel_lift"][sel].sum())
        lo, hi = wilson(lifts, n)
        ltr, roll = cols["peak_abs_ltr"][sel], cols["peak_roll_rad"][sel] * DEG
        out.append({"maneuver": str(m), "speed_kph": float(s), "controller": str(k), "runs": n, "lifts": lifts,
                    "p_lift": lifts / n, "p_lift_ci95": [lo, hi],
                    "peak_abs_ltr_percentiles": dict(zip([f"p{q:g}" for q in PERCENTILES],
                                                         np.percentile(ltr, PERCENTILES).tolist())),
                    "peak_roll_deg_percentiles": dict(zip([f"p{q:g}" for q in PERCENTILES],
                                                          np.percentile(roll, PERCENTILES).tolist()))})
    return out


def summary_markdown(table: pa.Table, summary: list[dict], plots: Iterable[Path] = ()) -> str:
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    lines = [f"# Monte Carlo SIL: {meta.get('car', '?')}, {meta.get('n_variants', '?')} variants "
             f"(seed {meta.get('seed', '?')})", "",
             "P(two-wheel lift) with its Wilson 95 % interval; peaks are of the model's true states over the run "
             "(up to the lift when runs stop there). Speeds are full-scale equivalent (Froude). Every controller "
             "runs on the same variants with the same sensor noise.", "",
             "| maneuver | speed (km/h) | controller | runs | lifts | P(lift) | 95 % CI | peak abs LTR p5 / p50 / p95 "
             "| peak roll (deg) p5 / p50 / p95 |", "|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        q, w = r["peak_abs_ltr_percentiles"], r["peak_roll_deg_percentiles"]
        lo, hi = r["p_lift_ci95"]
        lines.append(f"| {r['maneuver']} | {r['speed_kph']:g} | {r['controller']} | {r['runs']} | {r['lifts']} "
                     f"| {r['p_lift']:.4f} | [{lo:.4f}, {hi:.4f}] | {q['p5']:.3f} / {q['p50']:.3f} / {q['p95']:.3f} "
                     f"| {w['p5']:.2f} / {w['p50']:.2f} / {w['p95']:.2f} |")
    lines += ["", "Uncertain parameters (relative ones as a factor on the nominal value):", ""]
    for p in json.loads(meta.get("uncertainty", "[]")):
        spec = (f"normal(mean {p['mean']:g}, std {p['std']:g})" if p["distribution"] == "normal" else "uniform")
        bounds = f" in [{p['min']}, {p['max']}]" if p["min"] is not None or p["max"] is not None else ""
        lines.append(f"- `{p['name']}`{' (factor)' if p['relative'] else ''}: {spec}{bounds}")
    for c in json.loads(meta.get("correlation", "[]")):
        lines.append(f"- correlation `{c['a']}` ~ `{c['b']}`: rho {c['rho']:g} (Gaussian copula)")
    lines.append("")
    for path in plots:
        lines += [f"![{path.stem}]({path.name})", ""]
    return "\n".join(lines)


def ecdf_step(ax, values: np.ndarray, label: str) -> None:
    """The empirical CDF of values as a step curve (fraction of variants at or below each value)."""
    v = np.sort(values)
    ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=label)


def save_figure(fig, axes, path: Path) -> Path:
    """Grid and legend on each axis, tight layout, PNG at 100 dpi, figure closed; returns path."""
    import matplotlib.pyplot as plt
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot(table: pa.Table, out: Path) -> list[Path]:
    """Per maneuver and speed: the CDF of peak |LTR| and the histogram of peak roll, one curve per controller."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cols = {name: table.column(name).to_numpy(zero_copy_only=False)
            for name in ("maneuver", "speed_kph", "controller", "peak_abs_ltr", "peak_roll_rad")}
    written = []
    for m, s in dict.fromkeys(zip(cols["maneuver"], cols["speed_kph"])):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
        here = (cols["maneuver"] == m) & (cols["speed_kph"] == s)
        roll_all = cols["peak_roll_rad"][here] * DEG
        bins = np.linspace(roll_all.min(), roll_all.max(), 40) if roll_all.size > 1 else 10
        for k in dict.fromkeys(cols["controller"][here]):
            sel = here & (cols["controller"] == k)
            ecdf_step(ax1, cols["peak_abs_ltr"][sel], k)
            ax2.hist(cols["peak_roll_rad"][sel] * DEG, bins=bins, histtype="step", label=k)
        ax1.axvline(1.0, color="k", lw=0.8, ls="--")
        ax1.set_xlabel("peak |LTR| (1 = two wheels off the ground)")
        ax1.set_ylabel("fraction of variants")
        ax1.set_title(f"{m} at {s:g} km/h: CDF of peak |LTR|")
        ax2.set_xlabel("peak roll (deg)")
        ax2.set_ylabel("variants")
        ax2.set_title("histogram of peak roll")
        written.append(save_figure(fig, (ax1, ax2), out / f"mc_{m}_{s:g}kph.png"))
    return written


def write_study(table: pa.Table, out: Path) -> list[Path]:
    """runs.parquet, summary.json, summary.md, report.html and the plots in out."""
    make_output_dir(out)
    pq.write_table(table, out / "runs.parquet")
    summary = summarize(table)
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    (out / "summary.json").write_text(jsonio.dumps({"format": TABLE_FORMAT, "car": meta.get("car"),
                                                    "n_variants": int(meta.get("n_variants", 0)),
                                                    "seed": int(meta.get("seed", 0)), "cases": summary}))
    plots = plot(table, out)
    md = summary_markdown(table, summary, plots)
    (out / "summary.md").write_text(md)
    (out / "report.html").write_text(_html(md, plots))
    return [out / "runs.parquet", out / "summary.json", out / "summary.md", out / "report.html", *plots]


def _html(markdown: str, plots: list[Path]) -> str:
    """A self-contained HTML page: the summary's table and lists, the plots inlined."""
    import html
    body, table_open = [], False
    for line in markdown.splitlines():
        if line.startswith("|"):
            cells = [html.escape(c.strip()) for c in line.strip("|").split("|")]
            if set("".join(cells)) <= set("-"):
                continue
            tag = "th" if not table_open else "td"
            if not table_open:
                body.append("<table>")
                table_open = True
            body.append("<tr>" + "".join(f"<{tag}>{c}</{tag}>" for c in cells) + "</tr>")
            continue
        if table_open:
            body.append("</table>")
            table_open = False
        if line.startswith("# "):
            body.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line.startswith("- "):
            body.append(f"<li>{html.escape(line[2:]).replace('`', '')}</li>")
        elif line.startswith("!["):
            continue
        elif line:
            body.append(f"<p>{html.escape(line)}</p>")
    if table_open:
        body.append("</table>")
    for path in plots:
        data = base64.b64encode(path.read_bytes()).decode()
        body.append(f'<p><img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}"></p>')
    style = "body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse}" \
            "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>Monte Carlo SIL</title><style>{style}"
            f"</style></head><body>{''.join(body)}</body></html>\n")
