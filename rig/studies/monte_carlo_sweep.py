"""Monte Carlo lift-threshold speeds: per variant, maneuver and controller, the lowest entry speed with lift.

`rig sil --monte-carlo N --sweep`: the variants of a Study (rig.studies.monte_carlo) run a grid of full-scale-
equivalent speeds (the study's speeds_kph), then bisection rounds below each first lifting grid speed down
to the resolution, every round one batched set of chunks on the executor (as `rig sil --sweep` does for the
nominal car). Output: a Parquet table (one row per variant, maneuver and controller: the variant's
parameters, the lift speed, or null past the grid's top), percentiles and a CDF plot per controller.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rig.studies.monte_carlo import (PERCENTILES, Study, _Draws, _execute, _html, _metadata, _parameter_columns,
                             _progress, _split, ecdf_step, save_figure, wilson)
from rig.studies.sil_batch import METRICS
from rollover.outdir import make_output_dir

_LIFT = METRICS.index("two_wheel_lift_time_s")
SWEEP_FORMAT = "rig-monte-carlo-sweep/1"


def lift_speeds(study: Study, resolution_kph: float = 0.5, executor=None, chunk_size: int = 256,
                progress: bool = True) -> pa.Table:
    """The table of lift-threshold speeds of every variant, maneuver and controller."""
    from rig.studies.engine import InProcess
    if not resolution_kph > 0.0:
        raise ValueError(f"sweep resolution must be > 0 km/h, got {resolution_kph!r}")
    executor = executor or InProcess()
    grid = sorted(study.speeds_kph)
    if len(grid) < 2:
        raise ValueError("a lift-speed sweep needs at least two grid speeds")
    draws = _Draws.of(study)
    combos = [(v, m, k) for v in range(study.n_variants) for m in study.maneuvers for k in study.controllers]
    rounds = max(0, math.ceil(math.log2(max(np.diff(grid)) / resolution_kph)))
    bar = _progress(len(combos) * (len(grid) + rounds), progress)
    try:
        runs = [(v, m, s, k) for v, m, k in combos for s in grid]
        lifted = _lifted(study, draws, runs, executor, chunk_size, bar)
        brackets = {}
        for i, combo in enumerate(combos):
            flags = lifted[i * len(grid):(i + 1) * len(grid)]
            first = next((j for j, f in enumerate(flags) if f), None)
            brackets[combo] = None if first is None else [grid[first - 1] if first else None, grid[first]]
        while True:
            todo = [(c, 0.5 * (b[0] + b[1])) for c, b in brackets.items()
                    if b is not None and b[0] is not None and b[1] - b[0] > resolution_kph]
            if not todo:
                break
            flags = _lifted(study, draws, [(v, m, s, k) for (v, m, k), s in todo], executor, chunk_size, bar)
            for ((combo, speed), lift) in zip(todo, flags):
                lo, hi = brackets[combo]
                brackets[combo] = [lo, speed] if lift else [speed, hi]
    finally:
        if bar is not None:
            bar.close()
    variants = np.array([c[0] for c in combos], dtype=np.int64)
    lift = [None if brackets[c] is None else brackets[c][1] for c in combos]
    safe = [None if brackets[c] is None else brackets[c][0] for c in combos]
    data = {"variant": pa.array(variants), "seed": pa.array(draws.seeds[variants], pa.uint64()),
            "maneuver": pa.array([c[1] for c in combos]), "controller": pa.array([c[2] for c in combos]),
            **_parameter_columns(study, draws.values[variants]),
            "lift_speed_kph": pa.array(lift, pa.float64()), "highest_safe_kph": pa.array(safe, pa.float64())}
    meta = _metadata(study) | {"format": SWEEP_FORMAT, "grid_kph": json.dumps(grid),
                               "resolution_kph": str(resolution_kph)}
    return pa.table(data).replace_schema_metadata(meta)


def _lifted(study, draws, runs, executor, chunk_size, bar) -> list[bool]:
    rows = _execute(_split(study, draws, runs, chunk_size), executor, bar)
    return (~np.isnan(rows[:, _LIFT])).tolist()


def summarize_lift_speeds(table: pa.Table) -> list[dict]:
    """Per maneuver and controller: variants, how many lift within the grid, lift-speed percentiles."""
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    top = max(json.loads(meta["grid_kph"]))
    man = table.column("maneuver").to_numpy(zero_copy_only=False)
    ctrl = table.column("controller").to_numpy(zero_copy_only=False)
    speed = table.column("lift_speed_kph").to_numpy(zero_copy_only=False).astype(float)  # null -> nan
    out = []
    for m, k in dict.fromkeys(zip(man, ctrl)):
        sel = (man == m) & (ctrl == k)
        n, lifts = int(sel.sum()), int(np.sum(~np.isnan(speed[sel])))
        censored = np.where(np.isnan(speed[sel]), np.inf, speed[sel])  # no lift in the grid: beyond its top
        pct = np.percentile(censored, PERCENTILES, method="inverted_cdf")
        out.append({"maneuver": str(m), "controller": str(k), "variants": n, "lift_within_grid": lifts,
                    "p_lift_by_top": lifts / n, "p_lift_by_top_ci95": list(wilson(lifts, n)), "grid_top_kph": top,
                    "lift_speed_percentiles_kph": {f"p{q:g}": (None if math.isinf(v) else float(v))
                                                   for q, v in zip(PERCENTILES, pct)}})
    return out


def write_lift_speeds(table: pa.Table, out: Path) -> list[Path]:
    """lift_speeds.parquet, lift_speeds.json, lift_speeds.md, lift_speeds.html and the CDF plot in out."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    make_output_dir(out)
    pq.write_table(table, out / "lift_speeds.parquet")
    summary = summarize_lift_speeds(table)
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    (out / "lift_speeds.json").write_text(json.dumps({"format": SWEEP_FORMAT, "car": meta["car"],
                                                      "n_variants": int(meta["n_variants"]), "seed": int(meta["seed"]),
                                                      "cases": summary}, indent=2, allow_nan=False) + "\n")
    top = summary[0]["grid_top_kph"]
    fmt = lambda v: f"{v:.2f}" if v is not None else f"> {top:g}"  # noqa: E731
    lines = [f"# Monte Carlo lift-threshold speed: {meta['car']}, {meta['n_variants']} variants (seed {meta['seed']})",
             "", f"Lowest full-scale-equivalent entry speed with two-wheel lift, grid {meta['grid_kph']} km/h bisected "
             f"to {meta['resolution_kph']} km/h; '> {top:g}' means no lift in the grid.", "",
             "| maneuver | controller | variants | lift by the top | 95 % CI | lift speed p5 / p50 / p95 (km/h) |",
             "|---|---|---|---|---|---|"]
    for r in summary:
        p = r["lift_speed_percentiles_kph"]
        lo, hi = r["p_lift_by_top_ci95"]
        lines.append(f"| {r['maneuver']} | {r['controller']} | {r['variants']} | {r['lift_within_grid']} "
                     f"| [{lo:.3f}, {hi:.3f}] | {fmt(p['p5'])} / {fmt(p['p50'])} / {fmt(p['p95'])} |")
    man = table.column("maneuver").to_numpy(zero_copy_only=False)
    ctrl = table.column("controller").to_numpy(zero_copy_only=False)
    speed = table.column("lift_speed_kph").to_numpy(zero_copy_only=False).astype(float)
    plots = []
    for m in dict.fromkeys(man):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for k in dict.fromkeys(ctrl[man == m]):
            ecdf_step(ax, speed[(man == m) & (ctrl == k)], k)
        ax.set_xlabel("lift-threshold entry speed, full-scale equivalent (km/h)")
        ax.set_ylabel("fraction of variants lifting by this speed")
        ax.set_title(f"{m}: CDF of the lift-threshold speed")
        plots.append(save_figure(fig, (ax,), out / f"lift_speed_{m}.png"))
    lines += [""] + [f"![{p.stem}]({p.name})\n" for p in plots]
    md = "\n".join(lines)
    (out / "lift_speeds.md").write_text(md)
    (out / "lift_speeds.html").write_text(_html(md, plots))
    return [out / "lift_speeds.parquet", out / "lift_speeds.json", out / "lift_speeds.md",
            out / "lift_speeds.html", *plots]
