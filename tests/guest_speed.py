"""How fast this machine runs the emulated car right now, and the rate scale and timeouts that follow.

The vcan guest runs under QEMU's TCG: one plant tick of the emulated car costs milliseconds, and a
background process on the host (other work, CI on a developer's machine) slows it further. A test that
picks its rate scale by hand passes on a quiet machine and fails on a busy one (the car falls behind its
clock, drops frames and goes fail-safe). `measure()` times the car's own tick here, under the load of the
moment, and picks the largest rate scale of a ladder at which the car needs at most `car_share` of a CPU
(the rig's loop, the bus and the record writer share the rest); timeouts stretch with the scale and with
the measured time to import the rig's modules in a fresh interpreter.
"""
from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass

LADDER = (0.1, 0.05, 0.04, 0.025, 0.02)  # below 0.02 a 1 s maneuver's run takes minutes in the guest


@dataclass(frozen=True)
class GuestSpeed:
    tick_cost_s: float  # one emulated-car plant tick (firmware, actuators, 8-DOF plant, sensors, frames)
    import_s: float  # a fresh interpreter importing the rig (what `rig run` / `rig emulate` pay at start)
    rate_scale: float

    @property
    def start_timeout_s(self) -> float:
        """How long a child process may take to come up: generous against the measured import time."""
        return max(240.0, 20.0 * self.import_s)

    def scale_at_most(self, limit: float) -> float:
        return min(self.rate_scale, limit)


def measure(car_share: float = 0.2, ticks: int = 200, max_scale: float = 0.1,
            import_s: float | None = None) -> GuestSpeed:
    """Time the emulated car's tick and a fresh import (unless import_s is given: it varies less and costs
    a fresh interpreter; fresh_import_s measures it once per interpreter), pick the rate scale (see the module
    docstring).

    car_share 0.2: with 0.3 the scale measured at a module's start (tick 3.9 ms, load ~5, scale 0.05) was
    too fast for the same guest minutes later at load ~8 (car frames 100-120 ms apart, the approach never
    settled, then a 5 s silence lost the car); quiet, the guest still runs at the 0.1 cap."""
    import sim
    from firmware_proto.emulator import EmulatedCar, EmulatorConfig
    car = EmulatedCar(sim.load_preset("scale10"), EmulatorConfig(initial_speed_mps=4.0))
    car.tick()
    start = time.perf_counter()
    for _ in range(ticks):
        car.tick()
    tick_cost = (time.perf_counter() - start) / ticks
    if import_s is None:
        import_s = fresh_import_s()
    plant_hz = EmulatorConfig().plant_rate_hz
    wanted = car_share / (tick_cost * plant_hz)  # the scale at which the car uses car_share of a CPU
    scale = next((s for s in LADDER if s <= min(wanted, max_scale)), LADDER[-1])
    return GuestSpeed(tick_cost, import_s, scale)


_FIRST_IMPORT_S: list[float] = []


def fresh_import_s() -> float:
    """The time a fresh interpreter takes to import the rig, measured once per interpreter: the first import is the
    slowest (nothing of the venv in the guest's page cache yet), so later tests keep its longer timeouts; each one
    more costs its time again (`import can` and `import numba` alone: 4.6 s and 9.1 s in a quiet guest)."""
    if not _FIRST_IMPORT_S:
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import can, sim, rig.hil.session, rig.cli"], check=True)
        _FIRST_IMPORT_S.append(time.perf_counter() - start)
    return _FIRST_IMPORT_S[0]


def given_up_s(emulate_output: str) -> float:
    """The real time `rig emulate` says its car gave up at its overruns (its last line), 0 if it did not say:
    a starved car's clock falls that far behind the wall, and each of its timeouts takes up to that much
    longer in real time (the car's own time is tick-exact; tests/firmware_proto/test_firmware.py checks it there)."""
    import re
    said = re.findall(r"gave up ([0-9.]+) ms of real time", emulate_output)
    return float(said[-1]) / 1000.0 if said else 0.0
