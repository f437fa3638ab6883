"""`rig sil`: a rollover controller closed around the simulation (software-in-the-loop).

One run (`--car --maneuver --speed-kph --controller`), the seed study's table (`--compare`) or the
rollover-speed sweep (`--sweep`).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

import sim
from rig.cli import CliError
from rig.cli.options import bounded_type, number, output_dir
from sim.config import Bounded
from rig.cli.sim_cmd import FULL_SCALE_SPEED_KPH, add_car_arguments, load_car, print_table, resolve_speed
from rig.control.config import ConfigError, load_config
from rig.control.laws import LAW_NAMES
from rig.sil import KPH, SERIES, run_sil


RATE_BOUND = Bounded(10.0, 10_000.0, "Hz", "the controller rate: below 10 Hz it misses the 1/10 car's 0.12 s roll "
                     "period, above 10 kHz it outruns every IMU")
RATE_HZ = bounded_type(RATE_BOUND)
SEED = number(0, 2**63 - 1, "", "numpy's generators take non-negative seeds", integer=True)
SWEEP_KPH = number(*FULL_SCALE_SPEED_KPH, "km/h", "full-scale equivalent")
STEP_KPH = number(0.1, 50.0, "km/h", "the sweep's grid")
RESOLUTION_KPH = number(0.01, 10.0, "km/h", "the bisection's last interval")
PROCESSES = number(1, 256, "", "worker processes", integer=True)
MAX_SWEEP_POINTS = 500  # grid points per controller and maneuver: each is a full closed-loop simulation


def register(sub) -> None:
    p = sub.add_parser("sil", help="close a rollover controller around the simulation",
                       description="Software-in-the-loop: controller at its own rate, modelled sensors, "
                                   "brake actuator model. One run, --compare or --sweep.")
    add_car_arguments(p)
    p.add_argument("--maneuver", choices=sorted(sim.maneuvers.MANEUVERS), default="fishhook")
    p.add_argument("--controller", choices=LAW_NAMES, default="pid-ltr")
    p.add_argument("--config", type=Path, default=None,
                   help="controller TOML (default: the shipped SUV settings, scaled to the car)")
    p.add_argument("--rate-hz", type=RATE_HZ, default=None,
                   help="controller rate, 10 to 10000 Hz (default: from the config)")
    p.add_argument("--seed", type=SEED, default=0, help="sensor-noise seed, 0 to 2**63 - 1")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--compare", action="store_true",
                      help="fishhook and J-turn at 40 and 50 km/h, SUV and 1/10 car, every controller vs none")
    mode.add_argument("--sweep", action="store_true",
                      help="entry-speed sweep per controller and maneuver: lowest speed with two-wheel lift")
    p.add_argument("--from-kph", type=SWEEP_KPH, default=30.0, help="sweep start (full-scale equivalent)")
    p.add_argument("--to-kph", type=SWEEP_KPH, default=80.0, help="sweep end (full-scale equivalent)")
    p.add_argument("--step-kph", type=STEP_KPH, default=2.5, help="sweep grid step, 0.1 to 50 km/h")
    p.add_argument("--resolution-kph", type=RESOLUTION_KPH, default=0.5,
                   help="sweep bisection resolution, 0.01 to 10 km/h")
    p.add_argument("--processes", type=PROCESSES, default=2, help="worker processes for --compare/--sweep, 1 to 256")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: runs/sil-compare, runs/sil-sweep; one run: nothing written)")
    p.set_defaults(func=run)


def _config(path: Path | None):
    try:
        return load_config(path)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def _check_rate(args, config, car, rate_hz: float | None = None) -> None:
    """The controller's rate on this car (--rate-hz, else the config's, scaled to the car) within RATE_HZ's bound:
    a config file's rate_hz = 1e9 would hang the run as surely as the option did."""
    scaled = config.for_car(car)  # a ConfigError (a car with no scale to the reference) is bad input
    if rate_hz is None and not RATE_BOUND.contains(scaled.rate_hz):
        raise CliError(f"{args.config or 'the shipped controller settings'}: rate_hz {config.rate_hz:g} is "
                       f"{scaled.rate_hz:g} Hz on {car.name}; expected {RATE_BOUND.describe()}")


def run(args) -> int:
    config = _config(args.config)
    if args.compare:
        return _compare(args, config)
    if args.sweep:
        return _sweep(args, config)
    return _single(args, config)


def _single(args, config) -> int:
    car = load_car(args.car)
    speed, note = resolve_speed(car, args.speed_kph, args.speed_basis)
    if args.out:
        output_dir(args.out, "--out")
    _check_rate(args, config, car, args.rate_hz)
    maneuver = sim.build_maneuver(args.maneuver, car, speed, handwheel_03g_rad=sim.delta_03g(car))
    run_ = run_sil(car, maneuver, args.controller, config=config, seed=args.seed, rate_hz=args.rate_hz)
    base = run_sil(car, maneuver, "none", config=config, seed=args.seed, rate_hz=args.rate_hz) \
        if args.controller != "none" else None
    m = run_.metrics(base)
    print(f"SIL {args.controller} on {car.name}, {args.maneuver}, entry speed {note}, "
          f"controller at {run_.rate_hz:.4g} Hz")
    rows = [("peak roll angle", f"{math.degrees(m['peak_roll_rad']):.2f} deg"),
            ("peak roll rate", f"{math.degrees(m['peak_roll_rate_radps']):.1f} deg/s"),
            ("peak |LTR|", f"{m['peak_abs_ltr']:.3f}"),
            ("speed lost", f"{m['speed_lost_mps'] * KPH:.2f} km/h"),
            ("peak brake torque", f"{m['peak_brake_torque_Nm']:.4g} N·m"),
            ("lowest slip ratio", f"{m['min_slip_ratio']:.3f}"),
            ("two-wheel lift", f"yes at {m['two_wheel_lift_time_s']:.3f} s" if m["two_wheel_lift"] else "no"),
            ("peak roll estimate error", f"{math.degrees(m['peak_roll_est_error_rad']):.2f} deg")]
    if base is not None:
        b = base.metrics()
        for i, key in ((0, "peak_roll_rad"), (2, "peak_abs_ltr")):
            rows[i] = (rows[i][0], rows[i][1] + f"  ({100 * (m[key] / b[key] - 1):+.1f} % vs none)")
        rows.append(("path deviation vs none", f"{m['path_deviation_m']:.3g} m"))
    print_table("results (true model states):", rows)
    if args.out:
        output_dir(args.out, "--out", create=True)
        (args.out / "metrics.json").write_text(json.dumps(
            {"car": car.name, "maneuver": args.maneuver, "controller": args.controller, "speed_mps": speed,
             "rate_hz": run_.rate_hz, "seed": args.seed, "metrics": m}, indent=2, allow_nan=False) + "\n")
        _write_series(run_, args.out / "series.csv")
        print(f"wrote {args.out / 'metrics.json'} and {args.out / 'series.csv'}")
    return 0


def _write_series(run_, path: Path) -> None:
    """The recorded series as CSV, one column per scalar and per wheel."""
    names, cols = [], []
    for name, unit in SERIES.items():
        values = run_[name]
        if values.ndim == 1:
            names.append(f"{name} [{unit}]")
            cols.append(values)
        else:
            for i, w in enumerate(sim.WHEELS):
                names.append(f"{name}_{w} [{unit}]")
                cols.append(values[:, i])
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=",".join(names), comments="", fmt="%.9g")


def _compare(args, config) -> int:
    from rig.sil_study import compare, write_compare
    for car in ("suv", "scale10"):  # the study's cars
        _check_rate(args, config, load_car(car))
    out = output_dir(args.out or Path("runs/sil-compare"), "--out")
    study = compare(config=config, processes=args.processes, seed=args.seed)
    written = write_compare(study, out)
    print((out / "compare.md").read_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _sweep(args, config) -> int:
    from rig.sil_study import sweep, write_sweep
    if not args.from_kph < args.to_kph:
        raise CliError(f"--from-kph {args.from_kph:g} --to-kph {args.to_kph:g}: expected from < to")
    points = math.floor((args.to_kph - args.from_kph) / args.step_kph + 1e-9) + 1
    if points > MAX_SWEEP_POINTS:
        raise CliError(f"--step-kph {args.step_kph:g}: expected at most {MAX_SWEEP_POINTS} grid points from "
                       f"--from-kph to --to-kph, got {points}")
    _check_rate(args, config, load_car(args.car))  # the sweep runs at the config's rate
    speeds = tuple(float(s) for s in np.arange(args.from_kph, args.to_kph + 1e-9, args.step_kph))
    out = output_dir(args.out or Path("runs/sil-sweep"), "--out")
    study = sweep(car=args.car, speeds_kph=speeds, resolution_kph=args.resolution_kph, config=config,
                  processes=args.processes)
    written = write_sweep(study, out)
    print((out / "sweep.md").read_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
