"""The 8-DOF kernel's us/step against another copy of the `sim` package, interleaved in one process.

For a before/after figure on a noisy machine: `git archive <base> sim | tar -x -C DIR` and rename DIR/sim to
DIR/sim_base (its imports are relative), then
    .venv/bin/python bench/bench_sim_ab.py DIR [--rounds 15]
Each round times one 10 s SUV fishhook at dt = 1 ms, one 1/10-car fishhook at its step and one SUV lock
(brake 10x the preset maximum, 1 s) with each package in turn (which goes first alternates); the ratio new / base is taken round by round
and its median printed, with each package's median us/step.
"""
from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time

import numpy as np


def cases(pkg):
    suv, small = pkg.load_preset("suv"), pkg.load_preset("scale10")
    out = {}
    for label, car in (("suv fishhook 1 ms", suv), ("scale10 fishhook", small)):
        man = pkg.fishhook(car, pkg.car_speed_mps(car, 50 / 3.6), handwheel_03g_rad=0.29,
                           duration_s=10.0 * car.scale.time_ratio)
        out[label] = (lambda c=car, m=man: pkg.simulate(c, m, stop_at_two_wheel_lift=False),
                      int(round(man.duration_s / car.integration.max_step_s)) + 1)
    t = np.array([0.0, 1.0])
    torque = np.tile(10 * suv.brake.torque_max_Nm, (2, 1))
    out["suv lock 10x, 1 ms"] = (lambda: pkg.simulate_inputs(suv, t, np.zeros(2), 15.0, brake_torque_Nm=torque,
                                                             dt_s=0.001), 1001)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base_dir")
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args()
    import sim
    sys.path.insert(0, args.base_dir)
    base = importlib.import_module("sim_base")
    new_cases, base_cases = cases(sim), cases(base)
    for fn, _ in list(new_cases.values()) + list(base_cases.values()):
        fn()                                               # compile / load the caches
    times = {k: ([], []) for k in new_cases}
    for k in range(args.rounds):
        for label in new_cases:
            order = ((0, new_cases), (1, base_cases)) if k % 2 == 0 else ((1, base_cases), (0, new_cases))
            for side, table in order:                     # alternate which goes first
                fn, steps = table[label]
                t0 = time.perf_counter()
                fn()
                times[label][side].append((time.perf_counter() - t0) / steps * 1e6)
    print(f"{'case':22} {'new us/step':>12} {'base us/step':>13} {'new/base (median of rounds)':>28}")
    for label, (new, old) in times.items():
        ratio = statistics.median(a / b for a, b in zip(new, old))
        print(f"{label:22} {statistics.median(new):12.2f} {statistics.median(old):13.2f} {ratio:28.3f}")


if __name__ == "__main__":
    main()
