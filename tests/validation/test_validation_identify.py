"""validation.identify and rig identify: known perturbed parameters are recovered within their intervals."""
import dataclasses
import json
import math

import pytest

import sim
from firmware_proto.sensors import ChannelModel
from rig.cli import main as rig_main
from runlog_factory import SENSORS, make_run, perturbed
from validation.identify import PARAMETERS, identify

FITTED = ("roll_stiffness", "c_alpha_front", "c_alpha_rear", "cg_height")
FACTORS = {"roll_stiffness": 1.2, "c_alpha_front": 0.9, "c_alpha_rear": 1.1, "cg_height": 1.08}


@pytest.fixture(scope="module")
def truth_and_run(tmp_path_factory):
    car = sim.load_preset("scale10")
    true = perturbed(car, **FACTORS)
    sensors = dataclasses.replace(SENSORS, steer=ChannelModel(noise_std=0.0003))  # a 12-bit servo feedback
    return true, make_run(tmp_path_factory.mktemp("ident") / "run", seed=0, true_params=true, sensors=sensors)


@pytest.mark.slow
def test_identification_recovers_the_true_parameters(truth_and_run):
    true, run = truth_and_run
    result = identify([run], FITTED)
    assert result.success
    for name in FITTED:
        e = result.estimates[name]
        truth = PARAMETERS[name].get(true)
        assert e.nominal == pytest.approx(truth / FACTORS[name])
        # whether the intervals cover the truth is a rate, measured over many data sets in test_identify_coverage
        # (one data set covers or misses); here: a finite interval around the estimate, at most a few % wide
        assert e.ci95[0] < e.value < e.ci95[1] and e.ci95[1] / e.ci95[0] < 1.1, (name, e)
        assert abs(math.log(e.value / truth)) < 2.0 * math.log(e.ci95[1] / e.value), (name, e, truth)
        assert e.value == pytest.approx(truth, rel=0.02)
    assert 0.0 < result.offset_s < 0.002  # the IMU latency
    assert "Newey-West" in result.method and "jackknife" in result.method
    assert set(result.correlations) == set(FITTED)
    assert result.cost_after < 0.05 * result.cost_before
    for row in result.score_table():
        if row["channel"] in ("roll_rad", "yaw_rate_radps", "ay_mps2"):
            assert row["R_after"] > row["R_before"], row


@pytest.mark.slow
def test_rig_identify_writes_a_loadable_car_file(truth_and_run, tmp_path, capsys):
    true, run = truth_and_run
    out = tmp_path / "car.toml"
    assert rig_main(["identify", str(run), "--params", "roll_stiffness,c_alpha_rear", "--out", str(out)]) == 0
    car = sim.load_params(out)
    assert car.name == "scale10_identified"
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["interval_method"] and summary["car"] == {"nominal": "scale10", "identified": "scale10_identified"}
    assert car.suspension.roll_stiffness_Nm_per_rad == pytest.approx(
        summary["parameters"]["roll_stiffness"]["value"])
    assert "95 % CI" in capsys.readouterr().out
    assert rig_main(["identify", str(run), "--params", "wheelbase"]) == 2


def test_identify_help_names_every_fittable_parameter(capsys):
    from validation.identify import PARAMETERS
    assert rig_main(["identify", "--help"]) == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert all(name in help_text for name in PARAMETERS)
