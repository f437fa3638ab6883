"""The trace row's cost per tick: filled by column name (rig.hil.loop.RigLoop._record, runformat.trace_schema.
TraceRowSlots) against the positional tuple it replaced (`record_positional` below, the old method), same run.

Each run is the deterministic closed loop of tests/loop_world.py (the emulated car and the loop on one
simulated clock: the same ticks, frames and trace every time) with the two row builders alternating tick
by tick (which takes the even ticks alternates run by run), so both meet the same phases and the same
load; every tick (`RigLoop._tick`: drain, which here also steps the emulated car, controller, commands,
trace row) and every row (`_record`) is timed with the real monotonic clock. Printed: each builder's median
per tick and per row over all runs, and the median of the run-by-run ratios by name / positional. The mixed
trace must be the bytes of an all by-name run (checked).

    .venv/bin/python bench/bench_trace_row.py [--rounds 4] [--seconds 0.5]
"""
from __future__ import annotations

import argparse
import hashlib
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from loop_world import run_world  # noqa: E402
from rig.hil import loop as loop_mod  # noqa: E402
from runformat.trace_schema import PHASE_CODES  # noqa: E402

_ZERO4 = (0.0,) * 4
_NAN3, _NAN4, _NAN6 = (math.nan,) * 3, (math.nan,) * 4, (math.nan,) * 6
_PHASE = PHASE_CODES["phase"]
_MANEUVER_PHASE = PHASE_CODES["maneuver_phase"]


def record_positional(self, t) -> None:
    """The baseline: RigLoop._record as it was, a positional tuple in TraceRow's field order (kept in step with
    the schema by hand)."""
    deadline, wake, end, plan, active = t.deadline_ns, t.wake_ns, t.end_ns, t.plan, t.active
    step = self.control.last_step
    rx = self.rx
    v = rx.values
    gyr, acc, whl, steer = v.get("IMU_GYRO"), v.get("IMU_ACCEL"), v.get("WHEEL_SPEED"), v.get("STEER_MEAS")
    if step is not None:
        est, req = step.estimate, step.request
        estimate = (est.roll_rad, est.roll_rate_radps, est.yaw_rate_radps, est.ay_mps2, est.speed_mps, est.ltr)
        request = req.torque_Nm * req.side if active else 0.0
        torque = tuple(step.command.torque_Nm.tolist()) if active else _ZERO4
        # the latency of a brake frame that carries a new decision: on a tick without a fresh sample (the
        # car sent none in time) the frame repeats the last one, and its age is the car's lateness, which
        # sensors_fresh and sensor_age_s record (rig.hil.timing: samples_missed)
        latency = (t.sent.brake_ns - self.control.last_step_imu_ns) * 1e-9 if t.freshness.fresh else math.nan
    else:
        estimate, request, torque, latency = _NAN6, 0.0, _ZERO4, math.nan
    frames, rejected = rx.take_counts()
    car_state = rx.car_state
    fresh = t.freshness
    self.buffer.append((  # TraceRow's fields, in order
        self.tick, math.nan if self.t0_ns is None else (deadline - self.t0_ns) * 1e-9,
        (deadline - self.clock0_ns) * 1e-9, (wake - deadline) * 1e-9, (end - wake) * 1e-9,
        end > deadline + self.period_ns, self._skipped_now, fresh.age_s, latency,
        _PHASE[plan.phase], _MANEUVER_PHASE.get(plan.maneuver_phase, 0),
        -1 if car_state is None else int(car_state), t.valid, fresh.fresh, active, t.released,
        min(frames, 32767), min(rejected, 32767))
        + (tuple(gyr.values()) if gyr is not None else _NAN3)  # gyro_x, _y, _z
        + (tuple(acc.values())[:3] if acc is not None else _NAN3)  # accel_x, _y, _z (not the challenge)
        + (tuple(whl.values()) if whl is not None else _NAN4)  # wheel_speed_fl .. _rr
        + (steer["steer_angle_rad"] if steer is not None else math.nan,)
        + estimate + (request,) + torque + t.sent.duty
        + (plan.steer_rad, plan.throttle, plan.speed_target_mps))
    if self.buffer.full:
        self._queue_batch()


BUILDERS = ("positional", "by name")


def one_run(seconds: float, parity: int | None) -> tuple[dict[str, dict[str, list[int]]], str]:
    """One world run; per builder the per-call times in ns of _tick and _record, and a digest of the trace.

    parity None: every tick by name (the reference trace). 0 or 1: the builders alternate tick by tick, the
    positional one on ticks whose number has that parity, so both see the same phases, frames and load."""
    times = {b: {"tick": [], "row": []} for b in BUILDERS}
    clock = time.perf_counter_ns
    by_name, tick = loop_mod.RigLoop._record, loop_mod.RigLoop._tick

    def which(loop) -> str:
        return "by name" if parity is None or loop.tick % 2 != parity else "positional"

    def record(self, t):
        b = which(self)
        fn = record_positional if b == "positional" else by_name
        t0 = clock()
        fn(self, t)
        times[b]["row"].append(clock() - t0)

    def timed_tick(self, program, deadlines):
        b = which(self)
        t0 = clock()
        try:
            return tick(self, program, deadlines)
        finally:
            times[b]["tick"].append(clock() - t0)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop_mod.RigLoop, "_record", record)
        mp.setattr(loop_mod.RigLoop, "_tick", timed_tick)
        _, sink, result = run_world(mp, seconds=seconds)
    assert result.ok, result.status
    trace = sink.trace()
    h = hashlib.sha256()
    for name in sorted(trace):
        h.update(name.encode() + np.ascontiguousarray(trace[name]).tobytes())
    return times, h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=0.5, help="of the fishhook, after connect .. approach")
    args = ap.parse_args()
    _, reference = one_run(args.seconds, None)  # also compiles or loads the kernels
    per = {b: {"tick": [], "row": []} for b in BUILDERS}
    ratios: dict[str, list[float]] = {"tick": [], "row": []}
    for r in range(args.rounds):
        times, digest = one_run(args.seconds, r % 2)
        if digest != reference:
            raise SystemExit("the positional and the by-name rows gave different traces")
        for k in ratios:
            ratios[k].append(statistics.median(times["by name"][k]) / statistics.median(times["positional"][k]))
        for b in BUILDERS:
            for k, v in times[b].items():
                per[b][k].extend(v)
    print(f"{args.rounds} runs of {len(per['by name']['tick']) * 2 // args.rounds} ticks, the builders alternating "
          "tick by tick; the trace identical to an all by-name run's")
    for b in BUILDERS:
        print(f"  {b:10s}  tick p50 {statistics.median(per[b]['tick']) / 1e3:7.2f} us   "
              f"row p50 {statistics.median(per[b]['row']) / 1e3:6.2f} us")
    print(f"  by name / positional: tick {statistics.median(ratios['tick']):.3f} "
          f"(runs {min(ratios['tick']):.3f}..{max(ratios['tick']):.3f}), "
          f"row {statistics.median(ratios['row']):.3f} (runs {min(ratios['row']):.3f}..{max(ratios['row']):.3f})")


if __name__ == "__main__":
    main()
