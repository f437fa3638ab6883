"""Froude similitude: a scaled run reproduces the full-scale dimensionless peaks (spec 8.3)."""
import math

import pytest

import sim
from sim.similitude import scale_maneuver, scale_params

LAMBDA_L, LAMBDA_M = 0.1, 2.5 / 1478.9


def dimensionless(pk, params):
    wb = params.geometry.wheelbase_m
    return {"roll": pk["peak_roll_rad"], "ltr": pk["peak_abs_ltr"], "ay/g": pk["peak_ay_mps2"] / sim.G_MPS2,
            "p*sqrt(L/g)": pk["peak_roll_rate_radps"] * math.sqrt(wb / sim.G_MPS2),
            "r*sqrt(L/g)": pk["peak_yaw_rate_radps"] * math.sqrt(wb / sim.G_MPS2),
            "u_end/u0": pk["speed_end_mps"] / (pk["speed_end_mps"] + pk["speed_lost_mps"])}


@pytest.mark.parametrize("maneuver", ["jturn", "fishhook"])
def test_froude_scaled_run_reproduces_dimensionless_peaks(maneuver):
    suv = sim.load_preset("suv")
    small = scale_params(suv, LAMBDA_L, LAMBDA_M)
    full_man = sim.build_maneuver(maneuver, suv, 50 / 3.6)
    small_man = sim.build_maneuver(maneuver, small, 50 / 3.6 * math.sqrt(LAMBDA_L))
    assert small_man == pytest.approx(small_man)  # maneuvers are plain data
    full = dimensionless(sim.simulate(suv, full_man).peaks(), suv)
    scaled = dimensionless(sim.simulate(small, small_man).peaks(), small)
    for key in full:
        assert scaled[key] == pytest.approx(full[key], rel=0.01), key
    # the same maneuver via scale_maneuver (same delta_0.3g since angles are kept)
    assert scale_maneuver(full_man, LAMBDA_L).rate_radps == pytest.approx(small_man.rate_radps, rel=1e-9)


def test_scaled_car_matches_every_pi_group_and_the_as_built_car_names_its_mismatches():
    suv = sim.load_preset("suv")
    assert sim.mismatched_groups(scale_params(suv, LAMBDA_L, LAMBDA_M), suv, rel_tol=1e-9) == []
    mismatched = sim.mismatched_groups(sim.load_preset("scale10_asbuilt"), suv)
    assert "C_alpha_f/(m g)" in mismatched and "lf/L" not in mismatched


def test_speed_conversions_round_trip():
    small = sim.load_preset("scale10")
    v = sim.car_speed_mps(small, 50 / 3.6)
    assert v == pytest.approx(4.39, abs=0.01)
    assert sim.full_scale_speed_mps(small, v) == pytest.approx(50 / 3.6)
