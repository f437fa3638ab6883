"""A run's entry speed from what a command line or a campaign plan gives: km/h on the car or full-scale
equivalent (Froude), checked against the range the maneuvers are for and the car's own limit.

The one rule `rig sim`, `rig sil`, `rig run` and `rig campaign` read a speed by (rig.cli.sim_cmd wraps it for
the command line, rig.hil.runspec builds a run with it)."""
from __future__ import annotations

import math

import sim
from rollover.settings import ConfigError

FULL_SCALE_SPEED_KPH = (0.1, 250.0)


def resolve_speed(car: sim.VehicleParams, speed_kph: float, basis: str,
                  limit_mps: float | None = None, limit_why: str = "") -> tuple[float, str]:
    """The car's entry speed in m/s and a sentence saying how it was read.

    The speed, as a full-scale equivalent, must be within FULL_SCALE_SPEED_KPH, and on the car within
    limit_mps when given (rig run: the fastest its wheel-speed frames can report)."""
    scaled = car.scale.length_ratio != 1.0
    lo_kph, hi_kph = FULL_SCALE_SPEED_KPH
    full_kph = speed_kph
    if basis == "car" or (basis == "auto" and not scaled):
        full_kph = sim.full_scale_speed_mps(car, speed_kph / 3.6) * 3.6 if scaled else speed_kph
    if not (math.isfinite(full_kph) and lo_kph <= full_kph <= hi_kph):
        raise ConfigError(f"--speed-kph {speed_kph:g}: expected a full-scale-equivalent entry speed in "
                          f"[{lo_kph:g}, {hi_kph:g}] km/h (NHTSA's rollover maneuvers enter at 35-80 km/h), got "
                          f"{full_kph:.4g} km/h full-scale equivalent")
    if basis == "auto":
        basis = "full-scale" if scaled else "car"
    if basis == "full-scale":
        speed = sim.car_speed_mps(car, speed_kph / 3.6)
        note = (f"{speed_kph:g} km/h full-scale equivalent = {speed * 3.6:.2f} km/h on {car.name} "
                f"(Froude, lambda_L = {car.scale.length_ratio:g})") if scaled else f"{speed_kph:g} km/h"
    else:
        speed = speed_kph / 3.6
        note = f"{speed_kph:g} km/h on {car.name}"
        if scaled:
            note += f" (= {sim.full_scale_speed_mps(car, speed) * 3.6:.1f} km/h full-scale equivalent)"
    if limit_mps is not None and not speed <= limit_mps:
        raise ConfigError(f"--speed-kph {speed_kph:g}: expected an entry speed of {car.name} up to its limit of "
                          f"{limit_mps * 3.6:.3g} km/h ({limit_why}), got {speed * 3.6:.4g} km/h on the car")
    return speed, note
