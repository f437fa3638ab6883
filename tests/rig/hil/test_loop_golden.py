"""The loop's hot path keeps its rules bit for bit: a deterministic closed-loop run (tests/loop_world.py:
the emulated car and the loop on one simulated clock) gives the same frames sent and received, the same
frames.log calls and the same trace, column by column, as the recorded golden.

The golden (tests/loop_golden.json) was recorded from main at 2f8cb6c, before the hot path was made
lean: every later change to the per-tick code must give the same bytes. A change that means
to alter behaviour (a control law, a frame's schedule) re-records it on purpose:
    LOOP_GOLDEN_WRITE=1 .venv/bin/python -m pytest tests/rig/hil/test_loop_golden.py
"""
import json
import os
from pathlib import Path


from loop_world import digest, run_world

GOLDEN = Path(__file__).with_name("loop_golden.json")
SECONDS = 0.5  # of the fishhook, after connect, calibrate, arm and approach (~1000 ticks in all)


def _differences(got: dict, want: dict) -> list[str]:
    return sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))


def test_world_run_gives_the_golden_frames_and_trace(monkeypatch):
    world, sink, result = run_world(monkeypatch, seconds=SECONDS)
    assert result.ok, result.status
    trace = sink.trace()
    assert trace["controller_active"].any() and abs(trace["brake_request_Nm"]).max() > 0  # the law acted
    got = digest(world, sink)
    if os.environ.get("LOOP_GOLDEN_WRITE"):
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    assert not _differences(got, want), f"differs from the golden in {_differences(got, want)}"


def test_golden_catches_a_slightly_wrong_time_step(monkeypatch):
    """The deliberately broken variant: the controller's time step 0.1 % long changes the estimates, the
    brake frames and the trace, and the comparison names them."""
    from rig.hil.loop_control import ControlSide
    original = ControlSide._sample_dt_s
    monkeypatch.setattr(ControlSide, "_sample_dt_s", lambda self, t_ns: original(self, t_ns) * 1.001)
    world, sink, result = run_world(monkeypatch, seconds=SECONDS)
    diff = _differences(digest(world, sink), json.loads(GOLDEN.read_text()))
    assert {"trace.roll_est_rad", "trace.brake_duty_fl", "frames.sent"} <= set(diff)
    assert "trace.tick" not in diff and "trace.phase" not in diff


def test_a_tick_without_a_fresh_sample_has_no_sensor_to_brake_latency_and_is_counted(monkeypatch):
    """A car that misses every 50th sample: that tick's brake frame repeats the last decision, so it has
    no sensor-to-brake latency (NaN, not the sample's age) and the summary counts it as a missed sample."""
    import math
    import numpy as np
    world, sink, result = run_world(monkeypatch, seconds=SECONDS, drop_imu_every=50)
    trace = sink.trace()
    stepped = np.isfinite(trace["roll_est_rad"])
    fresh = trace["sensors_fresh"]
    assert world.dropped > 20 and (stepped & ~fresh).sum() >= world.dropped // 2 - 2
    assert np.isnan(trace["sensor_to_brake_s"][stepped & ~fresh]).all()
    assert np.isfinite(trace["sensor_to_brake_s"][stepped & fresh]).all()
    assert result.timing["samples_missed"] == int(np.isnan(trace["sensor_age_s"]).sum()) >= world.dropped // 2 - 2
    assert result.timing["sensor_to_brake_latency_s"]["max"] < 1e-3 and not math.isnan(
        result.timing["sensor_to_brake_latency_s"]["p99"])


def test_frames_that_arrived_during_the_start_up_collection_are_discarded_not_drained_by_ticks(monkeypatch):
    """The heap freeze before the first deadline takes 30-60 ms here; the car's frames of that time belong
    to no tick. Drained by the first ticks (64 a tick) they overran the run's first ticks."""
    world, sink, result = run_world(monkeypatch, seconds=0.05, freeze_ns=50_000_000)
    trace = sink.trace()
    assert world.loop.rx.discarded_before_start >= 100  # ~2.4 frames a ms for 50 ms
    assert trace["rx_frames"][:20].max() <= 8
