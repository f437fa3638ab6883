"""ISO/TS 18571 objective rating of a simulated signal C against a measured reference T.

Implemented from the standard's definitions, on two signals sampled on one uniform grid:

* corridor Z: per sample 1 inside the inner corridor |C - T| < a0 max|T|, 0 outside the outer
  corridor b0 max|T|, ((b0 max|T| - |C - T|) / ((b0 - a0) max|T|))^kz between; Z is the mean;
* phase E_P: the shift n (samples, |n| < eps_p N) that maximises the Pearson correlation of the
  overlapping parts of C and T; E_P = 1 for |n| <= eps_p_inner N, 0 for |n| >= eps_p N, linear
  (power kp) between. The shifted, truncated pair is what magnitude and slope compare;
* magnitude E_M: dynamic time warping of the shifted pair (squared-difference cost, symmetric
  steps of weight 1, a Sakoe-Chiba band of band_fraction of N), then
  e_M = sum|C_w - T_w| / sum|T_w|, E_M = ((eps_m - e_M) / eps_m)^km clipped to 0..1;
* slope E_S: central-difference derivatives of the shifted pair, smoothed by a 9-point moving
  average (1, 3, 5, 7 points at the ends), e_S = sum|C' - T'| / sum|T'|, E_S = (eps_s - e_S) / eps_s;
* R = 0.4 Z + 0.2 E_P + 0.2 E_M + 0.2 E_S; excellent above 0.94, good above 0.80, fair above
  0.58, else poor.

The warp is banded and compiled (numba). The rating needs only two sums along the warp path, so
they are carried forward with the path's cost (no step table, memory O(N): 5 MB at 100,000
samples), and cells costlier than a path already known (the optimum of a band of N / 2000
samples, found first) are pruned exactly; `warp` keeps the step
table (O(N w) bytes) for callers that want the path itself, and a test ties the two together.
bench/bench_decode.py measures the rating of a 100,000-sample channel with the 10 % band.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
import numba
import numpy as np
from scipy import signal as sps

GRADES = (("excellent", 0.94), ("good", 0.80), ("fair", 0.58), ("poor", -math.inf))
GRADE_ORDER = tuple(g for g, _ in GRADES)


@dataclass(frozen=True)
class IsoParams:
    """Parameters of the rating; defaults are the standard's."""

    a0: float = 0.05  # inner corridor half-width, fraction of max|T|
    b0: float = 0.5  # outer corridor
    kz: float = 2.0
    eps_p: float = 0.2  # largest time shift, fraction of the interval
    eps_p_inner: float = 0.0
    kp: float = 1.0
    eps_m: float = 0.5
    km: float = 1.0
    eps_s: float = 2.0
    ks: float = 1.0
    weight_corridor: float = 0.4
    weight_phase: float = 0.2
    weight_magnitude: float = 0.2
    weight_slope: float = 0.2
    band_fraction: float = 0.1  # Sakoe-Chiba half-width, fraction of the shifted length
    max_band_samples: int = 0  # optional cap on the half-width (0: none; memory is O(N) whatever the band)

    def __post_init__(self):
        for name in ("a0", "b0", "kz", "eps_p", "kp", "eps_m", "km", "eps_s", "ks", "band_fraction"):
            if not getattr(self, name) > 0:
                raise ValueError(f"iso18571.{name} must be positive, got {getattr(self, name)}")
        if not self.a0 < self.b0:
            raise ValueError(f"iso18571.a0 ({self.a0}) must be below b0 ({self.b0})")
        if not 0 <= self.eps_p_inner < self.eps_p < 1:
            raise ValueError("iso18571 needs 0 <= eps_p_inner < eps_p < 1")
        weights = (self.weight_corridor, self.weight_phase, self.weight_magnitude, self.weight_slope)
        if any(w < 0 for w in weights) or not math.isclose(sum(weights), 1.0, abs_tol=1e-9):
            raise ValueError(f"iso18571 weights must be >= 0 and sum to 1, got {weights}")
        if self.max_band_samples < 0:
            raise ValueError("iso18571.max_band_samples must be >= 0 (0: no cap)")


@dataclass(frozen=True)
class Rating:
    """The four sub-scores, the overall rating and what they were computed on."""

    corridor: float
    phase: float
    magnitude: float
    slope: float
    overall: float
    grade: str
    shift_samples: int  # > 0: C lags T
    shift_s: float
    rho: float  # Pearson correlation at that shift
    e_magnitude: float
    e_slope: float
    n_samples: int
    dt_s: float
    band_samples: int  # Sakoe-Chiba half-width used

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def grade(r: float) -> str:
    """The standard's grade of an overall rating."""
    for name, floor in GRADES:
        if r > floor:
            return name
    return "poor"


def corridor_score(t: np.ndarray, c: np.ndarray, p: IsoParams = IsoParams()) -> float:
    """Z: the mean per-sample corridor score."""
    norm = float(np.max(np.abs(t)))
    diff = np.abs(c - t)
    if norm == 0.0:
        return 1.0 if not np.any(diff) else 0.0
    inner, outer = p.a0 * norm, p.b0 * norm
    score = np.clip((outer - diff) / (outer - inner), 0.0, 1.0) ** p.kz
    score[diff < inner] = 1.0
    return float(np.mean(score))


def best_shift(t: np.ndarray, c: np.ndarray, max_shift: int) -> tuple[int, float]:
    """The shift n (|n| <= max_shift, > 0: C lags T) maximising the Pearson r of the overlap, and that r.

    All overlaps at once: sums of products by FFT correlation, partial sums by cumulative sums.
    """
    n = t.size
    t = t - t.mean()
    c = c - c.mean()
    lags = sps.correlation_lags(n, n, mode="full")
    sel = np.abs(lags) <= max_shift
    lags = lags[sel]
    sxy = sps.correlate(c, t, mode="full", method="fft")[sel]  # sum_i c[i + lag] t[i]
    m = n - np.abs(lags)

    def windows(x):
        s1 = np.concatenate([[0.0], np.cumsum(x)])
        s2 = np.concatenate([[0.0], np.cumsum(x * x)])
        lo = np.where(lags >= 0, lags, 0)
        hi = np.where(lags >= 0, n, n + lags)
        return s1[hi] - s1[lo], s2[hi] - s2[lo]

    cx, cxx = windows(c)  # c[lag:] for lag >= 0, c[:n + lag] for lag < 0
    lo_t = np.where(lags >= 0, 0, -lags)
    hi_t = np.where(lags >= 0, n - lags, n)
    s1 = np.concatenate([[0.0], np.cumsum(t)])
    s2 = np.concatenate([[0.0], np.cumsum(t * t)])
    tx, txx = s1[hi_t] - s1[lo_t], s2[hi_t] - s2[lo_t]
    cov = sxy - cx * tx / m
    var = (cxx - cx * cx / m) * (txx - tx * tx / m)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(var > 0, cov / np.sqrt(np.maximum(var, 1e-300)), 0.0)
    best = np.max(rho)
    ties = np.flatnonzero(rho >= best - 1e-12)
    k = ties[np.argmin(np.abs(lags[ties]))]
    return int(lags[k]), float(rho[k])


def shifted_pair(t: np.ndarray, c: np.ndarray, shift: int) -> tuple[np.ndarray, np.ndarray]:
    """The overlapping parts of T and C after moving C back by `shift` samples."""
    if shift >= 0:
        return t[: t.size - shift], c[shift:]
    return t[-shift:], c[: c.size + shift]


def _score(error: float, inner: float, outer: float, k: float) -> float:
    if error <= inner:
        return 1.0
    if error >= outer:
        return 0.0
    return ((outer - error) / (outer - inner)) ** k


def phase_score(shift: int, n: int, p: IsoParams = IsoParams()) -> float:
    """E_P from the time shift in samples over an interval of n samples."""
    return _score(abs(shift), p.eps_p_inner * n, p.eps_p * n, p.kp)


@numba.njit(cache=True)
def _banded_dtw(x, y, w):
    """Warp x against y (same length n) within |i - j| <= w; returns the path as index arrays."""
    n = x.size
    width = 2 * w + 1
    steps = np.zeros((n, width), np.int8)  # 0 diagonal, 1 from (i-1, j), 2 from (i, j-1)
    inf = np.inf
    prev = np.full(width, inf)
    cur = np.full(width, inf)
    for i in range(n):
        for b in range(width):
            cur[b] = inf
        j_lo = max(0, i - w)
        j_hi = min(n - 1, i + w)
        for j in range(j_lo, j_hi + 1):
            b = j - i + w
            d = x[i] - y[j]
            cost = d * d
            if i == 0 and j == 0:
                cur[b] = cost
                continue
            best = inf
            step = 0
            if i > 0 and j > 0:  # (i-1, j-1) is band index b of the previous row
                best = prev[b]
            if i > 0 and b + 1 < width and prev[b + 1] < best:  # (i-1, j)
                best = prev[b + 1]
                step = 1
            if j > j_lo and cur[b - 1] < best:  # (i, j-1)
                best = cur[b - 1]
                step = 2
            cur[b] = best + cost
            steps[i, b] = step
        for b in range(width):
            prev[b] = cur[b]
    # backtrack from (n-1, n-1)
    pi = np.empty(2 * n, np.int64)
    pj = np.empty(2 * n, np.int64)
    i = n - 1
    j = n - 1
    k = 0
    while True:
        pi[k] = i
        pj[k] = j
        k += 1
        if i == 0 and j == 0:
            break
        s = steps[i, j - i + w]
        if s == 0:
            i -= 1
            j -= 1
        elif s == 1:
            i -= 1
        else:
            j -= 1
    return pi[:k][::-1], pj[:k][::-1]


@numba.njit(cache=True)
def _dtw_path_sums(x, y, w, ub_in):
    """(sum |x_i - y_j|, sum |y_j|) along the banded DTW path of _banded_dtw(x, y, w), without storing it.

    The same recursion and tie rules, run forward with the two path sums carried along the best
    predecessor (so no step table: memory O(N)), and pruned exactly (PrunedDTW, Silva & Batista 2016):
    a cell whose cost exceeds an upper bound of the optimum (the cheaper of the diagonal path and
    `ub_in`, the cost of any path inside the band) cannot be on the optimal path, so it is dropped, and
    each row is computed only over the columns its predecessors left alive. Time O(N x the alive width),
    at most O(N w). Returns the two sums and the path's cost."""
    n = x.size
    inf = np.inf
    ub = 0.0
    for i in range(n):
        d = x[i] - y[i]
        ub += d * d
    if ub_in < ub:
        ub = ub_in
    ub = ub * (1.0 + 1e-9) + 1e-300
    dp = np.empty(n)
    ap = np.empty(n)
    bp = np.empty(n)
    dc = np.empty(n)
    ac = np.empty(n)
    bc = np.empty(n)
    plo, phi = 0, -1
    for i in range(n):
        j_lo = max(0, i - w)
        j_hi = min(n - 1, i + w)
        start = j_lo if i == 0 else max(j_lo, plo)
        lo, hi = -1, -1
        for j in range(start, j_hi + 1):
            if i > 0 and j > phi + 1 and not dc[j - 1] < inf:
                break  # beyond the previous row's alive cells only the left neighbour leads here, and it is dead
            d = x[i] - y[j]
            cost = d * d
            if i == 0 and j == 0:
                best, ba, bb = 0.0, 0.0, 0.0
            else:
                best, ba, bb = inf, 0.0, 0.0
                if i > 0 and j > 0 and plo <= j - 1 <= phi:
                    best, ba, bb = dp[j - 1], ap[j - 1], bp[j - 1]
                if i > 0 and plo <= j <= phi and dp[j] < best:
                    best, ba, bb = dp[j], ap[j], bp[j]
                if j > start and dc[j - 1] < best:
                    best, ba, bb = dc[j - 1], ac[j - 1], bc[j - 1]
            v = best + cost
            if v > ub:
                dc[j] = inf
                continue
            dc[j] = v
            ac[j] = ba + abs(d)
            bc[j] = bb + abs(y[j])
            if lo < 0:
                lo = j
            hi = j
        dp, dc = dc, dp
        ap, ac = ac, ap
        bp, bc = bc, bp
        plo, phi = lo, hi
    return ap[n - 1], bp[n - 1], dp[n - 1]


def band_half_width(n: int, p: IsoParams = IsoParams()) -> int:
    """Sakoe-Chiba half-width for a warp of n samples: band_fraction of n (at most max_band_samples if set)."""
    cap = p.max_band_samples if p.max_band_samples > 0 else n
    return int(max(1, min(math.ceil(p.band_fraction * n), cap, n - 1)))


def warp(t: np.ndarray, c: np.ndarray, band: int) -> tuple[np.ndarray, np.ndarray]:
    """(T_w, C_w): both signals along their banded DTW path."""
    t = np.ascontiguousarray(t, dtype=np.float64)
    c = np.ascontiguousarray(c, dtype=np.float64)
    if t.size != c.size:
        raise ValueError(f"warp needs equal lengths, got {t.size} and {c.size}")
    if t.size == 1:
        return t, c
    pi, pj = _banded_dtw(c, t, int(band))
    return t[pj], c[pi]


def magnitude_error(t_shift: np.ndarray, c_shift: np.ndarray, band: int) -> float:
    """e_M of the shifted pair after the banded warp (path sums by _dtw_path_sums: O(N) memory)."""
    t = np.ascontiguousarray(t_shift, dtype=np.float64)
    c = np.ascontiguousarray(c_shift, dtype=np.float64)
    if t.size != c.size:
        raise ValueError(f"warp needs equal lengths, got {t.size} and {c.size}")
    if t.size == 1:
        num, denom = abs(float(c[0] - t[0])), abs(float(t[0]))
    else:
        band = int(band)
        bound = np.inf
        narrow = min(band, max(4, t.size // 2000))
        if narrow < band:  # the narrow band's optimal path lies in the wide band: its cost bounds the optimum
            bound = _dtw_path_sums(c, t, narrow, np.inf)[2]
        num, denom, _ = _dtw_path_sums(c, t, band, bound)
    return num / denom if denom > 0 else (0.0 if num == 0 else math.inf)


def magnitude_error_by_path(t_shift: np.ndarray, c_shift: np.ndarray, band: int) -> float:
    """e_M from the explicit warp path (the step-table reference magnitude_error is tested against)."""
    tw, cw = warp(t_shift, c_shift, band)
    denom = float(np.sum(np.abs(tw)))
    num = float(np.sum(np.abs(cw - tw)))
    return num / denom if denom > 0 else (0.0 if num == 0 else math.inf)


def smoothed_derivative(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Central-difference derivative with the standard's 9-point moving average (shorter at the ends)."""
    d = np.gradient(x, dt_s)
    out = np.convolve(d, np.ones(9) / 9.0, mode="same")
    for k, width in enumerate((1, 3, 5, 7)):
        if d.size > 2 * k:
            out[k] = d[:width].mean()
            out[-1 - k] = d[-width:].mean()
    return out


def slope_error(t_shift: np.ndarray, c_shift: np.ndarray, dt_s: float) -> float:
    """e_S of the shifted pair."""
    dt_ = smoothed_derivative(t_shift, dt_s)
    dc = smoothed_derivative(c_shift, dt_s)
    denom = float(np.sum(np.abs(dt_)))
    num = float(np.sum(np.abs(dc - dt_)))
    return num / denom if denom > 0 else (0.0 if num == 0 else math.inf)


def rate(reference: np.ndarray, comparison: np.ndarray, dt_s: float, p: IsoParams = IsoParams()) -> Rating:
    """The ISO/TS 18571 rating of `comparison` (simulation) against `reference` (measurement)."""
    t = np.asarray(reference, dtype=np.float64)
    c = np.asarray(comparison, dtype=np.float64)
    if t.shape != c.shape or t.ndim != 1:
        raise ValueError(f"rating needs two 1-D signals on one grid, got shapes {t.shape} and {c.shape}")
    if t.size < 20:
        raise ValueError(f"rating needs at least 20 samples, got {t.size}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))):
        raise ValueError("rating needs finite signals")
    n = t.size
    z = corridor_score(t, c, p)
    max_shift = int(math.floor(p.eps_p * n))
    shift, rho = best_shift(t, c, max_shift)
    e_p = phase_score(shift, n, p)
    ts, cs = shifted_pair(t, c, shift)
    band = band_half_width(ts.size, p)
    e_mag = magnitude_error(ts, cs, band)
    e_m = _score(e_mag, 0.0, p.eps_m, p.km)
    e_sl = slope_error(ts, cs, dt_s)
    e_s = _score(e_sl, 0.0, p.eps_s, p.ks)
    overall = p.weight_corridor * z + p.weight_phase * e_p + p.weight_magnitude * e_m + p.weight_slope * e_s
    return Rating(z, e_p, e_m, e_s, overall, grade(overall), shift, shift * dt_s, rho, e_mag, e_sl, n, dt_s, band)
