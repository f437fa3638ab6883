"""Per-call cost of the controller pieces at the 1 kHz loop, against the reference Mamdani (the baseline).

Run: .venv/bin/python bench/bench_controllers.py   (prints microseconds per call and the ratio)
"""
from __future__ import annotations

import time

import numpy as np

import sim
from rig.control.allocation import BrakeAllocator, BrakeRequest
from rig.control.config import load_config
from rig.control.controller import RolloverController
from rig.control.fuzzy import FuzzySurface, mamdani
from rig.control.pid import Pid
from rig.control.estimation import Estimator
from firmware_proto.sensors import Sensors
from rig.control.sensors import REFERENCE_SENSORS
from rig.studies.sil import sense


def per_call_us(fn, calls: int) -> float:
    """Best of 5 repeats of `calls` calls, in microseconds per call."""
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e6


def main() -> None:
    params = sim.load_preset("suv")
    config = load_config()
    model = sim.Model(params)
    y = model.outputs(model.initial_state(13.9), sim.Inputs(steer_rad=0.05))
    frame = sense(Sensors(REFERENCE_SENSORS), 0.0, y)
    surface = FuzzySurface(config.fuzzy.surface_points)
    pid = Pid(config.pid_ltr)
    estimator = Estimator(params, config.estimator)
    estimate = estimator.update(frame, 1e-3)
    allocator = BrakeAllocator(params.brake, config.allocation)
    controllers = {law: RolloverController(params, law, config) for law in ("pid-ltr", "fuzzy")}
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(1000, 2)).tolist()
    it = iter(range(10 ** 9))

    def point():
        return pts[next(it) % 1000]

    baseline = per_call_us(lambda: mamdani(*point()), 300)
    rows = [
        ("Mamdani reference (numpy, 401-point centroid) [baseline]", baseline),
        ("fuzzy surface lookup (81x81 bilinear)", per_call_us(lambda: surface(*point()), 100_000)),
        ("PID update", per_call_us(lambda: pid.update(0.6, 1e-3), 100_000)),
        ("estimator update (one sensor frame)", per_call_us(lambda: estimator.update(frame, 1e-3), 5_000)),
        ("allocation + PWM duty", per_call_us(lambda: allocator.command(BrakeRequest(1500.0, 1),
                                                                        estimate.slip_ratio), 5_000)),
    ]
    rows += [(f"whole controller step ({law})", per_call_us(lambda c=c: c.step(frame, 1e-3), 5_000))
             for law, c in controllers.items()]
    width = max(len(name) for name, _ in rows)
    print(f"{'piece':<{width}}  {'us/call':>9}  {'x baseline':>10}  {'share of 1 ms':>13}")
    for name, us in rows:
        print(f"{name:<{width}}  {us:9.2f}  {us / baseline:10.4f}  {us / 10:12.2f}%")


if __name__ == "__main__":
    main()
