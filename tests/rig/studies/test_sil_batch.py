"""Batched SIL against the single-run SIL: the same variant and seed give the same peaks and lift flags."""
import dataclasses
import math

import numpy as np
import pytest

import sim
from rig.control.config import load_config
from rig.control.sensors import reference_sensors
from rig.studies.sil import run_sil
from rig.studies.sil_batch import Lane, run_lanes

SUV = sim.load_preset("suv")
SMALL = sim.load_preset("scale10")
COMPARED = ("peak_roll_rad", "peak_roll_rate_radps", "peak_abs_ltr", "peak_ay_mps2", "speed_lost_mps",
            "peak_brake_torque_Nm", "min_slip_ratio", "peak_roll_est_error_rad")


def _variant(car, mass=1.0, cg=1.0, mu=1.0, delay_s=0.0):
    m, g = car.mass, car.geometry
    sprung = m.sprung_kg * mass
    return dataclasses.replace(
        car, mass=dataclasses.replace(m, sprung_kg=sprung, total_kg=sprung + m.unsprung_front_kg + m.unsprung_rear_kg),
        geometry=dataclasses.replace(g, sprung_cg_height_m=g.sprung_cg_height_m * cg),
        tire=dataclasses.replace(car.tire, mu=car.tire.mu * mu),
        brake=dataclasses.replace(car.brake, delay_s=delay_s))


def _fishhook(car, kph, duration_s=None):
    kw = {} if duration_s is None else {"duration_s": duration_s * car.scale.time_ratio}
    return sim.fishhook(car, sim.car_speed_mps(car, kph / 3.6), handwheel_03g_rad=sim.delta_03g(car), **kw)


def _gyro_noise(car, factor):
    s = reference_sensors(car)
    return dataclasses.replace(s, gyro=dataclasses.replace(s.gyro, noise_std=s.gyro.noise_std * factor))


_REF = load_config()
LOCKING = dataclasses.replace(_REF, allocation=dataclasses.replace(_REF.allocation, slip_soft=0.97, slip_hard=0.99),
                              pid_ltr=dataclasses.replace(_REF.pid_ltr, kp=2e6, threshold=0.2))

# A sample of variants: both cars, every law, heavier/lighter, higher CG, lower friction, actuator delay,
# other sensor noise, J-turn, runs that lift (and stop there) and runs that do not.
CASES = [
    (Lane(_variant(SUV, 1.05, 1.04), _fishhook(SUV, 50, 4.0), "pid-ltr", seed=11), True),
    (Lane(_variant(SUV, 0.95, 1.0, 0.9, 0.004), _fishhook(SUV, 55, 4.0), "fuzzy", seed=12), True),
    (Lane(_variant(SUV, 1.0, 1.08), _fishhook(SUV, 65, 4.0), "none", seed=13), True),
    (Lane(SUV, sim.jturn(SUV, 60 / 3.6, handwheel_03g_rad=sim.delta_03g(SUV), duration_s=3.0), "pid-roll",
          seed=14, sensors=_gyro_noise(SUV, 3.0)), False),
    (Lane(_variant(SMALL, 1.02, 1.05), _fishhook(SMALL, 50, 4.0), "pid-ltr", seed=15), True),
    (Lane(_variant(SMALL, 1.0, 1.1, 1.0, 0.002), _fishhook(SMALL, 70, 4.0), "none", seed=16), True),
    (Lane(SUV, _fishhook(SUV, 50, 2.0), "fuzzy", seed=17, sensors=_gyro_noise(SUV, 0.0)), True),  # a noiseless gyro
    # lifts at 0.76 s and runs on (rig sil --compare, a campaign's SIL prediction): the lift time is the first
    (Lane(_variant(SUV, 1.0, 1.15), _fishhook(SUV, 110, 3.0), "none", seed=18), False),
    # locked wheels (slip limiter off, 100x the gain) on the fall-off tire; the loop at 333 Hz (3 plant sub-steps
    # of 1.0 ms, not the car's 1 ms) with its own rate
    (Lane(sim.load_preset("suv_falloff"), _fishhook(SUV, 60, 3.0), "pid-ltr", config=LOCKING, seed=19), True),
    (Lane(SUV, _fishhook(SUV, 50, 2.0), "pid-roll", seed=20, rate_hz=333.0), True),
]


def _single(lane: Lane, stop: bool):
    return run_sil(lane.params, lane.maneuver, lane.controller, config=lane.config, sensors=lane.sensors,
                   seed=lane.seed, rate_hz=lane.rate_hz, stop_at_two_wheel_lift=stop)


@pytest.fixture(scope="module")
def batched():
    lanes = [lane for lane, _ in CASES]
    by_stop = {stop: run_lanes(lanes, stop_at_two_wheel_lift=stop, block_ticks=97) for stop in (True, False)}
    return by_stop


@pytest.mark.parametrize("index", [i if i in (0, len(CASES) - 1) else pytest.param(i, marks=pytest.mark.slow)
                                   for i in range(len(CASES))])  # the first and last lane in the fast subset
def test_batched_lane_matches_the_single_run(batched, index):
    lane, stop = CASES[index]
    single = _single(lane, stop).metrics()
    got = batched[stop].metrics(index)
    assert got["two_wheel_lift"] == single["two_wheel_lift"]
    assert got["two_wheel_lift_time_s"] == single["two_wheel_lift_time_s"]
    for key in COMPARED:
        assert got[key] == pytest.approx(single[key], rel=1e-9, abs=1e-300), key


def test_the_sample_lifts_and_brakes(batched):
    """The sample is a real check: some runs lift and stop early, others brake hard without lifting."""
    res = batched[True]
    assert res.two_wheel_lift.any() and not res.two_wheel_lift.all()
    assert max(res.metrics(i)["peak_brake_torque_Nm"] for i in range(len(res))) > 0.3 * SUV.brake.torque_max_front_Nm
    stopped = batched[True].column("ticks") < batched[False].column("ticks")
    assert stopped.any()
    assert res.metrics(8)["min_slip_ratio"] < -0.99  # the locking lane locks


def test_another_seed_or_parameter_is_told_apart(batched):
    """The comparison would catch a lane that ran with the wrong noise stream or the wrong parameters."""
    lane, stop = CASES[0]
    wrong = run_lanes([dataclasses.replace(lane, seed=lane.seed + 1),
                       dataclasses.replace(lane, params=_variant(SUV, 1.05, 1.0401))],
                      stop_at_two_wheel_lift=stop)
    right = batched[stop].metrics(0)
    for i in range(2):
        m = wrong.metrics(i)
        assert any(not math.isclose(m[k], right[k], rel_tol=1e-9) for k in COMPARED)


def test_lanes_do_not_depend_on_their_neighbours(batched):
    """A lane alone, or in another order with other lanes, gives the same numbers (no cross-lane state)."""
    lanes = [lane for lane, _ in CASES]
    alone = run_lanes([lanes[3]], stop_at_two_wheel_lift=True, block_ticks=256)
    reordered = run_lanes(lanes[::-1], stop_at_two_wheel_lift=True, block_ticks=31)
    np.testing.assert_array_equal(alone.values[0], batched[True].values[3])
    np.testing.assert_array_equal(reordered.values[::-1], batched[True].values)


def test_bad_batch_input_is_named():
    with pytest.raises(ValueError, match="block_ticks"):
        run_lanes([CASES[0][0]], block_ticks=0)
    with pytest.raises(ValueError, match="rate_hz"):
        run_lanes([dataclasses.replace(CASES[0][0], rate_hz=-1.0)])
    assert len(run_lanes([])) == 0


def test_a_run_that_goes_on_after_a_lift_reports_when_it_first_lifted():
    """run_sil without stopping kept overwriting the lift time, so it reported the last tick with two wheels
    up (3.0 s here) where the batch and sim.simulate report the first (0.76 s)."""
    lane, _ = CASES[7]
    first = _single(lane, True).two_wheel_lift_time_s
    on = _single(lane, False)
    assert first is not None and on.two_wheel_lift_time_s == first
    assert on["t_s"][-1] > first + 1.0  # it did run on
