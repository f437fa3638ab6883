"""Dugoff tire: friction circle, lock, linear region (spec 2.1, 11.3)."""
import math

from hypothesis import given, settings, strategies as st

from sim.tire import dugoff

CX, CA, FZ = 86500.0, 85000.0, 3877.0


@settings(max_examples=400, deadline=None)
@given(sigma=st.floats(-1.0, 1.0), alpha=st.floats(-1.2, 1.2), fz=st.floats(0.0, 2e4),
       mu=st.floats(0.1, 1.5), kappa=st.floats(0.0, 0.3))
def test_resultant_never_exceeds_friction_circle(sigma, alpha, fz, mu, kappa):
    fx, fy = dugoff(fz, sigma, math.tan(alpha), CX, CA, mu, kappa, FZ, 0.0, 10.0)
    assert math.isfinite(fx) and math.isfinite(fy)
    assert math.hypot(fx, fy) <= mu * fz * (1 + 1e-9) + 1e-9


def test_locked_wheel_gives_finite_sliding_force():
    fx, fy = dugoff(FZ, -1.0, math.tan(0.05), CX, CA, 1.0, 0.0, FZ, 0.0, 10.0)
    assert math.isfinite(fx) and math.isfinite(fy)
    assert fx < 0 and fy > 0
    assert math.hypot(fx, fy) <= FZ * (1 + 1e-12)


def test_no_slip_no_force_and_no_load_no_force():
    assert dugoff(FZ, 0.0, 0.0, CX, CA, 1.0, 0.0, FZ, 0.0, 10.0) == (0.0, 0.0)
    assert dugoff(0.0, -0.2, math.tan(0.1), CX, CA, 1.0, 0.0, FZ, 0.0, 10.0) == (0.0, 0.0)


def test_linear_region_and_signs():
    fx, fy = dugoff(FZ, 0.0, math.tan(0.005), CX, CA, 1.0, 0.0, FZ, 0.0, 10.0)
    assert fy == __import__("pytest").approx(CA * math.tan(0.005))
    fx, _ = dugoff(FZ, -0.01, 0.0, CX, CA, 1.0, 0.0, FZ, 0.0, 10.0)
    assert fx == __import__("pytest").approx(CX * -0.01 / 0.99)


def test_speed_dependent_friction_lowers_the_limit():
    slow = dugoff(FZ, -0.5, math.tan(0.2), CX, CA, 1.0, 0.0, FZ, 0.02, 1.0)
    fast = dugoff(FZ, -0.5, math.tan(0.2), CX, CA, 1.0, 0.0, FZ, 0.02, 20.0)
    assert math.hypot(*fast) < math.hypot(*slow)


@settings(max_examples=200, deadline=None)
@given(sigma=st.floats(-1.0, 1.0), alpha=st.floats(-1.2, 1.2), load=st.floats(0.0, 3.0))
def test_kappa_zero_is_the_limit_of_small_kappa(sigma, alpha, load):
    """C(Fz) = C0 (Fz/Fz0)(1 - kappa (Fz/Fz0 - 1)) holds at kappa = 0 too (no switch to constant stiffness)."""
    at_zero = dugoff(load * FZ, sigma, math.tan(alpha), CX, CA, 1.0, 0.0, FZ, 0.0, 10.0)
    near_zero = dugoff(load * FZ, sigma, math.tan(alpha), CX, CA, 1.0, 1e-9, FZ, 0.0, 10.0)
    for a, b in zip(at_zero, near_zero):
        assert a == __import__("pytest").approx(b, rel=1e-6, abs=1e-6)
