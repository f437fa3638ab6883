"""validation.iso18571: the rating's properties, the banded warp against a plain DTW, the phase search."""
import math

import numpy as np
import pytest

from validation import iso18571 as iso

DT = 1e-3
T = np.arange(4000) * DT
SIGNAL = np.sin(2 * np.pi * 0.7 * T) * np.exp(-0.3 * T) + 0.25 * np.sin(2 * np.pi * 2.3 * T)


def test_a_signal_against_itself_scores_one():
    r = iso.rate(SIGNAL, SIGNAL.copy(), DT)
    assert (r.corridor, r.phase, r.magnitude, r.slope, r.overall) == (1.0, 1.0, 1.0, 1.0, 1.0)
    assert r.grade == "excellent" and r.shift_samples == 0


def test_a_time_shifted_copy_loses_on_phase_only():
    shift = 4  # small enough to stay inside the inner corridor
    late = np.concatenate([np.full(shift, SIGNAL[0]), SIGNAL[:-shift]])
    r = iso.rate(SIGNAL, late, DT)
    assert r.shift_samples == shift
    assert r.phase == pytest.approx(1 - shift / (0.2 * SIGNAL.size))
    assert r.corridor == 1.0
    assert r.magnitude == pytest.approx(1.0, abs=1e-12) and r.slope == pytest.approx(1.0, abs=1e-12)
    early = iso.rate(SIGNAL, np.concatenate([SIGNAL[shift:], np.full(shift, SIGNAL[-1])]), DT)
    assert early.shift_samples == -shift and early.phase == pytest.approx(r.phase)


def test_a_larger_shift_also_leaves_the_corridor():
    late = np.concatenate([np.full(80, SIGNAL[0]), SIGNAL[:-80]])
    r = iso.rate(SIGNAL, late, DT)
    assert r.corridor < 1.0 and r.magnitude == pytest.approx(1.0, abs=1e-12)  # the corridor is not shift-corrected


def test_a_scaled_signal_loses_on_magnitude_and_not_on_phase_or_corridor():
    r = iso.rate(SIGNAL, 1.04 * SIGNAL, DT)
    assert r.phase == 1.0 and r.corridor == 1.0
    assert r.magnitude < 1.0
    assert r.e_slope == pytest.approx(0.04)  # derivatives scale too: the standard's slope score sees it, 4x milder
    assert r.slope == pytest.approx(1 - 0.04 / 2.0)
    assert 1 - r.magnitude == pytest.approx(r.e_magnitude / 0.5)


def _plain_dtw(x, y, w):
    """Textbook DTW with a Sakoe-Chiba band, full matrix: the reference for the compiled warp."""
    n = x.size
    d = np.full((n + 1, n + 1), np.inf)
    d[0, 0] = 0
    for i in range(1, n + 1):
        for j in range(max(1, i - w), min(n, i + w) + 1):
            d[i, j] = (x[i - 1] - y[j - 1]) ** 2 + min(d[i - 1, j - 1], d[i - 1, j], d[i, j - 1])
    return d[n, n]


@pytest.mark.parametrize("w", [1, 5, 59])
def test_banded_warp_matches_a_plain_dtw(w):
    rng = np.random.default_rng(w)
    x, y = np.cumsum(rng.normal(size=60)), np.cumsum(rng.normal(size=60))
    tw, cw = iso.warp(y, x, w)
    assert np.sum((cw - tw) ** 2) == pytest.approx(_plain_dtw(x, y, w))


def test_phase_search_equals_brute_force_pearson():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.normal(size=300))
    c = np.roll(t, 7) + rng.normal(scale=0.5, size=300)
    shift, rho = iso.best_shift(t, c, 60)
    brute = {s: np.corrcoef(*iso.shifted_pair(t, c, s))[0, 1] for s in range(-60, 61)}
    best = max(brute, key=brute.get)
    assert shift == best and rho == pytest.approx(brute[best])


def test_grades_and_parameter_checks():
    assert [iso.grade(r) for r in (0.95, 0.94, 0.81, 0.6, 0.58)] == ["excellent", "good", "good", "fair", "poor"]
    with pytest.raises(ValueError, match="weights"):
        iso.IsoParams(weight_corridor=0.5)
    with pytest.raises(ValueError, match="at least 20 samples"):
        iso.rate(SIGNAL[:5], SIGNAL[:5], DT)


def test_band_is_bounded():
    p = iso.IsoParams(max_band_samples=300)
    assert iso.band_half_width(10_000) == 1000
    assert iso.band_half_width(100_000, p) == 300
    assert math.isclose(iso.band_half_width(10_000, p), 300)


@pytest.mark.parametrize("n,w,seed", [(60, 1, 0), (60, 5, 1), (60, 59, 2), (400, 40, 3), (1000, 100, 4), (777, 3, 5)])
def test_path_sums_equal_the_step_table_warp(n, w, seed):
    """The forward, pruned path sums equal those along the backtracked path (random walks: paths wander)."""
    rng = np.random.default_rng(seed)
    t, c = np.cumsum(rng.normal(size=n)), np.cumsum(rng.normal(size=n))
    assert iso.magnitude_error(t, c, w) == pytest.approx(iso.magnitude_error_by_path(t, c, w), rel=1e-12)
    similar = t + 0.05 * rng.normal(size=n)  # the rating's usual case: most cells pruned
    assert iso.magnitude_error(t, similar, w) == pytest.approx(iso.magnitude_error_by_path(t, similar, w), rel=1e-12)


def test_pruning_without_the_bound_check_would_differ():
    """A broken variant, pruning at a bound below the optimum, changes the answer: the test above can fail."""
    rng = np.random.default_rng(9)
    t, c = np.cumsum(rng.normal(size=300)), np.cumsum(rng.normal(size=300))
    full = iso.magnitude_error_by_path(t, c, 30)
    diagonal = float(np.sum(np.abs(c - t)) / np.sum(np.abs(t)))  # what a bound-only answer would give
    assert diagonal != pytest.approx(full, rel=1e-6)
