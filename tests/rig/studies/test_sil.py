"""Closed-loop SIL: the reductions the issue asks for, no wheel lock, similitude, controller-file errors."""
import dataclasses
import math
import tomllib
from importlib import resources

import numpy as np
import pytest

import sim
from rig.control.allocation import AllocationConfig, BrakeAllocator, BrakeRequest
from rig.control.config import ConfigError, config_from_dict, load_config
from rig.control.estimation import Estimator, calibrate
from firmware_proto.sensors import Sensors
from rig.control.sensors import REFERENCE_SENSORS
from rig.studies.sil import sense, run_sil
from rig.studies.sil_study import dimensionless

SUV = sim.load_preset("suv")


@pytest.fixture(scope="module")
def fishhook50():
    hw = sim.delta_03g(SUV)
    maneuver = sim.fishhook(SUV, 50 / 3.6, handwheel_03g_rad=hw)
    return {c: run_sil(SUV, maneuver, c) for c in ("none", "pid-ltr")}


def test_pid_ltr_cuts_peak_roll_and_ltr_by_ten_percent_at_50_kph(fishhook50):
    base, ctrl = fishhook50["none"].metrics(), fishhook50["pid-ltr"].metrics(fishhook50["none"])
    assert ctrl["peak_roll_rad"] <= 0.9 * base["peak_roll_rad"]
    assert ctrl["peak_abs_ltr"] <= 0.9 * base["peak_abs_ltr"]
    assert ctrl["speed_lost_mps"] > base["speed_lost_mps"]  # braking costs speed ...
    assert ctrl["path_deviation_m"] > 0.0  # ... and path


def test_controller_brakes_only_outer_wheels_and_never_locks(fishhook50):
    run = fishhook50["pid-ltr"]
    cmd, ltr_est = run["brake_command_Nm"], run["ltr_est"]
    right_outer = ltr_est > 0.05
    left_outer = ltr_est < -0.05
    assert np.all(cmd[right_outer][:, [0, 2]] == 0.0) and np.all(cmd[left_outer][:, [1, 3]] == 0.0)
    assert run.metrics()["min_slip_ratio"] > -0.3
    assert np.max(cmd) > 0.5 * SUV.brake.torque_max_front_Nm  # it really braked hard


def test_controller_sees_sensors_not_states(fishhook50):
    run = fishhook50["none"]
    err = run["roll_est_rad"] - run["roll_rad"]
    assert 0.0 < np.max(np.abs(err)) < math.radians(0.5)  # noisy, biased, late: close but not equal


def _brake_straight(allocation: AllocationConfig, seconds: float = 1.5) -> float:
    """Full torque request on the right wheels in a straight line; returns the lowest true slip ratio."""
    dt = 1e-3
    model, act = sim.Model(SUV), sim.BrakeActuator(SUV.brake, dt)
    sensors = Sensors(dataclasses.replace(REFERENCE_SENSORS, seed=2))
    alloc = BrakeAllocator(SUV.brake, allocation)
    x = model.initial_state(50 / 3.6)
    y = model.outputs(x)
    est = Estimator(SUV, load_config().estimator, calibrate([sense(sensors, (k - 200) * dt, y) for k in range(200)]))
    lowest = 0.0
    inputs = sim.Inputs()
    for k in range(int(seconds / dt)):
        y = model.outputs(x, inputs)
        lowest = min(lowest, float(np.min(y.slip_ratio)))
        e = est.update(sense(sensors, k * dt, y), dt)
        torque = alloc.torques(BrakeRequest(1e4, +1), e.slip_ratio)
        inputs = sim.Inputs(brake_torque_Nm=act.step(torque))
        x = model.step(x, inputs, dt)
    return lowest


def test_slip_limiter_prevents_lock():
    assert _brake_straight(AllocationConfig(slip_soft=0.97, slip_hard=0.99)) < -0.9  # the wheel locks without it
    assert _brake_straight(AllocationConfig()) > -0.3


@pytest.mark.slow
def test_scale_car_matches_suv_in_dimensionless_terms(fishhook50):
    car = sim.load_preset("scale10")
    maneuver = sim.fishhook(car, sim.car_speed_mps(car, 50 / 3.6), handwheel_03g_rad=sim.delta_03g(car))
    small = dimensionless(run_sil(car, maneuver, "pid-ltr").metrics(), car)
    full = dimensionless(fishhook50["pid-ltr"].metrics(), SUV)
    for key in ("roll_rad", "roll_rate", "abs_ltr", "speed_lost"):
        assert small[key] == pytest.approx(full[key], rel=0.01), key


def test_controller_file_errors_name_the_field(tmp_path):
    text = (resources.files("rig.control") / "defaults.toml").read_text()
    bad = tmp_path / "c.toml"
    bad.write_text(text.replace("kp = 2.0e4\n", ""))
    with pytest.raises(ConfigError, match="missing key pid_ltr.kp"):
        load_config(bad)
    with pytest.raises(ConfigError, match=r"controller file .*absent.toml does not exist"):
        load_config(tmp_path / "absent.toml")
    doc = tomllib.loads(text)
    doc["allocation"]["rear_share"] = 2.0
    with pytest.raises(ConfigError, match=r"\[allocation\] allocation rear_share must be in \[0, 1\]"):
        config_from_dict(doc)
    doc["allocation"]["rear_share"], doc["fuzzy"]["roll_norm"] = 0.5, 5.0
    with pytest.raises(ConfigError, match="unknown key fuzzy.roll_norm; expected one of"):
        config_from_dict(doc)


def test_gains_scale_to_the_small_car():
    car = sim.load_preset("scale10")
    full, small = load_config(), load_config().for_car(car)
    torque, time = car.scale.mass_ratio * car.scale.length_ratio, math.sqrt(car.scale.length_ratio)
    assert small.pid_ltr.kp == pytest.approx(full.pid_ltr.kp * torque)
    assert small.pid_roll.ki == pytest.approx(full.pid_roll.ki * torque / time)
    assert small.rate_hz == pytest.approx(full.rate_hz / time)
    with pytest.raises(ConfigError, match="declares no scale"):
        load_config().for_car(dataclasses.replace(car, name="other", scale=dataclasses.replace(car.scale,
                                                                                            reference="self")))


def test_sil_plays_the_brake_program_of_straight_braking_as_the_rig_does():
    """run_sil commands at least the maneuver's brake program on all four wheels (the law "none" asks nothing);
    the batched SIL, whose compiled lanes have no brake program, refuses the maneuver in one line."""
    from rig.studies.sil_batch import Lane, run_lanes
    car = sim.load_preset("scale10")
    man = sim.catalog.resolve("straight-braking", car, 4.2)
    run = run_sil(car, man, "none", stop_at_two_wheel_lift=False)
    want = man.brake_duty(run["t_s"])
    assert set(np.round(np.unique(want), 6)) == {0.0, 0.15, 0.25, 0.32}
    np.testing.assert_array_equal(run["brake_duty"], np.repeat(want[:, None], 4, axis=1))
    assert run["speed_mps"][-1] < 0.9 * man.speed_mps
    with pytest.raises(sim.ManeuverError, match="'straight-braking' has a brake program"):
        run_lanes([Lane(car, man, "none")])
