"""sim.measure against the closed forms it inverts: a car's loads at a known CG, pendulums of known inertia, a
free decay of a known roll mode (the model's own frequency and damping ratio)."""
import math

import numpy as np
import pytest

import sim
from sim import measure as M
from rollover.settings import ConfigError


def _loads(total_kg, lf, L, left_share=0.5):
    front, rear = total_kg * (L - lf) / L, total_kg * lf / L
    return M.AxleLoads(front * left_share, front * (1 - left_share), rear * left_share, rear * (1 - left_share))


def test_cg_from_four_scales_and_an_axle_lift():
    L, lf, h, r, m = 0.25, 0.11, 0.075, 0.034, 2.5
    level = _loads(m, lf, L, left_share=0.52)
    theta = math.radians(20.0)
    # lifted rear: the CG (h - r above the axles' line) shifts forward by (h - r) sin(theta) along the ground
    lf_lifted = lf * math.cos(theta) - (h - r) * math.sin(theta)
    front_lifted = m * (L * math.cos(theta) - lf_lifted) / (L * math.cos(theta))
    cg = M.cg_from_axle_lift(L, level, wheel_radius_m=r, lifted_front_kg=front_lifted, lift_m=L * math.sin(theta),
                             track_m=0.156)
    assert cg.total_kg == pytest.approx(m)
    assert cg.cg_to_front_axle_m == pytest.approx(lf) and cg.cg_to_rear_axle_m == pytest.approx(L - lf)
    assert cg.cg_height_m == pytest.approx(h, rel=1e-9)
    assert cg.cg_left_of_centre_m == pytest.approx(0.156 * 0.02)


def test_a_lift_that_moves_no_load_or_exceeds_the_wheelbase_is_named():
    level = _loads(2.5, 0.11, 0.25)
    with pytest.raises(ConfigError, match="lifted front load"):
        M.cg_from_axle_lift(0.25, level, 0.034, lifted_front_kg=level.front, lift_m=0.08)
    with pytest.raises(ConfigError, match="lift_m: expected less than the wheelbase"):
        M.cg_from_axle_lift(0.25, level, 0.034, lifted_front_kg=2.0, lift_m=0.3)
    with pytest.raises(ConfigError, match="wheelbase_m: expected a finite number > 0"):
        M.cg_from_axle_lift(0.0, level)


def test_tip_angle_gives_the_ssf_height():
    car = sim.load_preset("scale10")
    theta = math.atan(car.ssf)  # tan(theta) = t / (2 h)
    assert M.cg_height_from_tip_angle(car.geometry.track_mean_m, theta) == pytest.approx(car.geometry.cg_height_m)


def _pendulum_period(inertia, stiffness):
    return 2 * math.pi * math.sqrt(inertia / stiffness)


def test_bifilar_and_trifilar_invert_their_small_swing_periods():
    m, d, L, inertia = 2.5, 0.2, 1.2, 0.0418
    period = _pendulum_period(inertia, m * M.G_MPS2 * d * d / (4 * L))  # torque per rad: m g d^2 / (4 L)
    assert M.bifilar_inertia_kgm2(m, d, L, period) == pytest.approx(inertia)
    R, mp, ip = 0.15, 0.4, 0.004
    k = M.G_MPS2 * R * R / L  # trifilar: torque per rad per kg is g R^2 / L
    loaded = _pendulum_period(inertia + ip, (m + mp) * k)
    empty = _pendulum_period(ip, mp * k)
    assert M.trifilar_inertia_kgm2(m, R, L, loaded, platform_kg=mp, platform_period_s=empty) == pytest.approx(inertia)
    with pytest.raises(ConfigError, match="platform_period_s"):
        M.trifilar_inertia_kgm2(m, R, L, loaded, platform_kg=mp)


def test_sprung_roll_inertia_removes_the_unsprung_and_offset_parts():
    ixs, ms, mu, hs, hu, t = 0.008, 2.2, 0.3, 0.08, 0.034, 0.156
    m = ms + mu
    h = (ms * hs + mu * hu) / m
    total = ixs + ms * (hs - h) ** 2 + mu * ((t / 2) ** 2 + (hu - h) ** 2)
    assert M.sprung_roll_inertia_kgm2(total, m, h, ms, hs, mu, hu, t) == pytest.approx(ixs)


def test_roll_decay_recovers_the_models_roll_mode():
    car = sim.load_preset("scale10")
    fn, zeta = car.roll_natural_frequency_hz, car.roll_damping_ratio
    wn = 2 * math.pi * fn
    wd = wn * math.sqrt(1 - zeta ** 2)
    t = np.arange(0, 1.0, 1e-3)
    roll = 0.05 * np.exp(-zeta * wn * t) * np.cos(wd * t) + 0.001  # settles at a small offset
    decay = M.roll_decay(t, roll)
    assert decay.damping_ratio == pytest.approx(zeta, rel=0.02)
    assert decay.natural_frequency_hz == pytest.approx(fn, rel=0.01)
    g, s = car.geometry, car.suspension
    front = s.roll_stiffness_front_Nm_per_rad / s.roll_stiffness_Nm_per_rad
    roll_susp = M.roll_stiffness_damping(decay, car.mass.sprung_kg, g.sprung_cg_above_roll_axis_m,
                                         car.inertia.roll_sprung_kgm2, front_share=front)
    assert roll_susp.stiffness_Nm_per_rad == pytest.approx(s.roll_stiffness_Nm_per_rad, rel=0.02)
    assert roll_susp.damping_Nms_per_rad == pytest.approx(s.roll_damping_Nms_per_rad, rel=0.04)
    assert roll_susp.front_stiffness == pytest.approx(s.roll_stiffness_front_Nm_per_rad, rel=0.02)


def test_roll_decay_with_noise_and_the_refusals():
    rng = np.random.default_rng(3)
    t = np.arange(0, 1.0, 1e-3)
    wn, zeta = 2 * math.pi * 8.0, 0.1
    x = np.exp(-zeta * wn * t) * np.cos(wn * math.sqrt(1 - zeta ** 2) * t) + 0.002 * rng.standard_normal(t.size)
    smooth = np.convolve(x, np.ones(9) / 9, mode="same")  # what a 1 kHz IMU trace gets after a light filter
    assert M.roll_decay(t, smooth).damping_ratio == pytest.approx(zeta, rel=0.1)
    with pytest.raises(ConfigError, match="found 0 positive peaks"):
        M.roll_decay(t, -np.ones_like(t) * np.linspace(1, 0, t.size))
    with pytest.raises(ConfigError, match="increasing times"):
        M.roll_decay(t[::-1], x)
