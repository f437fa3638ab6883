"""Rolling resistance opposes the wheel's spin and vanishes at rest (sgn(omega) ~ tanh(omega/omega_eps)).

Without the sign, f_rr R_w F_z acted as a constant backward torque: the as-built 1/10 car (f_rr = 0.015) left
at rest with no inputs reached -2.7 m/s in 20 s.
"""
from dataclasses import replace

import numpy as np
import pytest

import sim
from sim import kernel as K

F_RR = 0.015


def _with_rolling_resistance(name: str) -> sim.VehicleParams:
    p = sim.load_preset(name)
    if p.wheel.rolling_resistance == 0.0:
        p = replace(p, wheel=replace(p.wheel, rolling_resistance=F_RR))
    return p


@pytest.mark.parametrize("name", sim.preset_names())
def test_a_car_at_rest_with_no_inputs_stays_at_rest(name):
    p = _with_rolling_resistance(name)
    res = sim.simulate_inputs(p, np.array([0.0, 5.0]), np.zeros(2), 0.0)
    assert np.abs(res["speed_mps"]).max() < 1e-9
    assert np.abs(res.wheel("wheel_speed_{w}_radps")).max() < 1e-9
    # the deliberately broken variant: the unsigned term's torque on a standing wheel is not zero
    dx, _ = K.outputs_at(np.zeros(K.NX), 0.0, np.zeros(4), np.zeros(4), K.pack_params(p))
    assert np.all(dx[K.OM:K.OM + 4] == 0.0)
    unsigned = -p.wheel.radius_m * F_RR * p.static_normal_force_N / p.wheel.inertia_kgm2
    assert np.all(np.abs(unsigned) > 1.0)


def test_a_coasting_car_slows_to_rest_without_reversing():
    p = sim.load_preset("scale10_asbuilt")
    res = sim.simulate_inputs(p, np.array([0.0, 30.0]), np.zeros(2), 3.0)
    u = res["speed_mps"]
    omega = res.wheel("wheel_speed_{w}_radps")
    assert np.all(np.diff(u) <= 1e-9)               # never speeds up
    assert u.min() >= 0.0 and omega.min() >= 0.0     # never reverses
    assert u[-1] < 1e-3                              # at rest (3 m/s at 0.15-0.17 m/s^2 stops in ~20 s)
    # at speed the deceleration is f_rr g plus drag, as before the sign
    t = res["t_s"]
    decel = (u[0] - np.interp(1.0, t, u)) / 1.0
    drag = 0.5 * p.aero.air_density_kgpm3 * p.aero.drag_area_m2 * 2.9 ** 2 / p.mass.total_kg
    assert decel == pytest.approx(F_RR * sim.G_MPS2 + drag, rel=0.05)


@pytest.mark.parametrize("speed_mps,rtol", [(1.0, 1e-7), (3.0, 1e-15), (10.0, 1e-15)])
def test_at_speed_the_wheel_torque_is_the_unsigned_law(speed_mps, rtol):
    """At 1 m/s (9 omega_eps on the 1/10 car) the wheel's acceleration moves by 3e-9 of itself; above
    19 omega_eps tanh is exactly 1 and the rolling wheel's equation is the unsigned one bit for bit."""
    p = _with_rolling_resistance("scale10_asbuilt")
    P = K.pack_params(p)
    x = np.zeros(K.NX)
    x[K.U] = speed_mps
    x[K.OM:K.OM + 4] = speed_mps / p.wheel.radius_m * 0.99
    dx, aux = K.outputs_at(x, 0.05, np.zeros(4), np.zeros(4), P)
    rw, iw = p.wheel.radius_m, p.wheel.inertia_kgm2
    want = (-rw * aux[K.A_FXW:K.A_FXW + 4] - rw * F_RR * aux[K.A_FZ:K.A_FZ + 4]) / iw
    np.testing.assert_allclose(dx[K.OM:K.OM + 4], want, rtol=rtol)
