"""Mamdani fuzzy controller: spec 7.4 check values, symmetry, lookup against the reference."""
import numpy as np
import pytest
from hypothesis import given, strategies as st

from rig.control.fuzzy import RULES, FuzzySurface, mamdani, memberships

unit = st.floats(-1.0, 1.0, allow_nan=False)


@pytest.fixture(scope="module")
def surface():
    return FuzzySurface(81)


def test_spec_check_values():
    assert float(mamdani(0.0, 0.0)) == pytest.approx(0.0, abs=1e-12)
    assert float(mamdani(0.5, 0.0)) == pytest.approx(0.5, abs=1e-9)
    assert float(mamdani(1.0, 1.0)) == pytest.approx(0.89, abs=0.005)


def test_rule_table_is_macvicar_whelan():
    assert RULES[0].tolist() == [0, 0, 0, 0, 1, 2, 3]
    assert RULES[3].tolist() == [0, 1, 2, 3, 4, 5, 6]
    assert RULES[6].tolist() == [3, 4, 5, 6, 6, 6, 6]


def test_memberships_partition_unity_and_saturate():
    x = np.linspace(-1.5, 1.5, 301)
    mu = memberships(x)
    assert np.allclose(mu.sum(axis=-1), 1.0)
    assert mu[0, 0] == 1.0 and mu[-1, -1] == 1.0


@given(unit, unit)
def test_surface_is_odd_and_symmetric_in_its_inputs(e, d):
    assert float(mamdani(-e, -d)) == pytest.approx(-float(mamdani(e, d)), abs=1e-9)
    assert float(mamdani(d, e)) == pytest.approx(float(mamdani(e, d)), abs=1e-9)


def test_output_rises_with_error():
    e = np.linspace(-1.0, 1.0, 101)
    u = mamdani(e, 0.2)
    # Centroid defuzzification dips by < 0.01 where the clipped PB set takes over (|e| near 0.8).
    assert np.all(np.diff(u) >= -0.01)
    assert u[0] < -0.6 < 0.0 < u[50] < 0.3 < 0.8 < u[-1]


def test_lookup_matches_reference(surface):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1.2, 1.2, size=(2000, 2))
    ref = mamdani(pts[:, 0], pts[:, 1])
    got = np.array([surface(a, b) for a, b in pts])
    assert np.max(np.abs(got - ref)) < 0.02
    assert np.sqrt(np.mean((got - ref) ** 2)) < 0.005


def test_lookup_hits_check_values_and_symmetry(surface):
    assert surface(0.0, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert surface(0.5, 0.0) == pytest.approx(0.5, abs=1e-9)
    assert surface(1.0, 1.0) == pytest.approx(0.89, abs=0.005)
    assert surface(-0.37, 0.61) == pytest.approx(-surface(0.37, -0.61), abs=1e-12)
