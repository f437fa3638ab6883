"""Controllers of the compiled form (rig.control.interface.CompiledController): one @njit update run by the
plain path (run_sil, through the mixin's update) and inside the batched SIL's compiled kernel.

The differential tests tie the batched kernel's lane to run_sil's plain path on the same variant and seed,
and the compiled PID-LTR example to the built-in pid-ltr; a deliberately broken kernel (no limit_wheels)
shows the first would catch a batch that skipped the safety half of allocation.
"""
from __future__ import annotations

import math
import pickle
import textwrap
import types
from pathlib import Path

import pytest
from numba import njit

import sim
from rig.control.interface import ControllerFault
from rig.control.loading import ControllerLoadError, load_controller
from rig.studies import sil_batch
from rig.studies.sil import run_sil
from rig.studies.sil_batch import Lane, run_lanes
from repo_paths import REPO
from same_peaks import assert_same_peaks

EXAMPLE = REPO / "examples" / "controllers" / "pid_ltr_compiled.py"
SUV = sim.load_preset("suv")


def _fishhook(kph, duration_s):
    return sim.fishhook(SUV, kph / 3.6, handwheel_03g_rad=sim.delta_03g(SUV), duration_s=duration_s)


def _write(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / name
    path.write_text(HEADER + textwrap.dedent(body))
    return path


HEADER = """
import math
import numpy as np
from numba import njit
from rig.control.interface import CE_LTR, CompiledController
"""

# asks torque_Nm on every wheel; from tick `after` on, `bad` instead on the front left
ASKS = """
@njit
def asks(params, state, est, dt_s, torque_out):
    state[0] += 1.0
    for w in range(4):
        torque_out[w] = params[0]
    if state[0] > params[1]:
        torque_out[0] = params[2]
        if params[3] > 0.0:
            torque_out[0] = 1.0 / (params[1] - params[1])   # ZeroDivisionError (numba's Python error model)

class Asks(CompiledController):
    name = "asks-compiled"
    compiled_update = asks
    def __init__(self, params, config):
        config = config or {}
        self.p = np.array([config.get("torque_Nm", 0.0), config.get("after", 1e12), config.get("bad", 0.0),
                           config.get("divide", 0.0)])
    def packed_params(self):
        return self.p
    def initial_state(self):
        return np.zeros(1)
"""


@pytest.mark.slow  # the batched kernel is specialised for the update: ~10 s a process
def test_the_compiled_pid_example_gives_the_builtin_pid_ltr_peaks_in_the_kernel_and_in_run_sil(tmp_path):
    maneuver = _fishhook(55.0, 2.0)
    compiled = load_controller(f"{EXAMPLE}:PidLtrCompiled")
    other = load_controller(f"{_write(tmp_path, 'asks.py', ASKS)}:Asks", {"torque_Nm": 300.0})
    assert sil_batch.compiled_update(compiled) is not None
    batch = run_lanes([Lane(SUV, maneuver, "pid-ltr", seed=3), Lane(SUV, maneuver, compiled, seed=3),
                       Lane(SUV, maneuver, "none", seed=3), Lane(SUV, maneuver, other, seed=4)],
                      stop_at_two_wheel_lift=False, block_ticks=97)
    # two compiled controllers in one batch: each group in its own kernel, each lane its own run
    assert_same_peaks(batch.metrics(3), run_sil(SUV, maneuver, other, seed=4, stop_at_two_wheel_lift=False).metrics())
    single = run_sil(SUV, maneuver, compiled, seed=3, stop_at_two_wheel_lift=False)
    assert single.controller == "pid-ltr-compiled"
    builtin = batch.metrics(0)
    assert builtin["peak_brake_torque_Nm"] > 0.0          # the law brakes: the comparison has teeth
    assert_same_peaks(batch.metrics(1), builtin)                       # the kernel's lane == the built-in law
    assert_same_peaks(single.metrics(), batch.metrics(1))              # == its plain path (the mixin's update)
    assert batch.metrics(2)["peak_abs_ltr"] > builtin["peak_abs_ltr"] + 0.02   # none differs: not a copied lane


def _no_limits_kernel():
    """_compiled_block with limit_wheels replaced by a pass-through (the asked torque as the duty's fraction)."""
    from rig.control.allocation import AP_TMAX

    @njit
    def no_limits(A, asked, slip, torque, duty):
        for i in range(4):
            torque[i] = asked[i]
            duty[i] = min(max(asked[i] / A[AP_TMAX + i], 0.0), 1.0)

    fn = sil_batch._compiled_block.py_func
    scope = dict(fn.__globals__, limit_wheels=no_limits)
    return njit(parallel=True)(types.FunctionType(fn.__code__, scope, fn.__name__, fn.__defaults__,
                                                  fn.__closure__))


@pytest.mark.slow  # the batched kernel is specialised for the update: ~10 s a process
def test_the_kernel_applies_the_cars_limits_and_the_slip_limiter_as_run_sil_does(tmp_path, monkeypatch):
    """Full braking asked on every wheel: the slip limiter derates it. A kernel without limit_wheels (a
    deliberately broken variant) no longer gives run_sil's numbers."""
    spec = f"{_write(tmp_path, 'asks.py', ASKS)}:Asks"
    loaded = load_controller(spec, {"torque_Nm": 1.0e6})
    maneuver = _fishhook(50.0, 1.0)
    single = run_sil(SUV, maneuver, loaded, seed=2, stop_at_two_wheel_lift=False).metrics()
    lane = run_lanes([Lane(SUV, maneuver, loaded, seed=2)], stop_at_two_wheel_lift=False).metrics(0)
    assert_same_peaks(lane, single)
    assert lane["peak_brake_torque_Nm"] <= max(SUV.brake.torque_max_Nm) + 1e-9
    monkeypatch.setattr(sil_batch, "_compiled_block", _no_limits_kernel())
    broken = run_lanes([Lane(SUV, maneuver, loaded, seed=2)], stop_at_two_wheel_lift=False).metrics(0)
    with pytest.raises(AssertionError):   # full torque whatever the slip: the run differs
        assert_same_peaks(broken, single)


@pytest.mark.slow  # the batched kernel is specialised for the update: ~10 s a process
@pytest.mark.parametrize("bad,says", [(math.nan, "finite"), (-5.0, ">= 0"), (math.inf, "finite")])
def test_a_compiled_update_asking_a_bad_torque_is_a_fault_naming_it_the_lane_and_the_tick(bad, says, tmp_path):
    loaded = load_controller(f"{_write(tmp_path, 'asks.py', ASKS)}:Asks", {"after": 500.0, "bad": bad})
    maneuver = _fishhook(50.0, 1.0)
    with pytest.raises(ControllerFault) as err:
        run_lanes([Lane(SUV, maneuver, "none"), Lane(SUV, maneuver, loaded, seed=1)], stop_at_two_wheel_lift=False,
                  block_ticks=256)
    text = str(err.value)
    assert "controller asks-compiled returned" in text and says in text and "\n" not in text
    n_cal = round(sil_batch.CALIBRATION_FULL_SCALE_S * SUV.scale.time_ratio * 1000.0)
    assert f"(lane 1, tick {n_cal + 500})" in text   # the batch's lane 1; its 501st controller tick
    with pytest.raises(ControllerFault, match="controller asks-compiled returned"):
        run_sil(SUV, maneuver, loaded)


@pytest.mark.slow  # the batched kernel is specialised for the update: ~10 s a process
def test_an_exception_in_a_compiled_update_is_a_fault_naming_the_controller(tmp_path):
    loaded = load_controller(f"{_write(tmp_path, 'asks.py', ASKS)}:Asks", {"after": 300.0, "divide": 1.0})
    maneuver = _fishhook(50.0, 1.0)
    with pytest.raises(ControllerFault) as err:
        run_lanes([Lane(SUV, maneuver, loaded, seed=1)], stop_at_two_wheel_lift=False)
    text = str(err.value)
    n_cal = round(sil_batch.CALIBRATION_FULL_SCALE_S * SUV.scale.time_ratio * 1000.0)
    assert f"controller asks-compiled raised an exception in its compiled update (lane 0, tick {n_cal + 300})" in text
    assert "\n" not in text
    with pytest.raises(ControllerFault, match="controller asks-compiled raised ZeroDivisionError"):
        run_sil(SUV, maneuver, loaded)


WRONG = {
    "not njit": ("def asks(params, state, est, dt_s, torque_out):\n    pass\n", "is function"),
    "four arguments": ("@njit\ndef asks(params, state, est, torque_out):\n    pass\n",
                       "takes (params, state, est, torque_out)"),
    "est as a number": ("@njit\ndef asks(params, state, est, dt_s, torque_out):\n    torque_out[0] = est + 1.0j\n",
                        "does not compile"),
    "returns torques": ("@njit\ndef asks(params, state, est, dt_s, torque_out):\n    return params[0]\n",
                        "returns float64"),
}


@pytest.mark.parametrize("case", sorted(WRONG))
def test_a_class_declaring_the_compiled_form_wrongly_is_refused_at_load(case, tmp_path):
    function, says = WRONG[case]
    body = function + """
class Asks(CompiledController):
    compiled_update = asks
    def __init__(self, params, config):
        pass
    def packed_params(self):
        return np.zeros(1)
"""
    with pytest.raises(ControllerLoadError) as err:
        load_controller(f"{_write(tmp_path, 'wrong.py', body)}:Asks")
    text = str(err.value)
    assert "Asks.compiled_update" in text and says in text and "expected an @njit function" in text
    assert "\n" not in text


@pytest.mark.slow  # the batched kernel is specialised for the update: ~10 s a process
def test_a_monte_carlo_runs_a_compiled_controller_and_its_rows_name_it():
    from rig.studies.monte_carlo import Study, run_study
    from rig.studies.uncertainty import default_uncertainty
    loaded = pickle.loads(pickle.dumps(load_controller(f"{EXAMPLE}:PidLtrCompiled")))   # as a worker gets it
    assert sil_batch.compiled_update(loaded) is not None
    study = Study("suv", default_uncertainty("suv"), 2, speeds_kph=(55.0,), controllers=("none", loaded.name),
                  custom=(loaded,), duration_s=2.0)
    rows = run_study(study, progress=False).to_pylist()
    assert [r["controller"] for r in rows] == ["none", "pid-ltr-compiled"] * 2
    for none, own in zip(rows[::2], rows[1::2]):
        assert own["peak_abs_ltr"] < none["peak_abs_ltr"] and own["peak_brake_torque_Nm"] > 0.0
