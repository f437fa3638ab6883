"""The aligned measured and simulated series of each run as they were scored, as CSV and Parquet.

Per run and scoring grid (the IMU's channels at 1 kHz, the wheel speeds at 200 Hz with the default
settings) one table, series/run<N>_<rate>Hz.csv and .parquet beside it: `time_s` (seconds since the run's
t = 0), then per channel `measured_<channel>` and `simulated_<channel>`, the channel's name ending in its
SI unit (roll_rad, roll_rate_radps, ay_mps2, wheel_speed_fl_radps; ltr_est is dimensionless). The values
are the ones the scores were computed on: the measurement resampled onto the grid, the simulation moved by
the alignment offset, both low-passed alike when [scoring] lowpass_hz applies.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from .analysis import RunAnalysis


@dataclass(frozen=True)
class SeriesFile:
    """One run's table of one grid, in its two files."""

    run: int  # 1-based, as the report's sections
    rate_hz: float
    channels: tuple[str, ...]
    rows: int
    csv: Path
    parquet: Path


def series_tables(a: RunAnalysis) -> list[tuple[float, pa.Table]]:
    """(rate, table) per distinct grid of the run's scored channels, in the channels' order."""
    groups: list[tuple[np.ndarray, list[str]]] = []
    for name, (grid, _, _) in a.series.items():
        for g, names in groups:
            if g.shape == grid.shape and np.array_equal(g, grid):
                names.append(name)
                break
        else:
            groups.append((grid, [name]))
    out = []
    for grid, names in groups:
        cols = {"time_s": pa.array(grid, pa.float64())}
        for name in names:
            _, m, s = a.series[name]
            cols[f"measured_{name}"] = pa.array(m, pa.float64())
            cols[f"simulated_{name}"] = pa.array(s, pa.float64())
        rate = 1.0 / float(np.mean(np.diff(grid))) if grid.size > 1 else 0.0
        out.append((rate, pa.table(cols)))
    return out


def write_series(analyses: Sequence[RunAnalysis], series_dir: Path) -> list[SeriesFile]:
    """Every run's tables into series_dir (which exists)."""
    files = []
    for i, a in enumerate(analyses):
        for rate, table in series_tables(a):
            stem = f"run{i + 1}_{rate:.0f}Hz"
            csv, parquet = series_dir / f"{stem}.csv", series_dir / f"{stem}.parquet"
            pacsv.write_csv(table, csv)
            pq.write_table(table, parquet)
            channels = tuple(c[len("measured_"):] for c in table.column_names if c.startswith("measured_"))
            files.append(SeriesFile(i + 1, rate, channels, table.num_rows, csv, parquet))
    return files
