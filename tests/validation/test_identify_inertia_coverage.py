"""Coverage study of the yaw inertia's and the CG's longitudinal position's 95 % intervals, fitted with the
lateral five (validation.identify, seven parameters at once) on synthetic steering runs with known truth.

Each data set is a car with random factors on the seven (the five as in test_identify_coverage, yaw inertia
0.85-1.15, CG-to-front-axle distance 0.95-1.05 with the wheelbase kept), driven twice through a fishhook,
a J-turn or a sine with dwell (either direction, entry speed 3.6-4.6 m/s, 1.5 s) with runlog_factory's
sensors and brake pulses, and identified from the nominal car. The experiment design (validation.design)
says fishhook and J-turn runs determine both; this measures whether the fit's intervals are honest there.

The claim is 95 %. With N_SETS = 12 data sets a parameter's intervals cover the truth in at least
MIN_COVERED = 10 of them unless they are too narrow: an honest 95 % interval covers 9 or fewer of 12 with
binomial probability 2.0 %. The same fits with intervals shrunk 3x must fail that bar for the yaw inertia.

Measured (seed 4138, 24 runs, ~45 s of one core): 11-12 of 12 per parameter; shrunk 3x, yaw inertia 9 and
roll damping 2 (fail), but the CG position 10, the cornering stiffnesses 11-12, CG height and roll stiffness 10:
for those the intervals are conservative, their errors under a third of the half-width in 10-12 of the 12 sets.
"""
import dataclasses
import time

import numpy as np
import pytest
from scipy import stats

import sim
from firmware_proto.sensors import ChannelModel
from runlog_factory import HANDWHEEL_03G_RAD, SENSORS, make_run, perturbed
from validation.identify import PARAMETERS, identify, with_values

N_SETS = 12
RUNS = 2
DURATION_S = 1.5
CLAIMED = 0.95
MIN_COVERED = 10
SEVEN = ("roll_stiffness", "roll_damping", "c_alpha_front", "c_alpha_rear", "cg_height", "cg_to_front_axle",
         "yaw_inertia")
STUDY_SENSORS = dataclasses.replace(SENSORS, steer=ChannelModel(noise_std=0.0003))  # as test_identify_coverage


def test_the_stated_binomial_tolerance():
    assert stats.binom.cdf(MIN_COVERED - 1, N_SETS, CLAIMED) == pytest.approx(0.020, abs=0.001)


def _maneuver(car, rng):
    direction, speed = int(rng.choice([1, -1])), float(rng.uniform(3.6, 4.6))
    kind = rng.integers(3)
    if kind == 0:
        return sim.fishhook(car, speed, direction=direction, handwheel_03g_rad=HANDWHEEL_03G_RAD, duration_s=DURATION_S)
    if kind == 1:
        return sim.jturn(car, speed, direction=direction, scalar=5.0, handwheel_03g_rad=HANDWHEEL_03G_RAD,
                         duration_s=DURATION_S)
    return sim.sine_with_dwell(car, speed, direction=direction, scalar=5.0, handwheel_03g_rad=HANDWHEEL_03G_RAD,
                               duration_s=DURATION_S)


def _data_set(root, k: int, rng: np.random.Generator):
    car = sim.load_preset("scale10")
    true = perturbed(car, roll_stiffness=rng.uniform(0.8, 1.3), roll_damping=rng.uniform(0.7, 1.3),
                     c_alpha_front=rng.uniform(0.85, 1.15), c_alpha_rear=rng.uniform(0.85, 1.15),
                     cg_height=rng.uniform(0.92, 1.08))
    true = with_values(true, {"yaw_inertia": car.inertia.yaw_kgm2 * rng.uniform(0.85, 1.15),
                              "cg_to_front_axle": car.geometry.cg_to_front_axle_m * rng.uniform(0.95, 1.05)})
    runs = [make_run(root / f"set{k}_run{r}", true_params=true, maneuver=_maneuver(car, rng), nominal_params=car,
                     sensors=STUDY_SENSORS, seed=int(rng.integers(2**31))) for r in range(RUNS)]
    return true, runs


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("inertia_coverage")
    rng = np.random.default_rng(4138)
    z = {p: [] for p in SEVEN}
    started = time.perf_counter()
    for k in range(N_SETS):
        true, runs = _data_set(root, k, rng)
        result = identify(runs, SEVEN, assess_structure=False)
        for name, e in result.estimates.items():
            z[name].append(e.half_widths_off(PARAMETERS[name].get(true)))
    return {p: np.array(v) for p, v in z.items()}, time.perf_counter() - started


@pytest.mark.slow
def test_yaw_inertia_and_cg_position_intervals_cover_the_truth(study, capsys):
    z, elapsed = study
    with capsys.disabled():
        print(f"\nseven-parameter coverage: {N_SETS} data sets, {N_SETS * RUNS} runs, {elapsed:.0f} s")
        for p, v in z.items():
            print(f"  {p:<17} covers the truth in {int(np.sum(v <= 1))} of {N_SETS} "
                  f"(shrunk 3x: {int(np.sum(3 * v <= 1))}); worst |error| / half-width {v.max():.2f}")
    assert all(int(np.sum(v <= 1.0)) >= MIN_COVERED for v in z.values()), z


@pytest.mark.slow
def test_intervals_shrunk_three_times_fail_the_same_check(study):
    z, _ = study
    assert int(np.sum(3.0 * z["yaw_inertia"] <= 1.0)) < MIN_COVERED, z["yaw_inertia"]
