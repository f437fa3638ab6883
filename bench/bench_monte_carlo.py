"""Monte Carlo study end to end (sampling, variants, batched SIL on Dask, table), scaling over workers.

The issue's study: N variants of the SUV (shipped uncertainty), fishhook at 50 km/h, controllers none,
pid-ltr and fuzzy (3 N runs, runs stop at two-wheel lift). Timed on a Dask LocalCluster of 1 and of 2
worker processes (one numba thread each), and on the in-process executor (numba on both cores); the
baseline is the single-run SIL (rig.studies.sil.run_sil, pid-ltr) measured in the same run. The tables of every
executor must be equal (checked here too).
Run: .venv/bin/python bench/bench_monte_carlo.py [--variants 10000] [--workers 1 2]
"""
from __future__ import annotations

import argparse
import os
import time

import sim
from rig.studies.engine import DaskEngine, InProcess
from rig.studies.monte_carlo import Study, run_study
from rig.studies.sil import run_sil
from rig.studies.uncertainty import default_uncertainty

TARGET_S_FOR_10K = 600.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", type=int, default=10_000)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--chunk-size", type=int, default=256)
    ap.add_argument("--no-in-process", action="store_true")
    args = ap.parse_args()
    study = Study("suv", default_uncertainty("suv"), args.variants, controllers=("none", "pid-ltr", "fuzzy"),
                  speeds_kph=(50.0,), seed=1)
    car = sim.load_preset("suv")
    man = sim.fishhook(car, 50 / 3.6, handwheel_03g_rad=sim.delta_03g(car))
    run_sil(car, man, "pid-ltr")                                        # warm up
    t0 = time.perf_counter()
    run_sil(car, man, "pid-ltr", seed=1)
    single = 1.0 / (time.perf_counter() - t0)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; {study.n_runs} runs "
          f"({args.variants} variants x 3 controllers), fishhook 10 s at 50 km/h, SUV")
    print(f"single-run SIL [baseline]: {single:.2f} runs/s -> {study.n_runs / single / 3600:.1f} h for this study")
    tables, walls = {}, {}
    runs = [(f"Dask LocalCluster, {w} worker{'s' if w > 1 else ''}", w) for w in args.workers]
    if not args.no_in_process:
        runs.append(("in-process (numba threads on both cores)", 0))
    for label, workers in runs:
        t0 = time.perf_counter()
        engine = DaskEngine(workers=workers, environ={}) if workers else InProcess()
        with engine:
            start = time.perf_counter()
            tables[label] = run_study(study, engine, chunk_size=args.chunk_size, progress=False)
            end = time.perf_counter()
        walls[label] = end - start
        rate = study.n_runs / walls[label]
        print(f"{label}: {walls[label]:.1f} s ({end - t0:.1f} s with cluster start-up), {rate:.1f} runs/s, "
              f"{rate / single:.0f}x the single run; 10,000 variants would take "
              f"{3 * 10_000 / rate / 60:.1f} min (target {TARGET_S_FOR_10K / 60:.0f} min)")
    labels = list(walls)
    if len(args.workers) >= 2:
        a, b = labels[0], labels[1]
        print(f"scaling {args.workers[0]} -> {args.workers[1]} workers: {walls[a] / walls[b]:.2f}x")
    first = tables[labels[0]]
    print("tables identical across executors:", all(t.equals(first) for t in tables.values()))
    lifts = {k: int(v) for k, v in zip(*_lifts(first))}
    print("two-wheel lifts per controller:", lifts)


def _lifts(table):
    import numpy as np
    ctrl = table.column("controller").to_numpy(zero_copy_only=False)
    lift = table.column("two_wheel_lift").to_numpy(zero_copy_only=False)
    names = list(dict.fromkeys(ctrl))
    return names, [np.sum(lift[ctrl == n]) for n in names]


if __name__ == "__main__":
    main()
