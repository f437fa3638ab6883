"""run.json's account of the software that recorded a run.

run.json itself (its fields, schema and reader) is runformat.run's; this module gathers what the rig alone
knows about the software at the start of a run.
"""
from __future__ import annotations

import importlib.metadata
import platform


def software_versions() -> dict[str, str]:
    """Versions of the rig and the libraries a run depends on."""
    out = {"python": platform.python_version()}
    for key, dist in (("rig", "rollover-hil-rig"), ("numpy", "numpy"), ("python-can", "python-can"),
                      ("cantools", "cantools"), ("rerun-sdk", "rerun-sdk"), ("pyarrow", "pyarrow"),
                      ("numba", "numba")):
        try:
            out[key] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[key] = "not installed"
    return out
