"""Batched SIL against the single-run SIL for the maneuvers beyond the NHTSA pair: sine with dwell, lane
change, step steer, steady circle and a CSV profile, in one batch with a fishhook (rows of different width:
a steering table makes a packed maneuver longer)."""
import dataclasses

import pytest

import sim
from rig.studies.sil import run_sil
from rig.studies.sil_batch import Lane, run_lanes
from sim import catalog as C

SUV = sim.load_preset("suv")
SMALL = sim.load_preset("scale10")
COMPARED = ("peak_roll_rad", "peak_roll_rate_radps", "peak_abs_ltr", "peak_ay_mps2", "speed_lost_mps",
            "peak_brake_torque_Nm", "min_slip_ratio", "peak_roll_est_error_rad")


@pytest.fixture(scope="module")
def lanes(tmp_path_factory):
    csv = tmp_path_factory.mktemp("profile") / "swerve.csv"
    csv.write_text("t_s,steer_rad\n0,0\n0.3,0\n0.6,0.08\n1.0,-0.06\n1.4,0\n")
    hw = {c.name: sim.delta_03g(c) for c in (SUV, SMALL)}

    def man(name, car, kph, duration_s):
        return C.resolve(name, car, sim.car_speed_mps(car, kph / 3.6), handwheel_03g_rad=hw[car.name],
                         duration_s=duration_s * car.scale.time_ratio)
    return [
        Lane(SUV, man("sine-with-dwell", SUV, 80, 3.0), "pid-ltr", seed=31),
        Lane(SMALL, man("sine-with-dwell", SMALL, 70, 3.0), "none", seed=32),
        Lane(SUV, man("double-lane-change", SUV, 60, 3.5), "fuzzy", seed=33),
        Lane(SUV, man("step-steer", SUV, 80, 2.0), "pid-roll", seed=34),
        Lane(SMALL, man("steady-circle", SMALL, 60, 2.5), "pid-ltr", seed=35),
        Lane(SUV, man(str(csv), SUV, 70, 2.0), "pid-ltr", seed=36),
        Lane(SUV, man("fishhook", SUV, 50, 2.0), "pid-ltr", seed=37),
    ]


@pytest.fixture(scope="module")
def batched(lanes):
    return run_lanes(lanes, stop_at_two_wheel_lift=True, block_ticks=97)


@pytest.mark.parametrize("index", [i if i in (0, 6) else pytest.param(i, marks=pytest.mark.slow)
                                   for i in range(7)])  # the first and last lane in the fast subset
def test_a_lane_of_the_batch_is_the_single_run(lanes, batched, index):
    lane = lanes[index]
    single = run_sil(lane.params, lane.maneuver, lane.controller, seed=lane.seed).metrics()
    got = batched.metrics(index)
    assert got["two_wheel_lift"] == single["two_wheel_lift"]
    assert got["two_wheel_lift_time_s"] == single["two_wheel_lift_time_s"]
    for key in COMPARED:
        assert got[key] == pytest.approx(single[key], rel=1e-9, abs=1e-300), key


def test_the_lanes_steer_and_a_wrong_profile_is_told_apart(lanes, batched):
    """Every lane turns the car; the CSV lane driven with its angles 2 % larger gives other numbers."""
    assert all(batched.metrics(i)["peak_ay_mps2"] > 1.0 for i in range(len(lanes)))
    lane = lanes[5]
    larger = dataclasses.replace(lane.maneuver, steer_table=tuple((t, 1.02 * a) for t, a in lane.maneuver.steer_table))
    other = run_lanes([dataclasses.replace(lane, maneuver=larger)]).metrics(0)
    assert other["peak_roll_rad"] > (1 + 1e-3) * batched.metrics(5)["peak_roll_rad"]  # +0.56 % under pid-ltr
