"""ZN tuning: the linearised loop matches the model, K_u is the stability boundary, rules and similitude hold."""
import math

import numpy as np
import pytest

import sim
from rig.control.config import load_config
from rig.control.pid import PidGains
from rig.control.tuning import linearise, steady_cornering, tune, ultimate, zn_gains
from sim import kernel as K


@pytest.fixture(scope="module")
def suv_point():
    suv = sim.load_preset("suv")
    return suv, steady_cornering(suv, 50 / 3.6, 0.5 * sim.G_MPS2)


def test_operating_point_is_the_asked_turn(suv_point):
    _, point = suv_point
    assert point.ay_mps2 == pytest.approx(0.5 * sim.G_MPS2, rel=0.01)
    assert point.speed_mps == pytest.approx(50 / 3.6, rel=0.01)


def test_linear_plant_predicts_the_models_brake_step(suv_point):
    suv, point = suv_point
    lin = linearise(suv, point, "roll", rear_share=0.5, sensor_latency_s=0.0)
    n_plant = 11
    A, B, C = lin.A[:n_plant, :n_plant], lin.A[:n_plant, n_plant], lin.C  # plant part, input = actual torque
    model, dt, step_Nm = sim.Model(suv), lin.dt_s, 200.0
    share = np.array([0.0, 1.0, 0.0, 0.5])
    x_on, x_off = point.state.copy(), point.state.copy()
    z = np.zeros(n_plant)
    dyn = [K.U, K.V, K.R, K.PHI, K.PR, *range(K.OM, K.OM + 4), K.AXM, K.AYM]
    lin_roll, true_roll = [], []
    for _ in range(int(0.8 / dt)):
        x_on = model.step(x_on, sim.Inputs(steer_rad=point.steer_rad, brake_torque_Nm=step_Nm * share), dt)
        x_off = model.step(x_off, sim.Inputs(steer_rad=point.steer_rad), dt)
        z = A @ z + B * step_Nm
        lin_roll.append(z[dyn.index(K.PHI)])
        true_roll.append(x_on[K.PHI] - x_off[K.PHI])
    lin_roll, true_roll = np.array(lin_roll), np.array(true_roll)
    assert true_roll[-1] < 0.0  # braking the outer wheels lowers the roll
    assert np.max(np.abs(lin_roll - true_roll)) < 0.05 * np.max(np.abs(true_roll))
    assert C.shape[0] == lin.A.shape[0]


@pytest.mark.parametrize("loop", ["roll", "ltr"])
def test_ultimate_gain_is_the_stability_boundary(suv_point, loop):
    suv, point = suv_point
    lin = linearise(suv, point, loop, rear_share=0.5, sensor_latency_s=0.002, measurement_filter_s=0.01)
    k_u, t_u = ultimate(lin)
    assert lin.closed_loop_radius(0.95 * k_u) < 1.0 < lin.closed_loop_radius(1.05 * k_u)
    assert 0.2 < t_u < 3.0


def test_zn_pid_rule_in_parallel_form():
    g = zn_gains("zn-pid", 1000.0, 0.8, 1.0, PidGains(kp=1.0, ki=0.0, kd=0.0, threshold=0.5))
    assert (g.kp, g.ki, g.kd) == pytest.approx((600.0, 600.0 / 0.4, 600.0 * 0.1))
    half = zn_gains("zn-pi", 1000.0, 0.8, 0.5, PidGains(kp=1.0, ki=0.0, kd=0.0))
    assert (half.kp, half.ki, half.kd) == pytest.approx((225.0, 225.0 / (0.8 / 1.2), 0.0))
    assert g.threshold == 0.5
    with pytest.raises(ValueError, match="rule"):
        zn_gains("cohen-coon", 1.0, 1.0, 1.0, PidGains(kp=1.0, ki=0.0, kd=0.0))


def test_ultimate_gain_and_period_scale_by_similitude(suv_point):
    suv, point = suv_point
    car = sim.load_preset("scale10")
    full = tune(suv, load_config(), "roll", point=point)
    small = tune(car, load_config().for_car(car), "roll")
    lam_l, lam_m = car.scale.length_ratio, car.scale.mass_ratio
    assert small.ultimate_gain / full.ultimate_gain == pytest.approx(lam_m * lam_l, rel=0.01)
    assert small.ultimate_period_s / full.ultimate_period_s == pytest.approx(math.sqrt(lam_l), rel=0.01)
