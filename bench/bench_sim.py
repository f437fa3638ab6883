"""Speed of the 8-DOF model: single runs, a 1000-variant batch, and CommonRoad's multi-body model.

Prints microseconds per step and the real-time factor of a 10 s fishhook at dt = 1 ms (SUV) and
at the 1/10 car's step, batch throughput in run-steps per second, and the ratio against
CommonRoad's `vehicle_dynamics_mb` with fixed-step RK4 at 1 ms measured in the same run.
Run: .venv/bin/python bench/bench_sim.py [--variants 1000] [--commonroad-seconds 10]
"""
from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np

import sim

TARGET_RT, TARGET_BATCH = 200.0, 2e6


def time_call(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def single_run(params, speed_mps, dt_s, repeat):
    man = sim.fishhook(params, speed_mps, handwheel_03g_rad=0.29, duration_s=10.0 * params.scale.time_ratio)
    res = sim.simulate(params, man, dt_s=dt_s, stop_at_two_wheel_lift=False)   # compile / warm up
    wall = time_call(lambda: sim.simulate(params, man, dt_s=dt_s, stop_at_two_wheel_lift=False), repeat)
    steps = res.data.shape[0]
    return wall, steps, man.duration_s


def variants(base: sim.VehicleParams, n: int, seed: int = 1) -> list[sim.VehicleParams]:
    rng = np.random.default_rng(seed)
    out = []
    for k in rng.uniform(0.85, 1.15, size=(n, 4)):
        s, t, g = base.suspension, base.tire, base.geometry
        out.append(replace(
            base,
            suspension=replace(s, roll_stiffness_front_Nm_per_rad=s.roll_stiffness_front_Nm_per_rad * k[0],
                               roll_damping_front_Nms_per_rad=s.roll_damping_front_Nms_per_rad * k[1]),
            tire=replace(t, cornering_stiffness_front_N_per_rad=t.cornering_stiffness_front_N_per_rad * k[2]),
            geometry=replace(g, sprung_cg_height_m=g.sprung_cg_height_m * (0.95 + 0.05 * k[3]))))
    return out


def batch(base, n, speed_mps):
    cars = variants(base, n)
    man = sim.fishhook(base, speed_mps, handwheel_03g_rad=0.29, duration_s=10.0)
    sim.simulate_batch(cars[:4], man, dt_s=0.001, stop_at_two_wheel_lift=False)   # compile
    t0 = time.perf_counter()
    peaks = sim.simulate_batch(cars, man, dt_s=0.001, stop_at_two_wheel_lift=False)
    wall = time.perf_counter() - t0
    run_steps = sum(round(p["end_time_s"] / 0.001) + 1 for p in peaks)
    return wall, run_steps


def commonroad_run(seconds: float, speed_mps: float):
    """CommonRoad MB model (vehicle 3), fixed-step RK4 at 1 ms, steering rate of a fishhook."""
    from vehiclemodels.init_mb import init_mb
    from vehiclemodels.parameters_vehicle3 import parameters_vehicle3
    from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb

    p = parameters_vehicle3()
    x = np.array(init_mb([0, 0, 0, speed_mps, 0, 0, 0], p), float)
    dt = 0.001
    n = int(round(seconds / dt))
    rate = np.radians(720 / 17)

    def f(xv, u):
        return np.asarray(vehicle_dynamics_mb(xv, u, p), float)

    t0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        steer_rate = -rate if 0.5 <= t < 0.65 else (rate if 0.9 <= t < 1.2 else 0.0)  # SAE signs
        u = [steer_rate, 0.0]
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return time.perf_counter() - t0, n, seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--commonroad-seconds", type=float, default=10.0)
    args = ap.parse_args()
    suv, small = sim.load_preset("suv"), sim.load_preset("scale10")

    cr_wall, cr_steps, cr_sim = commonroad_run(args.commonroad_seconds, 50 / 3.6)
    cr_rt = cr_sim / cr_wall
    print(f"baseline CommonRoad MB (vehicle 3), RK4 dt = 1 ms, {cr_sim:g} s: "
          f"{cr_wall / cr_steps * 1e6:.1f} us/step, real-time factor {cr_rt:.2f}x")

    rows = []
    for label, car, dt in (("suv, dt = 1 ms", suv, 0.001),
                           (f"scale10, dt = {small.integration.max_step_s * 1e3:.3f} ms", small,
                            small.integration.max_step_s)):
        wall, steps, dur = single_run(car, sim.car_speed_mps(car, 50 / 3.6), dt, args.repeat)
        rt = dur / wall
        rows.append(rt)
        print(f"8-DOF single 10 s-equivalent fishhook, {label}: {wall / steps * 1e6:.2f} us/step, "
              f"real-time factor {rt:.0f}x (target {TARGET_RT:.0f}x: {rt / TARGET_RT:.1f} of it; "
              f"{rt / cr_rt:.0f}x CommonRoad MB)")

    wall, run_steps = batch(suv, args.variants, 50 / 3.6)
    rate = run_steps / wall
    per_run_rt = 10.0 / (wall / args.variants)
    print(f"8-DOF batch of {args.variants} variants x 10 s at 1 ms: {wall:.2f} s, {rate / 1e6:.2f} M run-steps/s "
          f"(target {TARGET_BATCH / 1e6:.0f} M: {rate / TARGET_BATCH:.2f} of it; "
          f"{rate / (cr_steps / cr_wall):.0f}x CommonRoad MB's step rate)")
    print(f"  equivalent real-time factor per run in the batch: {per_run_rt:.0f}x")


if __name__ == "__main__":
    main()
