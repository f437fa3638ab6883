"""Brake allocation: outer wheels only, per-wheel limits, slip limiter, torque-to-duty map."""
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import sim
from rig.control.allocation import AllocationConfig, BrakeAllocator, BrakeRequest

NO_SLIP = np.zeros(4)


@pytest.fixture(scope="module")
def suv():
    return sim.load_preset("suv")


@settings(deadline=None)  # the first example may load or compile the allocation kernel
@given(torque=st.floats(0.0, 1e5), side=st.sampled_from([-1, 1]), share=st.floats(0.0, 1.0),
       slip=st.lists(st.floats(-1.0, 0.5), min_size=4, max_size=4))
def test_never_brakes_inner_wheels_and_respects_limits(torque, side, share, slip):
    brake = sim.load_preset("suv").brake
    alloc = BrakeAllocator(brake, AllocationConfig(rear_share=share))
    t = alloc.torques(BrakeRequest(torque, side), np.array(slip))
    inner = [0, 2] if side > 0 else [1, 3]  # right side outer -> left wheels inner
    assert np.all(t[inner] == 0.0)
    assert np.all(t >= 0.0) and np.all(t <= brake.torque_max_Nm)


def test_outer_front_gets_request_outer_rear_its_share(suv):
    alloc = BrakeAllocator(suv.brake, AllocationConfig(rear_share=0.5))
    assert alloc.torques(BrakeRequest(1000.0, +1), NO_SLIP).tolist() == [0.0, 1000.0, 0.0, 500.0]
    assert alloc.torques(BrakeRequest(1000.0, -1), NO_SLIP).tolist() == [1000.0, 0.0, 500.0, 0.0]
    assert alloc.torques(BrakeRequest(1000.0, 0), NO_SLIP).tolist() == [0.0] * 4


def test_per_wheel_limits(suv):
    alloc = BrakeAllocator(suv.brake, AllocationConfig(rear_share=1.0))
    t = alloc.torques(BrakeRequest(1e6, +1), NO_SLIP)
    assert t[1] == suv.brake.torque_max_front_Nm and t[3] == suv.brake.torque_max_rear_Nm


def test_slip_limiter_derates_between_soft_and_hard(suv):
    alloc = BrakeAllocator(suv.brake, AllocationConfig(rear_share=0.5, slip_soft=0.1, slip_hard=0.2))
    t = alloc.torques(BrakeRequest(1000.0, +1), np.array([0.0, -0.15, 0.0, -0.5]))
    assert t[1] == pytest.approx(500.0) and t[3] == 0.0
    assert alloc.torques(BrakeRequest(1000.0, +1), np.array([0.0, -0.05, 0.0, 0.0]))[1] == 1000.0


def test_duty_inverts_the_cars_pwm_map_with_deadband(suv):
    brake = dataclasses.replace(suv.brake, pwm_duty_points=(0.0, 0.1, 0.6, 1.0),
                                pwm_torque_fraction_points=(0.0, 0.0, 0.5, 1.0))
    alloc = BrakeAllocator(brake, AllocationConfig(rear_share=0.5))
    cmd = alloc.command(BrakeRequest(1500.0, +1), NO_SLIP)
    assert cmd.duty[0] == 0.0 and cmd.duty[2] == 0.0  # no torque: duty 0, not the deadband edge
    assert cmd.duty[1] == pytest.approx(0.6)  # 1500 of 3000 N·m is fraction 0.5
    assert np.allclose(brake.duty_to_torque_Nm(cmd.duty), cmd.torque_Nm)


@pytest.mark.parametrize("bad", [dict(rear_share=1.5), dict(slip_soft=0.3, slip_hard=0.2), dict(slip_soft=0.0)])
def test_bad_config_rejected(bad):
    with pytest.raises(ValueError, match="allocation"):
        AllocationConfig(**bad)
