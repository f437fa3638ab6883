"""The longitudinal identification: the continuous brake delay, the parameter groups, `rig identify` on
straight-line braking runs, the catalog's straight tests and the experiment-design table."""
import json

import numpy as np
import pytest

import sim
from rig.cli import main as rig_main
from rollover.errors import InputError
from runlog_factory import make_run
from sim.catalog import coast_down, straight_braking, straight_braking_duty
from validation.design import LONGITUDINAL, design_table
from validation.identify import (BRAKE_PARAMETERS, DEFAULT_PARAMETERS, PARAMETERS, default_parameters, group_of,
                                 identify, parameters_for, with_values)
from validation.identify_brakes import brake_inputs, held_integral, shifted_torque
from validation.inputs import Inputs, grid_between
from validation.resim import resimulate_inputs

CAR = sim.load_preset("scale10")


def _inputs(t_brake, duty, duration_s=0.6, speed=4.0):
    t = np.arange(0.0, duration_s, 0.001)
    return Inputs(t, np.zeros_like(t), t_brake, duty, CAR.brake.duty_to_torque_Nm(duty), speed)


def test_held_integral_is_exact_for_a_held_signal():
    t = np.array([0.0, 1.0, 3.0])
    v = np.array([2.0, -1.0, 4.0])
    at = np.array([-1.0, 0.5, 1.0, 2.0, 3.0, 4.5])
    np.testing.assert_allclose(held_integral(t, v, at)[:, 0], [0.0, 1.0, 2.0, 1.0, 0.0, 6.0])


def test_the_shifted_command_is_the_actuator_ring_on_the_grid_and_continuous_between():
    """A whole number of steps, frames on the grid: the shift gives the ring's series exactly; in between it moves
    by at most the largest command step times the fraction of a step."""
    dt = CAR.integration.max_step_s
    grid = grid_between(0.0, 0.6, dt)
    t_brake = grid[::30]
    duty = np.zeros((t_brake.size, 4))
    duty[(t_brake > 0.1) & (t_brake < 0.3)] = 0.5
    torque = CAR.brake.duty_to_torque_Nm(duty)
    held = torque[np.searchsorted(t_brake, grid, side="right") - 1]
    n = 40
    ring = np.vstack([np.zeros((n, 4)), held[:-n]])
    np.testing.assert_allclose(shifted_torque(grid, t_brake, torque, n * dt, dt), ring, atol=1e-12)
    a = shifted_torque(grid, t_brake, torque, n * dt + 1e-6, dt)
    b = shifted_torque(grid, t_brake, torque, n * dt, dt)
    assert 0 < np.abs(a - b).max() <= np.abs(np.diff(torque, axis=0)).max() * 1e-6 / dt * 1.0001


def test_fitting_the_delay_resimulates_the_car_with_its_delay():
    """The model without its ring, the command shifted, drives the car as the ring does: wheel speeds alike."""
    dt = CAR.integration.max_step_s
    grid = grid_between(0.0, 0.6, dt)
    t_brake = grid[::30]
    duty = np.zeros((t_brake.size, 4))
    duty[(t_brake > 0.1) & (t_brake < 0.3)] = 0.3
    car = with_values(CAR, {"brake_delay": 40 * dt})
    inputs = _inputs(t_brake, duty)
    ring = resimulate_inputs(car, inputs, 0.0, 0.6)
    shifted = resimulate_inputs(*brake_inputs(car, inputs, 0.0, 0.6, gain=True, delay=True), 0.0, 0.6)
    none = resimulate_inputs(CAR, inputs, 0.0, 0.6)
    w = "wheel_speed_fl_radps"
    assert np.abs(shifted.series[w] - ring.series[w]).max() < 1e-6 * np.abs(none.series[w] - ring.series[w]).max() + 1e-9


def test_the_rings_delay_is_blind_within_a_step_and_the_shift_is_not():
    """Why the fit shifts the command: through the actuator's ring a 10 us change of the delay moves nothing
    (a finite-difference Jacobian column of zeros), through the shift it moves the wheel speeds."""
    t_brake = np.arange(0.0, 0.6, 0.01)
    duty = np.where((t_brake > 0.1) & (t_brake < 0.3), 0.3, 0.0)[:, None] * np.ones(4)
    inputs = _inputs(t_brake, duty)
    w = "wheel_speed_fl_radps"
    a, b = (with_values(CAR, {"brake_delay": d}) for d in (0.0150, 0.01501))
    ring = [resimulate_inputs(p, inputs, 0.0, 0.6).series[w] for p in (a, b)]
    shift = [resimulate_inputs(*brake_inputs(p, inputs, 0.0, 0.6, gain=False, delay=True), 0.0, 0.6).series[w]
             for p in (a, b)]
    assert np.array_equal(ring[0], ring[1])
    assert np.abs(shift[1] - shift[0]).max() > 1e-4


def test_the_gain_drives_the_model_through_the_trial_cars_map():
    t_brake = np.arange(0.0, 0.6, 0.01)
    duty = np.full((t_brake.size, 4), 0.3)
    stronger = with_values(CAR, {"brake_gain": CAR.brake.torque_max_front_Nm * 1.2})
    _, inputs = brake_inputs(stronger, _inputs(t_brake, duty), 0.0, 0.6, gain=True, delay=False)
    np.testing.assert_allclose(inputs.brake_torque_cmd_Nm, 1.2 * CAR.brake.duty_to_torque_Nm(duty))


def test_default_parameters_follow_the_runs_maneuvers():
    assert parameters_for({"a": "fishhook", "b": None}) == DEFAULT_PARAMETERS
    assert parameters_for({"a": "straight-braking"}) == BRAKE_PARAMETERS
    assert parameters_for({"a": "straight-braking", "b": "coast-down"}) == (*BRAKE_PARAMETERS, "rolling_resistance")
    assert parameters_for({"a": "coast-down"}) == ("rolling_resistance",)
    with pytest.raises(InputError, match="runs a are steering runs and b straight"):
        parameters_for({"a": "fishhook", "b": "straight-braking"})


def test_one_group_per_fit():
    assert group_of(("brake_delay", "brake_gain")) == "longitudinal"
    assert group_of(("yaw_inertia", "cg_height")) == "lateral"
    with pytest.raises(InputError, match="cg_height .lateral.*brake_delay .longitudinal"):
        group_of(("cg_height", "brake_delay"))
    with pytest.raises(InputError):
        identify(["nowhere"], ("cg_height", "brake_delay"))


def test_straight_braking_brakes_all_four_wheels_without_locking_one():
    man = straight_braking(CAR, 4.6)
    t = np.arange(0.0, man.duration_s, 0.001)
    duty = straight_braking_duty(CAR, t)
    assert man.name == "straight-braking" and man.amplitude_rad == 0.0 and not man.cruise
    assert set(np.round(np.unique(duty), 6)) == {0.0, 0.15, 0.25, 0.32} and np.all(duty == duty[:, :1])
    dt = CAR.integration.max_step_s
    held = CAR.brake.duty_to_torque_Nm(straight_braking_duty(CAR, np.arange(int(round(man.duration_s / dt)) + 1) * dt))
    res = sim.simulate(CAR, man, stop_at_two_wheel_lift=False, brake_command_Nm=held)
    ground = res["speed_mps"] / CAR.wheel.radius_m
    slip = 1.0 - res.wheel("wheel_speed_{w}_radps") / ground[:, None]
    assert 0.02 < slip.max() < 0.2  # braked, no wheel locked
    assert res["speed_mps"][-1] < 0.9 * res["speed_mps"][0]
    assert coast_down(CAR, 4.0).name == "coast-down"


@pytest.mark.slow
def test_rig_identify_fits_the_brakes_of_straight_braking_runs(tmp_path, capsys):
    true = with_values(CAR, {"brake_delay": 0.02, "brake_gain": CAR.brake.torque_max_front_Nm * 1.15})
    run = make_run(tmp_path / "run", true_params=true, nominal_params=CAR, maneuver=straight_braking(CAR, 4.2),
                   brake_schedule=lambda t: straight_braking_duty(CAR, t), seed=5)
    out = tmp_path / "car.toml"
    assert rig_main(["identify", str(run), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "brake_delay" in printed and "held: the wheel-speed sensor's latency" in printed
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["group"] == "longitudinal" and summary["offset_fixed"] is True
    assert set(summary["parameters"]) == set(BRAKE_PARAMETERS)
    delay = summary["parameters"]["brake_delay"]
    assert delay["scale"] == "linear" and delay["ci95"][0] < delay["value"] < delay["ci95"][1]
    assert delay["value"] == pytest.approx(0.02, abs=1e-3)
    assert summary["parameters"]["brake_gain"]["factor"] == pytest.approx(1.15, rel=0.02)
    car = sim.load_params(out)
    assert car.brake.delay_s == pytest.approx(delay["value"])
    assert car.brake.torque_max_rear_Nm / car.brake.torque_max_front_Nm == pytest.approx(
        CAR.brake.torque_max_rear_Nm / CAR.brake.torque_max_front_Nm)
    assert rig_main(["identify", str(run), "--params", "brake_delay,cg_height"]) == 2
    assert "expected one group per fit" in capsys.readouterr().err


def test_a_coast_down_fits_the_rolling_resistance(tmp_path):
    true = with_values(CAR, {"rolling_resistance": 0.015})
    run = make_run(tmp_path / "run", true_params=true, nominal_params=CAR, maneuver=coast_down(CAR, 4.2),
                   brake_schedule=lambda t: np.zeros((t.size, 4)), seed=2)
    names = default_parameters([run])
    assert names == ("rolling_resistance",)
    e = identify([run], names, assess_structure=False).estimates["rolling_resistance"]
    assert e.scale == "linear" and e.ci95[0] < 0.015 < e.ci95[1] and e.ci95[1] - e.ci95[0] < 0.01, e


def test_the_design_table_needs_braking_for_the_brakes():
    table = design_table(CAR, test_sets=(("fishhook", ("fishhook",)), ("+ braking", ("straight-braking",))),
                         groups={"longitudinal": LONGITUDINAL})
    (_, steering), (_, braking) = table.rows
    assert not steering["brake_delay"].determined and not steering["brake_gain"].determined
    assert braking["brake_delay"].determined and braking["brake_gain"].determined
    assert braking["brake_delay"].std < 1e-3 and braking["brake_gain"].std < 0.01
    assert "| + braking |" in table.markdown()
    assert all(n in PARAMETERS for n in table.parameters)
