"""The roll mode against CommonRoad's multi-body model (sim/README.md, "The roll mode").

The comparison code is bench/bench_commonroad.py's (one implementation): it maps CommonRoad's vehicle 3 to
8-DOF terms, runs both models on one road-wheel profile and linearises them about straight running.
"""
import importlib.util
import math
from dataclasses import replace

import pytest

import sim
from repo_paths import REPO

_spec = importlib.util.spec_from_file_location(
    "bench_commonroad", REPO / "bench" / "bench_commonroad.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_default_roll_mode_is_the_fixed_axis_formula_and_slip_at_cg_rolls_about_the_cg():
    suv = sim.load_preset("suv")
    f_hz, zeta = bench.eight_dof_roll_mode(suv, 0.5)
    assert f_hz == pytest.approx(suv.roll_natural_frequency_hz, rel=0.01)    # about the roll axis: I_xs + m_s h^2
    assert zeta == pytest.approx(suv.roll_damping_ratio, rel=0.05)
    g, ms = suv.geometry, suv.mass.sprung_kg
    h = g.sprung_cg_above_roll_axis_m
    at_cg = replace(suv, geometry=replace(g, tire_slip_point_above_roll_axis_m=h))
    f_cg, _ = bench.eight_dof_roll_mode(at_cg, 0.5)
    # tires that hold the sprung CG make it roll about the CG: inertia I_xs instead of I_xs + m_s h^2
    k = suv.suspension.roll_stiffness_Nm_per_rad - ms * sim.G_MPS2 * h
    assert f_cg == pytest.approx(math.sqrt(k / suv.inertia.roll_sprung_kgm2) / (2 * math.pi), rel=0.01)
    assert f_cg > 1.6 * f_hz


@pytest.fixture(scope="module")
def commonroad():
    pytest.importorskip("vehiclemodels", reason="needs the bench extra (commonroad-vehicle-models)")
    p = bench.vehicle3()
    suv = sim.load_preset("suv")
    amplitude = 6.5 * sim.delta_03g(suv) / suv.steering.ratio
    return p, bench.commonroad_run(p, 50 / 3.6, amplitude, seconds=3.0)


@pytest.mark.slow
def test_commonroad_mapping_with_slip_at_cg_rates_above_0p9_and_peaks_within_10_percent(commonroad):
    p, cr = commonroad
    cars = bench.mapped_cars(p)
    rows = bench.compare(cr, bench.eight_dof_run(cars["... + MF's mu_y, K_y ~ F_z"], cr))
    for name, (r, peak_error, _) in rows.items():
        assert r >= 0.9, name
        assert abs(peak_error) <= 0.10, name
    # the model's own kinematics (slip at the roll axis) rate roll lower on the same profile: the extension is
    # what closes the gap, not a retuning
    own = bench.compare(cr, bench.eight_dof_run(cars["series tire"], cr))
    assert own["roll_rad"][0] < rows["roll_rad"][0] - 0.05


@pytest.mark.slow
def test_commonroad_roll_mode_drops_to_the_8dof_one_with_slip_at_the_wheels(commonroad):
    p, _ = commonroad
    mb_hz, _ = bench.mb_roll_mode(p, 0.5)
    rigid = bench.copy.deepcopy(p)
    rigid.K_ras *= 1000
    mb_wheels_hz, _ = bench.mb_roll_mode(rigid, 0.5, bench.mb_dynamics(slip_at_wheel_centres=True))
    cars = bench.mapped_cars(p)
    own_hz, _ = bench.eight_dof_roll_mode(cars["series tire"], 0.5)
    at_cg_hz, _ = bench.eight_dof_roll_mode(cars["series tire + slip at CG"], 0.5)
    assert mb_hz == pytest.approx(at_cg_hz, rel=0.05)          # both roll about the sprung CG
    assert mb_wheels_hz == pytest.approx(own_hz, rel=0.05)     # both roll about the ground-level axis
    assert mb_hz > 1.5 * mb_wheels_hz
