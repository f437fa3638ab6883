"""validation.structure: model-structure adequacy from the residuals against the sensors' noise floor.

Simulated cars (runlog_factory, the 8-DOF model through the sensors): one differing from the model only in
the fitted parameters (adequate), and ones differing in structure the fit cannot absorb (not adequate)."""
import dataclasses
import json
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

import sim
from firmware_proto.sensors import ChannelModel
from runlog_factory import HANDWHEEL_03G_RAD, SENSORS, make_run, perturbed
from validation.analysis import analyse
from validation.config import load_config
from validation.identify import identify
from validation.report import make_report, summary_lines
from validation.rundir import load_source
from validation.structure import LB_LAGS, ljung_box, report_structure

CAR = sim.load_preset("scale10")
FITTED = ("roll_stiffness", "roll_damping", "c_alpha_front", "c_alpha_rear", "cg_height")
SENSORS_12BIT = dataclasses.replace(SENSORS, steer=ChannelModel(noise_std=0.0003))
PARAMS_ONLY = perturbed(CAR, roll_stiffness=1.15, c_alpha_front=0.92, c_alpha_rear=1.08, cg_height=1.05)


def _run(root, true, seed=10):
    man = sim.fishhook(CAR, 4.39, handwheel_03g_rad=HANDWHEEL_03G_RAD, duration_s=1.5)
    return make_run(root, true_params=true, nominal_params=CAR, maneuver=man, sensors=SENSORS_12BIT, seed=seed)


@pytest.fixture(scope="module")
def control(tmp_path_factory):
    run = _run(tmp_path_factory.mktemp("control") / "run", PARAMS_ONLY)
    return run, identify([run], FITTED)


def test_ljung_box_tells_white_from_correlated():
    rng = np.random.default_rng(0)
    white = [ljung_box(rng.normal(size=400)) for _ in range(200)]
    assert np.mean(white) == pytest.approx(LB_LAGS, rel=0.15)  # chi-square with LB_LAGS degrees of freedom
    ar = np.zeros(400)
    e = rng.normal(size=400)
    for k in range(1, 400):
        ar[k] = 0.7 * ar[k - 1] + e[k]
    assert ljung_box(ar) > 10 * stats.chi2.ppf(0.95, LB_LAGS)


@pytest.mark.slow
def test_a_car_differing_only_in_the_fitted_parameters_is_adequate(control):
    _, result = control
    ms = result.model_structure
    assert ms.adequate, ms.lines()
    assert ms.cost.ratio < 1.3 and all(w.ratio < 1.5 for w in ms.whiteness)
    assert not ms.offset.significant and ms.offset.ci95_s[0] < 1e-3  # the IMU's 1 ms latency explains it
    doc = json.loads(json.dumps(result.as_dict()))
    assert doc["model_structure"]["adequate"] is True and doc["model_structure"]["whiteness"]
    assert doc["provenance"]["project"] == "rollover-hil-rig"
    assert any(line.startswith("model structure adequate") for line in result.summary_lines())


@pytest.mark.slow
def test_without_the_noise_floor_the_adequate_control_would_look_coloured(control):
    """The broken variant: Q against chi-square (white residuals) instead of the measurement chain's floor
    flags the control's roll residuals, which integrated gyro noise colours for any model."""
    ms = control[1].model_structure
    roll = next(w for w in ms.whiteness if w.channel == "roll_rad")
    assert roll.q > 5 * stats.chi2.ppf(0.95, LB_LAGS) and roll.ratio < 1.5


@pytest.mark.slow
@pytest.mark.parametrize("name, true", [
    ("brake delay +5 ms", replace(PARAMS_ONLY, brake=replace(PARAMS_ONLY.brake, delay_s=PARAMS_ONLY.brake.delay_s + 0.005))),
    ("roll inertia x1.2", replace(PARAMS_ONLY, inertia=replace(PARAMS_ONLY.inertia,
                                                               roll_sprung_kgm2=PARAMS_ONLY.inertia.roll_sprung_kgm2 * 1.2))),
])
def test_a_car_differing_in_structure_is_not_adequate(tmp_path, name, true, control):
    result = identify([_run(tmp_path / "run", true)], FITTED)
    ms = result.model_structure
    assert not ms.adequate, (name, ms.lines())
    assert ms.cost.ratio > 3 * control[1].model_structure.cost.ratio
    assert any(w.excess for w in ms.whiteness)
    assert result.as_dict()["model_structure"]["adequate"] is False and ms.reasons


@pytest.mark.slow
def test_the_report_gives_the_verdict_for_the_model_as_given(control, tmp_path):
    run, _ = control
    config = load_config()
    exact = analyse(load_source(run, PARAMS_ONLY, car_source="the true car"), config)
    assert report_structure(exact, config).adequate
    nominal = analyse(load_source(run), config)  # the nominal model: its parameters are off
    assert not report_structure(nominal, config).adequate
    doc = json.loads(make_report([run], tmp_path / "r", car=PARAMS_ONLY, car_source="true")["scores"].read_text())
    assert doc["runs"][0]["model_structure"]["adequate"] is True
    assert any("model structure adequate" in line for line in summary_lines(doc))
