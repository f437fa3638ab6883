"""What several test modules share about the car's firmware: the relaxed watchdogs of the HIL runs that test
something else."""
from __future__ import annotations

from firmware_proto.firmware import FirmwareConfig

# The car in its own process and the loop are scheduled apart: a stall of the loop's process alone (other
# work on a loaded 2-core machine; 40-120 ms seen) trips the car's 20 ms brake watchdog (40 ms at rate scale
# 0.5) and fails the run, as it would on a real car. The tests that are about the closed loop, the process or
# the twin, not the watchdog (the thread tests and the vcan guest test that), relax its times 5x.
RELAXED_WATCHDOGS = FirmwareConfig(brake_timeout_s=0.1, drive_timeout_s=0.2, heartbeat_timeout_s=0.5)

