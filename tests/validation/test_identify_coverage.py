"""Coverage study of validation.identify's 95 % intervals on synthetic runs with known truth.

Each data set is a car with random factors on the five identifiable parameters (roll stiffness
0.8-1.3, roll damping 0.7-1.3, cornering stiffnesses 0.85-1.15, CG height 0.92-1.08), driven 1 to 5
times (fishhooks and J-turns, both directions, entry speed 3.6-4.6 m/s) through runlog_factory's
sensors (noise, gyro bias, latency, DBC quantisation, the factory's brake pulses), identified from
the nominal car. The measured coverage is printed; every parameter's must reach 90 %. The same fits
with intervals half as wide must fail that bar, so the study can tell honest intervals from narrow ones.

The steering feedback is a 12-bit servo's (0.3 mrad noise, as in test_validation_identify): with
1 mrad the errors-in-variables bias of the noisy steering input (a bias, not a spread: it does not
shrink with more runs) is covered by no part of the interval, and the front cornering stiffness's
coverage on these 16 sets falls to 87.5 % (README, identification).
"""
import dataclasses
import math
import time

import numpy as np
import pytest

import sim
from firmware_proto.sensors import ChannelModel
from runlog_factory import HANDWHEEL_03G_RAD, SENSORS, make_run, perturbed
from validation.identify import DEFAULT_PARAMETERS, PARAMETERS, identify

N_SETS = 16
RUN_COUNTS = (1, 2, 3, 4, 5, 1, 2, 3, 1, 2, 4, 1, 3, 2, 5, 1)  # every count 1-5, shorter ones more often
DURATION_S = 1.5
STUDY_SENSORS = dataclasses.replace(SENSORS, steer=ChannelModel(noise_std=0.0003))


def _data_set(root, k: int, rng: np.random.Generator):
    car = sim.load_preset("scale10")
    factors = dict(roll_stiffness=rng.uniform(0.8, 1.3), roll_damping=rng.uniform(0.7, 1.3),
                   c_alpha_front=rng.uniform(0.85, 1.15), c_alpha_rear=rng.uniform(0.85, 1.15),
                   cg_height=rng.uniform(0.92, 1.08))
    true = perturbed(car, **factors)
    runs = []
    for r in range(RUN_COUNTS[k]):
        direction = int(rng.choice([1, -1]))
        speed = float(rng.uniform(3.6, 4.6))
        if rng.random() < 0.5:
            man = sim.fishhook(car, speed, direction=direction, handwheel_03g_rad=HANDWHEEL_03G_RAD,
                               duration_s=DURATION_S)
        else:
            man = sim.jturn(car, speed, direction=direction, scalar=5.0, handwheel_03g_rad=HANDWHEEL_03G_RAD,
                            duration_s=DURATION_S)
        runs.append(make_run(root / f"set{k}_run{r}", true_params=true, maneuver=man, nominal_params=car,
                             sensors=STUDY_SENSORS, seed=int(rng.integers(2**31))))
    return true, runs


@pytest.mark.slow
def test_nominal_95_percent_intervals_cover_the_truth_in_90_percent(tmp_path, capsys):
    rng = np.random.default_rng(2026)
    z = {p: [] for p in DEFAULT_PARAMETERS}  # |ln(estimate / truth)| / half-width of the 95 % interval
    started = time.perf_counter()
    for k in range(N_SETS):
        true, runs = _data_set(tmp_path, k, rng)
        result = identify(runs, assess_structure=False)  # the structure check is tested in test_validation_structure
        for name, e in result.estimates.items():
            truth = PARAMETERS[name].get(true)
            half = math.log(e.ci95[1] / e.value)
            z[name].append(abs(math.log(e.value / truth)) / half)
    elapsed = time.perf_counter() - started
    coverage = {p: float(np.mean(np.array(v) <= 1.0)) for p, v in z.items()}
    narrow = {p: float(np.mean(np.array(v) <= 0.5)) for p, v in z.items()}
    with capsys.disabled():
        print(f"\nidentification coverage study: {N_SETS} data sets, {sum(RUN_COUNTS)} runs, {elapsed:.0f} s")
        for p in DEFAULT_PARAMETERS:
            print(f"  {p:<15} nominal 95 % interval covers the truth in {coverage[p]:6.1%} "
                  f"(half-width intervals: {narrow[p]:6.1%}); worst |error| / half-width {max(z[p]):.2f}")
    assert all(c >= 0.9 for c in coverage.values()), coverage
    assert any(c < 0.9 for c in narrow.values()), narrow  # the study has the power to see narrow intervals
