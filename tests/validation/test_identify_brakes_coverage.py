"""Coverage study of the brake delay's and the brake map gain's 95 % intervals (validation.identify, the
longitudinal group) on synthetic straight-line braking runs with known truth.

Each data set is a car whose brake delay is a whole number of the factory's 0.25 ms steps from 5 to 40 ms
(the nominal car has none) and whose brake torques at full duty are 0.7-1.3 times the nominal (front and
rear alike), and which differs from the nominal in the lateral five too (roll stiffness and damping,
cornering stiffnesses, CG height: the CG height moves the load onto the front wheels under braking, which
the longitudinal fit does not fit). It is driven 1 or 2 times through sim.catalog.straight_braking with its
brake program (entry speed 3.5-4.6 m/s) and runlog_factory's sensors, and identified from the nominal car.

The claim is 95 %. With N_SETS = 20 data sets a parameter's intervals cover the truth in at least
MIN_COVERED = 17 of them unless the intervals are too narrow: an honest 95 % interval covers 16 or fewer of
20 with binomial probability 1.6 %. The same fits with intervals shrunk 3x must fail that bar.
"""
import math
import time

import numpy as np
import pytest
from scipy import stats

import sim
from runlog_factory import make_run, perturbed
from sim.catalog import straight_braking, straight_braking_duty
from validation.identify import BRAKE_PARAMETERS, PARAMETERS, identify, with_values

N_SETS = 20
RUN_COUNTS = (1, 2) * 10
CLAIMED = 0.95
MIN_COVERED = 17
FACTORY_STEP_S = 0.00025  # runlog_factory's integration step: the true car's delay ring counts these


def test_the_stated_binomial_tolerance():
    assert stats.binom.cdf(MIN_COVERED - 1, N_SETS, CLAIMED) == pytest.approx(0.016, abs=0.001)


def _data_set(root, k: int, rng: np.random.Generator):
    car = sim.load_preset("scale10")
    true = perturbed(car, roll_stiffness=rng.uniform(0.8, 1.3), roll_damping=rng.uniform(0.7, 1.3),
                     c_alpha_front=rng.uniform(0.85, 1.15), c_alpha_rear=rng.uniform(0.85, 1.15),
                     cg_height=rng.uniform(0.92, 1.08))
    delay_s = int(rng.integers(20, 161)) * FACTORY_STEP_S
    true = with_values(true, {"brake_delay": delay_s,
                              "brake_gain": car.brake.torque_max_front_Nm * rng.uniform(0.7, 1.3)})
    runs = []
    for r in range(RUN_COUNTS[k]):
        man = straight_braking(car, float(rng.uniform(3.5, 4.6)))
        runs.append(make_run(root / f"set{k}_run{r}", true_params=true, maneuver=man, nominal_params=car,
                             brake_schedule=lambda t: straight_braking_duty(car, t), seed=int(rng.integers(2**31))))
    return true, runs


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """|error| / half-width of each parameter's interval in each data set, and the study's time."""
    root = tmp_path_factory.mktemp("brake_coverage")
    rng = np.random.default_rng(1224)
    z = {p: [] for p in BRAKE_PARAMETERS}
    half = {p: [] for p in BRAKE_PARAMETERS}  # the half-width: in s (delay), relative (gain)
    started = time.perf_counter()
    for k in range(N_SETS):
        true, runs = _data_set(root, k, rng)
        result = identify(runs, BRAKE_PARAMETERS, assess_structure=False)
        for name, e in result.estimates.items():
            z[name].append(e.half_widths_off(PARAMETERS[name].get(true)))
            half[name].append(e.ci95[1] - e.value if e.scale == "linear" else math.log(e.ci95[1] / e.value))
    return ({p: np.array(v) for p, v in z.items()}, time.perf_counter() - started,
            {p: np.array(v) for p, v in half.items()})


def covered(z: np.ndarray, shrink: float = 1.0) -> int:
    """How many intervals, shrunk `shrink` times about their estimate, cover the truth."""
    return int(np.sum(z * shrink <= 1.0))


@pytest.mark.slow
def test_brake_delay_and_gain_intervals_cover_the_truth_at_the_claimed_rate(study, capsys):
    z, elapsed, half = study
    with capsys.disabled():
        print(f"\nbrake identification coverage: {N_SETS} data sets, {sum(RUN_COUNTS)} runs, {elapsed:.0f} s")
        for p, v in z.items():
            print(f"  {p:<12} 95 % interval covers the truth in {covered(v)} of {N_SETS} "
                  f"(shrunk 3x: {covered(v, 3.0)}); worst |error| / half-width {v.max():.2f}, "
                  f"median half-width {np.median(half[p]):.3g} {'s' if p == 'brake_delay' else '(of ln)'}")
    assert all(covered(v) >= MIN_COVERED for v in z.values()), {p: covered(v) for p, v in z.items()}


@pytest.mark.slow
def test_intervals_shrunk_three_times_fail_the_same_check(study):
    z, _, _ = study
    assert all(covered(v, 3.0) < MIN_COVERED for v in z.values()), {p: covered(v, 3.0) for p, v in z.items()}


@pytest.mark.slow
def test_the_intervals_are_narrow_enough_to_be_useful(study):
    """Coverage alone is met by wide intervals: these tell the study's cars apart (delays 5-40 ms, gains
    0.7-1.3), median half-widths under 1 ms and 1 % (measured: 0.50 ms and 0.25 %)."""
    _, _, half = study
    assert np.median(half["brake_delay"]) < 1e-3 and np.median(half["brake_gain"]) < 0.01, half
