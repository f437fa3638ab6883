"""Where one tick of the rig's loop spends its time: a per-stage profile of the hot path.

Runs the loop at 1 kHz against the light firmware car (bench_loop.FirmwareCarProcess: another process
on a python-can `serial` pty link, as bench_loop.py --car firmware) with each stage wrapped by a monotonic-clock timer, and prints per stage: calls per tick and the
mean, p50 and p99 time per tick, next to the loop's own compute time (wake to the last command sent)
measured in the same run without the wrappers as the baseline. The wrappers add ~0.3 us a call.

    .venv/bin/python bench/bench_tick.py --seconds 5
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import sim  # noqa: E402
from bench_loop import FirmwareCarProcess  # noqa: E402
from rig.hil import loop as loop_mod, session  # noqa: E402
from rig.hil.busconfig import BusConfig  # noqa: E402
from rig.hil.scheduler import RealtimeRequest  # noqa: E402


class StageClock:
    """Per-tick sums of the time spent in wrapped callables."""

    def __init__(self):
        self.current = defaultdict(int)
        self.calls = defaultdict(int)
        self.ticks: list[dict[str, int]] = []

    def wrap(self, name, fn):
        clock, cur, calls = time.perf_counter_ns, self.current, self.calls

        def timed(*a, **kw):
            t = clock()
            try:
                return fn(*a, **kw)
            finally:
                cur[name] += clock() - t
                calls[name] += 1
        return timed

    def end_tick(self):
        self.ticks.append(dict(self.current))
        self.current.clear()


class _TimedWriter:
    def __init__(self, writer, write):
        self.signals, self.write = writer.signals, write


def instrument(loop: loop_mod.RigLoop, clock: StageClock) -> None:
    """Wrap the stages of one RigLoop instance (and its parts) in timers."""
    checker = loop.rx.rx
    parts = {
        "rx.check (decode + E2E)": (checker, "check"),
        "rx.valid": (checker, "valid"),
        "controller.step": (loop.controller, "step"),
        "bus.send": (loop.tx, "_send_frame"),
        "frames.log line (rx)": (loop.rx, "_log"),
        "frames.log line (tx)": (loop.tx, "_log"),
        "drain (all of it)": (loop.rx, "drain"),
        "sensor frame": (loop.rx, "sensor_frame"),
        "trace row": (loop, "_record"),
        "safety": (loop, "_safety"),
        "take_tick (lone-gyro step)": (loop.control, "take_tick"),
    }
    for name, (obj, attr) in parts.items():
        if getattr(obj, attr, None) is not None:
            setattr(obj, attr, clock.wrap(name, getattr(obj, attr)))
    for frame, writer in list(loop.tx.writers.items()):  # FrameWriter has __slots__: a timed stand-in
        loop.tx.writers[frame] = _TimedWriter(writer, clock.wrap("tx encode", writer.write))
    tick = loop._tick

    def timed_tick(program, deadlines):
        if not hasattr(program, "_timed"):
            program.plan = clock.wrap("program.plan", program.plan)
            if getattr(program, "driver", None) is not None:
                program.driver.update = clock.wrap("  plan: maneuver driver", program.driver.update)
            if getattr(program, "hold", None) is not None:
                program.hold.update = clock.wrap("  plan: speed hold", program.hold.update)
            program._timed = True
        clock.current.clear()
        plan = tick(program, deadlines)
        clock.end_tick()
        return plan
    loop._tick = timed_tick


def run(seconds: float, profile: bool) -> tuple[dict, StageClock | None]:
    params = sim.load_preset("scale10")
    speed = sim.car_speed_mps(params, 50 / 3.6)
    rt = RealtimeRequest(priority=50 if os.geteuid() == 0 else 0)
    spec = session.RunSpec(bus=BusConfig(interface="serial", channel="/dev/ptmx"), car=params, maneuver=sim.steady_turn(params, speed, 0.03, seconds),
                           controller="pid-ltr", loop=loop_mod.LoopConfig(realtime=rt),
                           runs_dir=Path(tempfile.mkdtemp(prefix="bench_tick_")))
    clock = StageClock() if profile else None
    original = loop_mod.RigLoop.__init__

    def init(self, *a, **kw):
        original(self, *a, **kw)
        if clock is not None:
            instrument(self, clock)
    loop_mod.RigLoop.__init__ = init
    try:
        with FirmwareCarProcess(params, speed, 1.0, rt) as car:
            outcome = session.run(spec, bus=car.bus)
    finally:
        loop_mod.RigLoop.__init__ = original
    return outcome.result.timing, clock


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=5.0)
    args = p.parse_args()
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    base, _ = run(args.seconds, profile=False)
    timing, clock = run(args.seconds, profile=True)
    ticks = clock.ticks[len(clock.ticks) // 5:]  # the maneuver's steady part, not connect/calibrate
    names = sorted({k for t in ticks for k in t}, key=lambda k: -np.mean([t.get(k, 0) for t in ticks]))
    n = len(ticks)
    print(f"one tick at 1 kHz, {n} ticks profiled; loop compute (wake to last command frame), no wrappers: "
          f"p50 {base['compute_s']['p50'] * 1e6:.1f} us, p99 {base['compute_s']['p99'] * 1e6:.1f} us; "
          f"with wrappers p50 {timing['compute_s']['p50'] * 1e6:.1f} us")
    print(f"  {'stage':28s} {'calls/tick':>10s} {'mean us':>8s} {'p50 us':>8s} {'p99 us':>8s}")
    for k in names:
        v = np.array([t.get(k, 0) for t in ticks]) * 1e-3
        print(f"  {k:28s} {clock.calls[k] / len(clock.ticks):10.2f} {v.mean():8.1f} {np.percentile(v, 50):8.1f} "
              f"{np.percentile(v, 99):8.1f}")
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
