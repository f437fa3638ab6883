"""`rig demo`: the embedded default job (until the HIL loop lands: a fishhook on the 1/10 car)."""
from __future__ import annotations

from pathlib import Path

from rig.cli import sim_cmd


def register(sub) -> None:
    p = sub.add_parser("demo", help="the embedded default run (the README's main command)")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="where to write the results")
    p.set_defaults(func=run)


def run(args) -> int:
    ns = type("Args", (), dict(car="scale10", speed_kph=50.0, speed_basis="full-scale", maneuver="fishhook",
                               direction="left", dt_ms=None, out=args.out))
    return sim_cmd.run(ns)
