"""Dugoff combined-slip tire in the robust form (spec 2.1): no singularity at lock, |F| <= mu Fz.

Load sensitivity scales both stiffnesses continuously in kappa (kappa = 0: proportional to load); Dugoff's
friction fall-off with slip speed (epsilon_r) is off unless a car sets it (suv_falloff: at 50 km/h the
tire peaks at 0.92 mu0 Fz near slip -0.23 and slides at 0.79 mu0 Fz). Reasons and numbers: sim/README.md.
"""
from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def dugoff(fz_N, sigma, tan_alpha, cx_N, calpha_N_per_rad, mu0, kappa, fz0_N,
           eps_r_s_per_m, vwx_mps):
    """Wheel-frame (Fx, Fy) of one tire from slip ratio and tan(slip angle); Rajamani signs
    (sigma < 0 braking, alpha > 0 gives Fy > 0)."""
    if fz_N <= 0.0:
        return 0.0, 0.0
    # load sensitivity C(Fz) = C0 (Fz/Fz0)(1 - kappa (Fz/Fz0 - 1)) for every kappa: kappa = 0 is the limit of
    # small kappa (stiffness proportional to load), not a switch back to constant stiffness (issue 13)
    load = fz_N / fz0_N
    scale = load * (1.0 - kappa * (load - 1.0))
    if scale < 0.0:
        scale = 0.0
    cx_N = cx_N * scale
    calpha_N_per_rad = calpha_N_per_rad * scale
    tan_a = tan_alpha
    mu = mu0
    if eps_r_s_per_m != 0.0:
        mu = mu0 * (1.0 - eps_r_s_per_m * abs(vwx_mps) * math.sqrt(sigma * sigma + tan_a * tan_a))
        if mu < 0.0:
            mu = 0.0
    sx = cx_N * sigma
    sy = calpha_N_per_rad * tan_a
    d = math.sqrt(sx * sx + sy * sy)
    if d == 0.0:
        return 0.0, 0.0
    inv_d = 1.0 / d
    lam = 0.5 * mu * fz_N * (1.0 + sigma) * inv_d
    if lam >= 1.0:
        # linear region: 1 + sigma >= 2 d / (mu Fz) > 0 here
        k = 1.0 / (1.0 + sigma)
    else:
        k = mu * fz_N * (1.0 - 0.5 * lam) * inv_d
    return k * sx, k * sy
