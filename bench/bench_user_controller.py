"""A user's controller against the built-in compiled law, same run: runs per second.

6 s SUV fishhooks at 50 km/h (plus the 1 s IMU calibration before each), every lane its own noise seed.
Four paths, one law (PID on |LTR|):
  - the built-in `pid-ltr` in the batched compiled kernel (the baseline) and through the single-run SIL;
  - the compiled form, examples/controllers/pid_ltr_compiled.py (a user's @njit update,
    rig.control.interface.CompiledController), inside the batched compiled kernel in the law's place;
  - the plain-Python PID-LTR, examples/controllers/pid_ltr.py, as Python lanes of the batched SIL (plant,
    sensors, estimator and limits compiled; the controller called from Python every tick) and through the
    single-run SIL.
All give the same peaks (tests/rig/control/test_user_controller.py, test_compiled_controller.py). Targets:
plain-Python >= 10 runs/s; compiled (built-in and the compiled form) >= 100 runs/s batched.
Measured at load 1.4-1.5 on 2 cores (default arguments, warm numba cache): built-in 80.9 runs/s, the compiled
form 89.6 runs/s (1.11 of it: the same speed, as a 512-lane batch varies by about 10 % from call to call),
plain-Python 22.3 runs/s (0.28), single runs 1.44 / 1.05 runs/s; the kernel's specialisation for the compiled
form took 6.2 s (once per process). bench/bench_sil_batch.py, run right after, gave the built-in 103.8 runs/s.
Run: .venv/bin/python bench/bench_user_controller.py [--lanes 64] [--compiled-lanes 512] [--single 2]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import sim
from rig.control.loading import load_controller
from rig.studies.sil import run_sil
from rig.studies.sil_batch import Lane, run_lanes

PLAIN_TARGET, COMPILED_TARGET = 10.0, 100.0
EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "controllers" / "pid_ltr.py"
COMPILED_EXAMPLE = EXAMPLE.with_name("pid_ltr_compiled.py")


def _rate(fn, runs: int) -> float:
    t0 = time.perf_counter()
    fn()
    return runs / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=64, help="plain-Python lanes")
    ap.add_argument("--compiled-lanes", type=int, default=512)
    ap.add_argument("--single", type=int, default=2, help="single runs timed per controller")
    args = ap.parse_args()
    load_before = os.getloadavg()[0]
    car = sim.load_preset("suv")
    man = sim.fishhook(car, 50 / 3.6, handwheel_03g_rad=sim.delta_03g(car), duration_s=6.0)
    plain = load_controller(f"{EXAMPLE}:PidLtr")
    t0 = time.perf_counter()
    user = load_controller(f"{COMPILED_EXAMPLE}:PidLtrCompiled")   # compiles its update
    t_load = time.perf_counter() - t0
    compiled_lanes = [Lane(car, man, "pid-ltr", seed=i) for i in range(args.compiled_lanes)]
    user_lanes = [Lane(car, man, user, seed=i) for i in range(args.compiled_lanes)]
    plain_lanes = [Lane(car, man, plain, seed=i) for i in range(args.lanes)]
    run_lanes(compiled_lanes[:2] + plain_lanes[:2], stop_at_two_wheel_lift=False)   # load the compiled kernels
    t0 = time.perf_counter()
    run_lanes(user_lanes[:2], stop_at_two_wheel_lift=False)       # specialise the kernel for the update
    t_kernel = time.perf_counter() - t0
    check = run_lanes([compiled_lanes[0], plain_lanes[0], user_lanes[0]], stop_at_two_wheel_lift=False)
    same = abs(check.metrics(0)["peak_abs_ltr"] - check.metrics(1)["peak_abs_ltr"])
    same_user = abs(check.metrics(0)["peak_abs_ltr"] - check.metrics(2)["peak_abs_ltr"])

    compiled = _rate(lambda: run_lanes(compiled_lanes, stop_at_two_wheel_lift=False), args.compiled_lanes)
    compiled_user = _rate(lambda: run_lanes(user_lanes, stop_at_two_wheel_lift=False), args.compiled_lanes)
    python = _rate(lambda: run_lanes(plain_lanes, stop_at_two_wheel_lift=False), args.lanes)
    single_c = _rate(lambda: [run_sil(car, man, "pid-ltr", seed=i, stop_at_two_wheel_lift=False)
                              for i in range(args.single)], args.single)
    single_p = _rate(lambda: [run_sil(car, man, plain, seed=i, stop_at_two_wheel_lift=False)
                              for i in range(args.single)], args.single)

    print(f"load average {load_before:.2f} before, {os.getloadavg()[0]:.2f} after, on {os.cpu_count()} cores "
          "(other jobs slow every figure)")
    print(f"peak |LTR| against the built-in, same lane: plain-Python differs by {same:.2g}, compiled form by "
          f"{same_user:.2g}")
    print(f"compiled form: loading (its update compiled) {t_load:.1f} s, the kernel specialised for it "
          f"{t_kernel:.1f} s (once per process)")
    print(f"built-in pid-ltr, batched, {args.compiled_lanes} lanes [baseline]: {compiled:.1f} runs/s  "
          f"(target {COMPILED_TARGET:.0f}: {compiled / COMPILED_TARGET:.2f} of it)")
    print(f"compiled-form PID-LTR (a user's @njit update), batched kernel, {args.compiled_lanes} lanes: "
          f"{compiled_user:.1f} runs/s  ({compiled_user / compiled:.3f} of the built-in; target "
          f"{COMPILED_TARGET:.0f}: {compiled_user / COMPILED_TARGET:.2f} of it)")
    print(f"plain-Python PID-LTR, batched Python lanes, {args.lanes} lanes: {python:.1f} runs/s  "
          f"({python / compiled:.3f} of the compiled batch; target {PLAIN_TARGET:.0f}: "
          f"{python / PLAIN_TARGET:.2f} of it)")
    print(f"single-run SIL: compiled {single_c:.2f} runs/s, plain-Python {single_p:.2f} runs/s "
          f"({single_p / single_c:.2f} of it)")


if __name__ == "__main__":
    main()
