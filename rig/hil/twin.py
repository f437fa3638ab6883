"""The model's twin: the rig's model car run in lockstep with a run, on the run's measured inputs.

While a run records, the record writer process (rig.hil.record.BatchWriter) hands each ~100 ms trace batch
to a `Twin` after it has written the batch to trace.arrow and Rerun. From the maneuver's first tick
(t_s = 0) the twin advances the 8-DOF model (sim.InputRun) over the new part of the model's uniform
grid (its max_step_s), driven by the measured road-wheel angle (steer_meas_rad, linear between ticks),
the commanded brake duties through the car's PWM map (held between ticks, through the model's brake
actuator) and the entry speed from the first tick's wheel speeds. Those rules are validation.inputs,
the re-simulation's own, and sim.InputRun is what sim.simulate_inputs runs: so the twin's series are
`validation.resim.resimulate_inputs` of the trace, bit for bit (tests/rig/hil/test_twin.py reads them back from
run.rrd). The twin never runs in the loop's interpreter.

The writer runs the twin only when no trace batch is waiting; a twin more than `BACKLOG_BATCHES`
behind is stopped for the rest of the run (status "dropped", with the time and the reason in run.json's
"twin"), so a slow twin costs twin samples, never trace rows. Measured here (scale10, 0.316 ms step,
3162 model steps per second of run; run.json twin.compute_s against twin.model_s): a 1 s fishhook 20 ms of
writer time (50x faster than real time, 2.9 ms at most per 100 ms batch); a 5.8 s steady turn of
bench_loop.py at load 5 on 2 cores 0.14 s (41x, 21 ms at most per batch), its backlog never past 1 batch.
"""
from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

import sim
from runformat.run import TwinStatus
from validation.inputs import brake_torque_on, entry_speed_mps, fill_forward, grid_between, steer_on

WHEELS = sim.WHEELS
BACKLOG_BATCHES = 30  # ~3 s of trace batches: a twin further behind than this is dropped
INPUT_COLUMNS = ("t_s", "t_mono_s", "steer_meas_rad", *(f"brake_duty_{w}" for w in WHEELS),
                 *(f"wheel_speed_{w}_radps" for w in WHEELS))


@dataclass(frozen=True)
class TwinStep:
    """The twin's samples of one batch: grid times (s since the maneuver's t = 0) and its series."""

    t_s: np.ndarray
    t_mono_s: np.ndarray  # the same instants on the run's monotonic axis (seconds since its origin)
    result: sim.Result  # the model's records on t_s (sim.SIGNALS by name)
    ltr_est: np.ndarray  # sim.ltr_estimate of a_y and roll, the rig estimator's definition

    def __len__(self) -> int:
        return int(self.t_s.size)


class Twin:
    """The model car advanced batch by batch on the inputs a run's trace records."""

    def __init__(self, params: sim.VehicleParams):
        self.params = params
        self.dt_s = params.integration.max_step_s
        self.status = TwinStatus.WAITING
        self.reason = ""
        self.run: sim.InputRun | None = None
        self.t_start_s: float | None = None
        self.t0_mono_s: float | None = None  # t_mono_s of the maneuver's t = 0
        self.speed0_mps: float | None = None
        self.t_end_s: float | None = None
        self.dropped_at_s: float | None = None
        self.compute_s = 0.0
        self.batches = 0
        self.max_batch_s = 0.0
        self._carry: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # last tick: t, steer, torque

    @property
    def samples(self) -> int:
        return self.run.steps if self.run is not None else 0

    def warm_up(self) -> None:
        """Load the model's compiled kernels (a throwaway run of two steps)."""
        sim.InputRun(self.params, 1.0).advance(np.zeros(2), np.zeros((2, 4)))

    def feed(self, columns: Mapping[str, np.ndarray]) -> TwinStep | None:
        """Advance over the batch's ticks of the maneuver (t_s finite); None if no new grid sample is due."""
        if self.status not in (TwinStatus.WAITING, TwinStatus.RUNNING):
            return None
        started = time.perf_counter()
        try:
            return self._feed(columns)
        except Exception as exc:  # a model failure ends the twin, never the record
            self.status, self.reason = TwinStatus.FAILED, f"{type(exc).__name__}: {exc}"
            return None
        finally:
            spent = time.perf_counter() - started
            self.compute_s += spent
            self.max_batch_s = max(self.max_batch_s, spent)
            self.batches += 1

    def _feed(self, columns: Mapping[str, np.ndarray]) -> TwinStep | None:
        t = np.asarray(columns["t_s"], dtype=np.float64)
        sel = np.isfinite(t)
        if not sel.any():
            return None
        t = t[sel]
        steer = np.asarray(columns["steer_meas_rad"], dtype=np.float64)[sel]
        duty = np.stack([np.asarray(columns[f"brake_duty_{w}"], dtype=np.float64)[sel] for w in WHEELS], axis=1)
        torque = self.params.brake.duty_to_torque_Nm(duty)
        if self.run is None:
            wheels = np.array([columns[f"wheel_speed_{w}_radps"][sel][0] for w in WHEELS], dtype=np.float64)
            self.speed0_mps = entry_speed_mps(self.params, wheels)
            if not np.isfinite(self.speed0_mps):
                raise ValueError(f"no wheel speeds at the maneuver's first tick (t_s {t[0]:g})")
            self.t_start_s = float(t[0])
            self.t0_mono_s = float(np.asarray(columns["t_mono_s"])[sel][0] - t[0])
            self.run = sim.InputRun(self.params, self.speed0_mps, self.dt_s, t0_s=self.t_start_s)
            self.status = TwinStatus.RUNNING
            steer = fill_forward(steer)
        else:
            ct, cs, cq = self._carry
            t, torque = np.concatenate([ct, t]), np.concatenate([cq, torque])
            steer = fill_forward(np.concatenate([cs, steer]))
        self._carry = (t[-1:], steer[-1:], torque[-1:])
        self.t_end_s = float(t[-1])
        grid = grid_between(self.t_start_s, self.t_end_s, self.dt_s, first=self.run.steps)
        if grid.size == 0:
            return None
        rec, pk = self.run.advance(steer_on(grid, t, steer), brake_torque_on(grid, t, torque))
        res = sim.Result(self.params, None, self.dt_s, rec, pk)
        return TwinStep(grid, grid + self.t0_mono_s, res, sim.ltr_estimate(self.params, res["ay_mps2"],
                                                                          res["roll_rad"]))

    def drop(self, reason: str) -> None:
        """Stop the twin for the rest of the run (it fell behind); the trace goes on."""
        if self.status in (TwinStatus.WAITING, TwinStatus.RUNNING):
            self.status, self.reason = TwinStatus.DROPPED, reason
            self.dropped_at_s = self.t_end_s

    def finish(self) -> None:
        if self.status == TwinStatus.RUNNING:
            self.status = TwinStatus.COMPLETE

    def summary(self) -> dict:
        """run.json's "twin" (runformat.run.TwinRecord's fields)."""
        model_s = self.samples * self.dt_s
        return {"status": self.status, "model": self.params.name, "dt_s": self.dt_s, "t_start_s": self.t_start_s,
                "t_end_s": self.t_end_s, "speed0_mps": self.speed0_mps, "samples": self.samples,
                "model_s": model_s, "compute_s": self.compute_s, "max_batch_compute_s": self.max_batch_s,
                "batches": self.batches, "dropped_at_s": self.dropped_at_s, "reason": self.reason}


def twin_columns(columns: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The columns a twin reads from a trace batch (what the writer keeps while the twin waits its turn)."""
    return {name: columns[name] for name in INPUT_COLUMNS}
