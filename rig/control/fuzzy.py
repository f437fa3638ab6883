"""Mamdani fuzzy controller of spec 7.4: a numpy reference and a precomputed surface for the 1 kHz loop.

Two inputs (normalised roll error e and roll rate ė), one output u, all on [-1, 1]; 7 triangular sets
NB..PB centred at -1, -2/3, ..., 1 with 50 % overlap (inputs saturate at the ends); the MacVicar-Whelan
table (output index = clip(i_e + i_ė - 3, 0, 6)); min for AND and implication, max aggregation, centroid
on a 401-point grid. The reference costs tens of microseconds per point, so the loop and the batched SIL read a
surface precomputed from it with bilinear interpolation (one compiled lookup for both).
"""
from __future__ import annotations

import functools

import numpy as np
import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
from numba import njit

N_SETS = 7
SET_NAMES = ("NB", "NM", "NS", "ZE", "PS", "PM", "PB")
CENTERS = np.linspace(-1.0, 1.0, N_SETS)
HALF_WIDTH = 2.0 / (N_SETS - 1)
RULES = np.clip(np.add.outer(np.arange(N_SETS), np.arange(N_SETS)) - (N_SETS // 2), 0, N_SETS - 1)
OUTPUT_GRID_POINTS = 401


def memberships(x: np.ndarray | float) -> np.ndarray:
    """Degrees of membership of x in the 7 sets, shape x.shape + (7,); inputs outside [-1, 1] saturate."""
    x = np.clip(np.asarray(x, dtype=float), -1.0, 1.0)
    return np.maximum(0.0, 1.0 - np.abs(x[..., None] - CENTERS) / HALF_WIDTH)


def mamdani(e: np.ndarray | float, edot: np.ndarray | float, grid_points: int = OUTPUT_GRID_POINTS) -> np.ndarray:
    """Reference Mamdani output for normalised inputs (broadcast arrays); exactly the steps of spec 7.4."""
    e, edot = np.broadcast_arrays(np.asarray(e, dtype=float), np.asarray(edot, dtype=float))
    strength = np.minimum(memberships(e)[..., :, None], memberships(edot)[..., None, :])
    fired = np.stack([strength[..., RULES == k].max(axis=-1) for k in range(N_SETS)], axis=-1)
    y = np.linspace(-1.0, 1.0, grid_points)
    out_sets = memberships(y)  # (grid, 7): the output uses the same triangles, cut at the grid ends
    aggregate = np.zeros(e.shape + (grid_points,))
    for k in range(N_SETS):
        np.maximum(aggregate, np.minimum(fired[..., k, None], out_sets[:, k]), out=aggregate)
    area = aggregate.sum(axis=-1)
    return np.where(area > 0.0, (aggregate * y).sum(axis=-1) / np.where(area > 0.0, area, 1.0), 0.0)


@njit(cache=True)
def surface_lookup(table, e, edot):
    """Bilinear read of a tabulated surface over [-1, 1]² at (e, ė), inputs saturating at ±1."""
    points = table.shape[0]
    scale = (points - 1) / 2.0
    fx = (min(max(e, -1.0), 1.0) + 1.0) * scale
    fy = (min(max(edot, -1.0), 1.0) + 1.0) * scale
    i = min(int(fx), points - 2)
    j = min(int(fy), points - 2)
    tx, ty = fx - i, fy - j
    low = table[i, j] + (table[i, j + 1] - table[i, j]) * ty
    high = table[i + 1, j] + (table[i + 1, j + 1] - table[i + 1, j]) * ty
    return low + (high - low) * tx


@functools.lru_cache(maxsize=8)
def surface_table(points: int) -> np.ndarray:
    """The reference controller tabulated on a points×points grid over [-1, 1]² (read-only, shared)."""
    if points < 2:
        raise ValueError(f"fuzzy surface needs >= 2 points per axis, got {points}")
    axis = np.linspace(-1.0, 1.0, points)
    table = np.ascontiguousarray(mamdani(axis[:, None], axis[None, :]))
    table.setflags(write=False)
    return table


class FuzzySurface:
    """The reference controller tabulated on an n×n grid over [-1, 1]², read with bilinear interpolation."""

    def __init__(self, points: int = 81) -> None:
        self.points = points
        self.table = surface_table(points)

    def __call__(self, e: float, edot: float) -> float:
        """Interpolated controller output at (e, ė), inputs saturating at ±1."""
        return surface_lookup(self.table, float(e), float(edot))


def check_values() -> dict[str, float]:
    """The spec's check points computed by the reference, for reports and tests."""
    return {f"flc({e:g}, {d:g})": float(mamdani(e, d)) for e, d in ((0.0, 0.0), (0.5, 0.0), (1.0, 1.0))}

