"""The straight-line braking run end to end: `rig run` (rig.hil.session.run, the emulated 1/10 car in a thread
on a virtual bus, as `rig run --emulate --car-mode thread` does) plays the maneuver's brake program open loop on
all four brakes, and `rig identify` (validation.identify) fits the brake actuator's delay and gain from that one
run directory. The emulated car's brakes are the truth: scale10's with a 20 ms pure delay and the map's gain
x1.15, while the run names plain scale10 (delay 0, gain 0.507 N*m), the start of the fit.

The loop runs at half rate (500 Hz, the contract's rates and timeouts scaled by 0.5), as tests/rig/hil/test_hil_virtual.py
does, so it keeps its timing on a shared 2-core machine."""
import uuid

import numpy as np
import pytest
from scipy import stats

import sim
from rig.hil import session
from rig.hil.busconfig import BusConfig
from rig.hil.harness import emulated_car
from rig.hil.loop import LoopConfig
from rig.hil.record import read_trace
from rig.hil.scheduler import RealtimeRequest
from validation.identify import BRAKE_PARAMETERS, default_parameters, identify, with_values

pytestmark = pytest.mark.hil  # the rig's fixed-rate loop in real time against the emulated car

RATE_SCALE = 0.5
TRUE_DELAY_S = 0.02
TRUE_GAIN_FACTOR = 1.15


@pytest.fixture(scope="module")
def braking_run(tmp_path_factory):
    car = sim.load_preset("scale10")
    truth = with_values(car, {"brake_delay": TRUE_DELAY_S,
                              "brake_gain": car.brake.torque_max_front_Nm * TRUE_GAIN_FACTOR})
    maneuver = sim.catalog.resolve("straight-braking", car, sim.car_speed_mps(car, 50 / 3.6))
    bus_cfg = BusConfig.parse(f"virtual:brakes-{uuid.uuid4().hex[:8]}")
    loop = LoopConfig(rate_hz=1000.0 * RATE_SCALE, rate_scale=RATE_SCALE, spin_s=0.0, phase_guard_s=300e-6,
                      realtime=RealtimeRequest(priority=10))
    spec = session.RunSpec(bus=bus_cfg, car=car, maneuver=maneuver, controller="none", loop=loop,
                           runs_dir=tmp_path_factory.mktemp("runs"), driven_car=truth, emulated=True)
    bus = bus_cfg.open()
    try:
        with emulated_car(truth, bus_cfg, RATE_SCALE, maneuver.speed_mps, realtime=RealtimeRequest(priority=10)):
            outcome = session.run(spec, bus=bus)
    finally:
        bus.shutdown()
    assert outcome.result.status == "complete", outcome.result.status
    return car, truth, maneuver, outcome.run_dir


def test_rig_run_plays_the_brake_program_on_all_four_wheels(braking_run):
    car, _, maneuver, run_dir = braking_run
    trace = read_trace(run_dir / "trace.arrow").to_pydict()
    phase = np.array(trace["phase"])
    duty = np.array([trace[f"brake_duty_{w}"] for w in ("fl", "fr", "rl", "rr")]).T
    during = phase == "maneuver"
    t_s = np.array(trace["t_s"])[during]
    want = maneuver.brake_duty(t_s - t_s[0])  # maneuver time: t = 0 at its first tick
    assert set(np.round(np.unique(want), 6)) == {0.0, 0.15, 0.25, 0.32}
    np.testing.assert_allclose(duty[during], np.repeat(want[:, None], 4, axis=1), atol=1e-3)  # the law is "none"
    assert default_parameters([run_dir]) == BRAKE_PARAMETERS


def widening_to_999(estimate) -> float:
    """The 99.9 % interval's half-width in half-widths of the 95 % one (the estimate's own coverage factor), at
    the estimate's degrees of freedom."""
    return float(stats.t.ppf(0.9995, estimate.dof) / estimate.coverage_factor)


def test_rig_identify_covers_the_emulated_cars_brakes(braking_run):
    car, truth, _, run_dir = braking_run
    result = identify([run_dir], BRAKE_PARAMETERS, assess_structure=False)
    delay, gain = result.estimates["brake_delay"], result.estimates["brake_gain"]
    print(f"\nbrake_delay {delay.value * 1e3:.2f} ms, 95 % {delay.ci95[0] * 1e3:.2f}..{delay.ci95[1] * 1e3:.2f} ms "
          f"(truth {TRUE_DELAY_S * 1e3:.0f} ms); brake_gain {gain.value:.4f} N*m, 95 % "
          f"{gain.ci95[0]:.4f}..{gain.ci95[1]:.4f} (truth {truth.brake.torque_max_front_Nm:.4f})")
    # One run's 95 % interval misses the truth in one run of 20 by design (a real-time run differs each time: 20.01..
    # 20.86 ms was seen); how often the intervals cover is validation's coverage study's claim
    # (tests/validation/test_identify_brakes_coverage.py). Here, one run: the truth within the 99.9 % interval of the
    # same t distribution, which a calibrated fit misses once in 1,000 runs.
    assert delay.half_widths_off(TRUE_DELAY_S) <= widening_to_999(delay), delay
    assert gain.half_widths_off(truth.brake.torque_max_front_Nm) <= widening_to_999(gain), gain
    # the fit moved off the run's nominal car (delay 0, gain 0.507 N*m) to the truth, by more than the widened bound:
    # the bound still tells the nominal car from the truth
    assert not gain.ci95[0] < car.brake.torque_max_front_Nm < gain.ci95[1]
    assert delay.half_widths_off(0.0) > widening_to_999(delay), delay
    assert gain.half_widths_off(car.brake.torque_max_front_Nm) > widening_to_999(gain), gain
