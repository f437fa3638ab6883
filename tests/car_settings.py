"""What several test modules share about the car's firmware: the relaxed watchdogs of the HIL runs that test
something else, and the error score's bound on a replayed cycle of BRAKE_CMD."""
from __future__ import annotations

from firmware_proto.firmware import FirmwareConfig

# The car in its own process and the loop are scheduled apart: a stall of the loop's process alone (other
# work on a loaded 2-core machine; 40-120 ms seen) trips the car's 20 ms brake watchdog (40 ms at rate scale
# 0.5) and fails the run, as it would on a real car. The tests that are about the closed loop, the process or
# the twin, not the watchdog (the thread tests and the vcan guest test that), relax its times 5x.
RELAXED_WATCHDOGS = FirmwareConfig(brake_timeout_s=0.1, drive_timeout_s=0.2, heartbeat_timeout_s=0.5)


def replay_passes_frames(cycle: int, config: FirmwareConfig = FirmwareConfig()) -> float:
    """Frames of a replayed `cycle` (one error per pass, not a multiple of 16) that take the error score from 0
    past its limit: each pass adds D for its one error and drains cycle - 1, so more than B * D takes
    B * D / (D - cycle + 1) passes of `cycle` frames. Callers add where the replay starts and when it is seen."""
    d, b = config.error_leak_frames, config.error_leak_budget
    return b * d * cycle / (d - cycle + 1)
