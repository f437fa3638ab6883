"""Parameter sets: loading, validation errors that name the key, presets, round trips."""
import math
import re

import numpy as np
import pytest

import sim
from rollover.settings import ConfigError
from sim.params import params_to_dict, params_to_toml
from sim.similitude import scale_params


def suv_dict():
    return params_to_dict(sim.load_preset("suv"))


def test_presets_load_and_derived_checks_match_spec():
    suv = sim.load_preset("suv")
    assert suv.ssf == pytest.approx(1.04, abs=0.01)
    assert math.degrees(suv.roll_gradient_rad_per_mps2 * sim.G_MPS2) == pytest.approx(4.98, abs=0.05)
    assert suv.roll_natural_frequency_hz == pytest.approx(1.51, abs=0.02)
    assert suv.roll_damping_ratio == pytest.approx(0.25, abs=0.01)
    assert suv.static_normal_force_N[0] == pytest.approx(3877, abs=1)
    assert set(sim.preset_names()) >= {"suv", "scale10", "scale10_asbuilt"}


def test_scale10_preset_is_the_froude_scaled_suv():
    target = scale_params(sim.load_preset("suv"), 0.1, 2.5 / 1478.9)
    preset = sim.load_preset("scale10")
    for name, value in sim.pi_groups(target).items():
        assert sim.pi_groups(preset)[name] == pytest.approx(value, rel=1e-4), name
    assert preset.integration.max_step_s == pytest.approx(0.316e-3, rel=1e-3)
    assert preset.geometry.wheelbase_m == pytest.approx(0.247, abs=1e-3)
    assert preset.suspension.roll_stiffness_Nm_per_rad == pytest.approx(22, abs=0.1)


def test_toml_round_trip(tmp_path):
    path = tmp_path / "car.toml"
    path.write_text(params_to_toml(sim.load_preset("scale10_asbuilt")))
    assert sim.load_params(path) == sim.load_preset("scale10_asbuilt")


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["mass"].update(bogus_kg=1.0), "unknown key mass.bogus_kg"),
    (lambda d: d["geometry"].pop("track_front_m"), "missing key geometry.track_front_m"),
    (lambda d: d.pop("tire"), "missing section [tire]"),
    (lambda d: d["mass"].update(total_kg=-1.0), "mass.total_kg must be positive"),
    (lambda d: d["mass"].update(sprung_kg=1000.0), "mass.total_kg = 1478.9 but sprung + unsprung"),
    (lambda d: d["geometry"].update(cg_height_m=7.5), "SSF"),
    (lambda d: d["wheel"].update(radius_m=1e-300), "wheel.radius_m / wheelbase = 4.05e-301 (wheel.radius_m = 1e-300, wheelbase 2.47 m); expected 0.02..1"),
    (lambda d: d["wheel"].update(radius_m=360.0), "wheel.radius_m / wheelbase"),  # mm written for m
    (lambda d: d["geometry"].update(track_rear_m=0.01), "geometry.track_rear_m / wheelbase"),
    (lambda d: d["tire"].update(mu="high"), "tire.mu must be a number"),
    (lambda d: d["brake"].update(pwm_duty_points=[0.0, 0.5]), "must increase from 0 to 1"),
    (lambda d: d["suspension"].update(roll_stiffness_front_Nm_per_rad=1.0,
                                      roll_stiffness_rear_Nm_per_rad=1.0), "must exceed m_s g h"),
])
def test_bad_parameters_name_the_key(mutate, message):
    d = suv_dict()
    mutate(d)
    with pytest.raises(ConfigError, match=re.escape(message)):
        sim.params_from_dict(d, "car.toml")


def test_unknown_preset_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown car preset 'nope'"):
        sim.load_car("nope")
    with pytest.raises(ConfigError, match="does not exist"):
        sim.load_car(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        sim.load_car(str(bad))


def test_params_are_immutable():
    p = sim.load_preset("suv")
    with pytest.raises(AttributeError):
        p.mass.total_kg = 1.0


def test_brake_pwm_map_inverts_outside_the_deadband():
    b = sim.load_preset("scale10").brake
    torque = np.array([0.0, 0.1, 0.25, 0.5]) * b.torque_max_Nm
    duty = b.torque_to_duty(torque)
    assert duty[0] == 0.0
    assert np.all(duty[1:] > 0.08)
    np.testing.assert_allclose(b.duty_to_torque_Nm(duty), torque, rtol=1e-9, atol=1e-12)
    assert np.all(b.duty_to_torque_Nm(np.full(4, 0.05)) == 0.0)   # deadband
