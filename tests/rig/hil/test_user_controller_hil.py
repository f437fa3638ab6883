"""A plain-Python controller on the rig (`rig run`): a fault or repeated overruns release the brakes, disarm the
car and close the record; torques above the limits are clamped and recorded; its compute time is in the
timing summary. The emulated 1/10 car in a thread on a virtual bus, at the half rate of tests/rig/hil/test_hil_virtual.py.
"""
from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from firmware_proto.codec import CarState
from rig.cli import EXIT_INPUT, main
from rig.control.loading import load_controller
from rig.hil.record import read_trace
import test_hil_virtual
from test_hil_virtual import hil_run

car, fishhook = test_hil_virtual.car, test_hil_virtual.fishhook  # its module-scoped fixtures, shared

# Never brakes, and misbehaves once the estimated roll passes roll_rad (in the fishhook, peak roll 0.06 rad):
# "nan" returns NaN, "raise" raises, "slow" sleeps 1.5 ms a step (3 times its budget, a quarter of the half-rate loop's 2 ms period), "huge" asks
# far above the limits (clamped, the run goes on).
CONTROLLER = """
    import math, time
    from dataclasses import dataclass
    from rig.control.interface import setting, settings

    @dataclass(frozen=True)
    class S:
        roll_rad: float = setting(0.03, 0.0, 1.0)  # misbehaves once the estimated roll exceeds this
        mode: str = "nan"

    class Misbehaves:
        name = "misbehaves"
        def __init__(self, params, config):
            self.s = settings(S, config, "misbehaves settings")
            self.steps = 0
        def reset(self):
            self.steps = 0
        def update(self, est, dt_s):
            self.steps += 1
            if abs(est.roll_rad) >= self.s.roll_rad:
                if self.s.mode == "nan":
                    return (math.nan, 0.0, 0.0, 0.0)
                if self.s.mode == "raise":
                    raise RuntimeError("the model diverged")
                if self.s.mode == "slow":
                    time.sleep(0.0015)
                if self.s.mode == "huge":
                    return (0.0, 1e6, 0.0, 1e6)
            return (0.0, 0.0, 0.0, 0.0)
"""


def _loaded(tmp_path, **settings):
    path = tmp_path / "misbehaves.py"
    path.write_text(textwrap.dedent(CONTROLLER))
    return load_controller(f"{path}:Misbehaves", settings)


@pytest.mark.hil
@pytest.mark.parametrize("mode,says", [("nan", "returned (nan, 0.0, 0.0, 0.0)"),
                                       ("raise", "raised RuntimeError: the model diverged"),
                                       ("slow", "overran its compute budget")])
def test_a_faulting_controller_releases_the_brakes_disarms_and_closes_the_record(tmp_path, car, fishhook, mode,
                                                                                  says):
    loaded = _loaded(tmp_path, mode=mode)
    outcome, worker = hil_run(tmp_path, car, fishhook, controller=loaded)
    result = outcome.result
    assert result.status.startswith("aborted: controller misbehaves") and says in result.status, result.status
    assert not result.ok
    assert worker.car.firmware.state == CarState.DISARMED
    assert worker.car.brakes.torque_Nm.max() == 0.0
    meta = json.loads((outcome.run_dir / "run.json").read_text())
    assert meta["status"] == result.status
    assert meta["config"]["controller_source"]["name"] == "misbehaves"
    assert any(e["event"] == "controller_fault" and says in e["detail"] for e in meta["safety"])
    assert meta["timing"]["controller"]["steps"] >= 100


@pytest.mark.hil
def test_torques_above_the_limits_are_clamped_and_recorded_once_an_episode_and_the_run_completes(tmp_path, car, fishhook):
    loaded = _loaded(tmp_path, mode="huge")
    outcome, _ = hil_run(tmp_path, car, fishhook, controller=loaded)
    result = outcome.result
    assert result.status == "complete", result.status
    clamps = [e for e in result.safety if e["event"] == "controller_torque_clamped"]
    ctrl = result.timing["controller"]
    # one event per episode, not one per clamped step: an episode starts at each step the controller runs with
    # the estimated roll at or past 0.03 rad after one below it (the maneuver and the braked stop after it)
    trace = read_trace(outcome.run_dir / "trace.arrow")
    active = trace.column("controller_active").to_numpy(zero_copy_only=False)
    over = np.abs(trace.column("roll_est_rad").to_numpy()[active]) >= 0.03
    episodes = int(over[0]) + int(np.count_nonzero(over[1:] & ~over[:-1]))
    assert 1 <= len(clamps) == ctrl["clamp_episodes"] == episodes < ctrl["steps"] // 10, (clamps, episodes)
    assert all("asked 1e+06 N·m on wheel rr" in c["detail"] and "clamped" in c["detail"] for c in clamps), clamps
    assert ctrl["compute_s"]["n"] == ctrl["steps"] > 100
    assert ctrl["compute_s"]["p99"] < ctrl["limit_s"]


def test_rig_run_refuses_a_controller_that_fails_its_trial_call_before_anything_is_armed(tmp_path, monkeypatch,
                                                                                         capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.py").write_text(textwrap.dedent(CONTROLLER))
    (tmp_path / "s.toml").write_text("roll_rad = 0.0\nmode = 'nan'\n")
    argv = ["run", "--car", "scale10", "--emulate", "--bus", "virtual:refused", "--controller", "c.py:Misbehaves",
            "--controller-config", "s.toml", "--runs-dir", "runs"]
    assert main(argv) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "misbehaves" in err and "level car at rest" in err, err
    assert not (tmp_path / "runs").exists()
