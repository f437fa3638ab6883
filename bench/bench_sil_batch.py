"""Closed-loop SIL throughput: batched lanes (rig.studies.sil_batch) against the single-run SIL, same run.

6 s SUV fishhooks at 50 km/h with PID-LTR (plus the 1 s IMU calibration before each), every lane its own
noise seed. Prints runs per second of the single-run SIL (rig.studies.sil.run_sil, the baseline), of the batch,
and of the open-loop plant batch (sim.simulate_batch, no sensors or controller) for scale.
Run: .venv/bin/python bench/bench_sil_batch.py [--lanes 512] [--single 3]
"""
from __future__ import annotations

import argparse
import os
import time

import sim
from rig.studies.sil import run_sil
from rig.studies.sil_batch import Lane, run_lanes

TARGET_RUNS_PER_S = 100.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=512)
    ap.add_argument("--single", type=int, default=3, help="single runs timed for the baseline")
    ap.add_argument("--controller", default="pid-ltr")
    args = ap.parse_args()
    car = sim.load_preset("suv")
    man = sim.fishhook(car, 50 / 3.6, handwheel_03g_rad=sim.delta_03g(car), duration_s=6.0)
    lanes = [Lane(car, man, args.controller, seed=i) for i in range(args.lanes)]
    run_lanes(lanes[:2], stop_at_two_wheel_lift=False)           # load the compiled kernels
    run_sil(car, man, args.controller, seed=0, stop_at_two_wheel_lift=False)
    sim.simulate_batch([car] * 2, man, stop_at_two_wheel_lift=False)

    t0 = time.perf_counter()
    for i in range(args.single):
        run_sil(car, man, args.controller, seed=i, stop_at_two_wheel_lift=False)
    single = args.single / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    run_lanes(lanes, stop_at_two_wheel_lift=False)
    batch = args.lanes / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    sim.simulate_batch([car] * args.lanes, man, stop_at_two_wheel_lift=False)
    plant = args.lanes / (time.perf_counter() - t0)

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (other jobs slow every figure)")
    print(f"single-run SIL (run_sil, {args.controller}) [baseline]: {single:.2f} runs/s")
    print(f"batched SIL, {args.lanes} lanes:                 {batch:.1f} runs/s  ({batch / single:.0f}x the single "
          f"run; target {TARGET_RUNS_PER_S:.0f} runs/s: {batch / TARGET_RUNS_PER_S:.2f} of it)")
    print(f"open-loop plant batch (sim.simulate_batch):  {plant:.1f} runs/s  (the batched SIL runs at "
          f"{batch / plant:.2f} of the bare plant's rate)")


if __name__ == "__main__":
    main()
