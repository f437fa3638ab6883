"""Dugoff combined-slip tire in the robust form (spec 2.1): no singularity at lock, |F| <= mu Fz.

Load sensitivity scales both stiffnesses continuously in kappa (kappa = 0: proportional to load); Dugoff's
friction fall-off with slip speed (epsilon_r) is off unless a car sets it (suv_falloff: at 50 km/h the
tire peaks at 0.92 mu0 Fz near slip -0.23 and slides at 0.79 mu0 Fz). Reasons and numbers: sim/README.md.
The code is sim.kernel.dugoff: numba inlines it into the cached kernels, and a cache notices edits only to
its own file.
"""
from __future__ import annotations

from .kernel import dugoff

__all__ = ["dugoff"]
