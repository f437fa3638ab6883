"""Friction fall-off past peak slip (Dugoff's epsilon_r, spec 2.1) and what the slip limiter buys with it."""
import dataclasses

import numpy as np
import pytest

import sim
from rig.control.allocation import AllocationConfig, BrakeAllocator, BrakeRequest
from sim.tire import dugoff

CX, CA, FZ = 86500.0, 85000.0, 3877.0
SLIPS = np.linspace(-1.0, 0.0, 2001)


def braking_curve(eps_r, speed_mps):
    return np.array([-dugoff(FZ, s, 0.0, CX, CA, 1.0, 0.3, FZ, eps_r, speed_mps)[0] for s in SLIPS]) / FZ


def test_without_fall_off_a_locked_wheel_brakes_hardest():
    mu = braking_curve(0.0, 50 / 3.6)
    assert mu[0] == pytest.approx(1.0) and mu[0] >= mu.max() - 1e-12


@pytest.mark.parametrize("speed_kph, drop", [(50, 0.12), (80, 0.2)])
def test_with_fall_off_force_peaks_then_falls_to_lock_more_at_speed(speed_kph, drop):
    mu = braking_curve(sim.load_preset("suv_falloff").tire.friction_speed_decay_s_per_m, speed_kph / 3.6)
    k = int(np.argmax(mu))
    assert -0.4 < SLIPS[k] < -0.1                       # a peak at moderate slip ...
    assert mu[0] < (1.0 - drop) * mu[k]                # ... and less force locked


def test_presets_say_which_friction_model_they_use():
    suv, falloff = sim.load_preset("suv"), sim.load_preset("suv_falloff")
    assert suv.tire.friction_speed_decay_s_per_m == 0.0                  # the seed's results
    assert sim.load_preset("scale10").tire.friction_speed_decay_s_per_m == 0.0
    assert falloff.tire.friction_speed_decay_s_per_m == 0.015
    same = dataclasses.replace(falloff, name=suv.name, description=suv.description,
                               tire=dataclasses.replace(falloff.tire, friction_speed_decay_s_per_m=0.0))
    assert same == suv                                                   # nothing else differs


def _brake_right_wheels(car, allocation, seconds=1.5, dt=1e-3):
    """Full request on the right wheels, allocator on the true slip; (speed lost, lowest slip, heading)."""
    model, act, alloc = sim.Model(car), sim.BrakeActuator(car.brake, dt), BrakeAllocator(car.brake, allocation)
    x = model.initial_state(50 / 3.6)
    inputs, lowest = sim.Inputs(), 0.0
    for _ in range(int(round(seconds / dt))):
        y = model.outputs(x, inputs)
        lowest = min(lowest, float(y.slip_ratio.min()))
        inputs = sim.Inputs(brake_torque_Nm=act.step(alloc.torques(BrakeRequest(1e5, +1), y.slip_ratio)))
        x = model.step(x, inputs, dt)
    return 50 / 3.6 - model.speed_mps(x), lowest, x[sim.STATE_INDEX["yaw_rad"]]


def test_slip_limiter_brakes_harder_and_straighter_than_locked_wheels_with_fall_off():
    car = sim.load_preset("suv_falloff")
    locked = _brake_right_wheels(car, AllocationConfig(slip_soft=0.97, slip_hard=0.99))
    limited = _brake_right_wheels(car, AllocationConfig())
    assert locked[1] < -0.9 and limited[1] > -0.35
    assert limited[0] > 1.08 * locked[0]                                  # more speed taken off
    assert abs(limited[2]) < 0.8 * abs(locked[2])                         # less yaw from one-sided braking
    # the fall-off is what makes lock cost braking: the gain over lock is larger with it than without
    suv = sim.load_preset("suv")
    gain_off = _brake_right_wheels(suv, AllocationConfig())[0] / _brake_right_wheels(
        suv, AllocationConfig(slip_soft=0.97, slip_hard=0.99))[0]
    assert limited[0] / locked[0] > gain_off + 0.01
