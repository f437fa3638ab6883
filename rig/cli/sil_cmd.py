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
from rig.cli.sim_cmd import add_car_arguments, load_car, print_table, resolve_speed
from rig.control.config import ConfigError, load_config
from rig.control.laws import LAW_NAMES
from rig.sil import KPH, SERIES, run_sil


def register(sub) -> None:
    p = sub.add_parser("sil", help="close a rollover controller around the simulation",
                       description="Software-in-the-loop: controller at its own rate, modelled sensors, "
                                   "brake actuator model. One run, --compare or --sweep.")
    add_car_arguments(p)
    p.add_argument("--maneuver", choices=sorted(sim.maneuvers.MANEUVERS), default="fishhook")
    p.add_argument("--controller", choices=LAW_NAMES, default="pid-ltr")
    p.add_argument("--config", type=Path, default=None,
                   help="controller TOML (default: the shipped SUV settings, scaled to the car)")
    p.add_argument("--rate-hz", type=float, default=None, help="controller rate (default: from the config)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--compare", action="store_true",
                      help="fishhook and J-turn at 40 and 50 km/h, SUV and 1/10 car, every controller vs none")
    mode.add_argument("--sweep", action="store_true",
                      help="entry-speed sweep per controller and maneuver: lowest speed with two-wheel lift")
    p.add_argument("--monte-carlo", type=int, default=None, metavar="N",
                   help="Monte Carlo study of N car variants drawn from --uncertainty, batched SIL; with --sweep: "
                        "each variant's lift-threshold speed over the --from/--to/--step-kph grid")
    mc = p.add_argument_group("Monte Carlo (--monte-carlo N)")
    mc.add_argument("--uncertainty", type=Path, default=None, metavar="FILE.toml",
                    help="parameter distributions (default: the shipped file of the car: suv or scale10)")
    mc.add_argument("--mc-maneuvers", nargs="+", choices=sorted(sim.maneuvers.MANEUVERS), default=["fishhook"])
    mc.add_argument("--mc-speeds-kph", nargs="+", type=float, default=[50.0],
                    help="full-scale-equivalent entry speeds")
    mc.add_argument("--mc-controllers", nargs="+", choices=LAW_NAMES, default=["none", "pid-ltr", "fuzzy"])
    mc.add_argument("--duration-s", type=float, default=None,
                    help="maneuver length, full-scale equivalent (default: the maneuver's own)")
    mc.add_argument("--chunk-size", type=int, default=256, help="variants per batched task")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="run --compare/--sweep/--monte-carlo on this Dask scheduler (default: "
                        "$DASK_SCHEDULER_ADDRESS, else a local cluster of --processes workers)")
    p.add_argument("--from-kph", type=float, default=30.0, help="sweep start (full-scale equivalent)")
    p.add_argument("--to-kph", type=float, default=80.0, help="sweep end (full-scale equivalent)")
    p.add_argument("--step-kph", type=float, default=2.5, help="sweep grid step")
    p.add_argument("--resolution-kph", type=float, default=0.5, help="sweep bisection resolution")
    p.add_argument("--processes", type=int, default=2,
                   help="local worker processes for --compare/--sweep/--monte-carlo (1: in this process)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: runs/sil-compare, runs/sil-sweep; one run: nothing written)")
    p.set_defaults(func=run)


def _config(path: Path | None):
    try:
        return load_config(path)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def run(args) -> int:
    config = _config(args.config)
    if args.processes < 1:
        raise CliError(f"--processes must be >= 1, got {args.processes}")
    if args.monte_carlo is not None:
        if args.compare:
            raise CliError("--monte-carlo combines with --sweep, not with --compare")
        return _monte_carlo(args, config)
    if args.compare:
        return _compare(args, config)
    if args.sweep:
        return _sweep(args, config)
    return _single(args, config)


def _single(args, config) -> int:
    car = load_car(args.car)
    speed, note = resolve_speed(car, args.speed_kph, args.speed_basis)
    if args.rate_hz is not None and not args.rate_hz > 0:
        raise CliError(f"--rate-hz must be positive, got {args.rate_hz}")
    try:
        config.for_car(car)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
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
        args.out.mkdir(parents=True, exist_ok=True)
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
    out = args.out or Path("runs/sil-compare")
    with _executor(args) as executor:
        study = compare(config=config, seed=args.seed, executor=executor)
    written = write_compare(study, out)
    print((out / "compare.md").read_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _sweep(args, config) -> int:
    from rig.sil_study import sweep, write_sweep
    if not (0 < args.from_kph < args.to_kph and args.step_kph > 0 and args.resolution_kph > 0):
        raise CliError("--from-kph, --to-kph, --step-kph, --resolution-kph must be positive with from < to")
    car = load_car(args.car)
    try:
        config.for_car(car)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    speeds = tuple(float(s) for s in np.arange(args.from_kph, args.to_kph + 1e-9, args.step_kph))
    out = args.out or Path("runs/sil-sweep")
    with _executor(args) as executor:
        study = sweep(car=args.car, speeds_kph=speeds, resolution_kph=args.resolution_kph, config=config,
                      executor=executor)
    written = write_sweep(study, out)
    print((out / "sweep.md").read_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _executor(args):
    from rig.engine import make_executor
    return make_executor(args.processes, args.scheduler)


def _monte_carlo(args, config) -> int:
    from rig.monte_carlo import Study, run_study, write_study
    from rig.uncertainty import default_uncertainty, load_uncertainty
    if args.monte_carlo < 1:
        raise CliError(f"--monte-carlo must be >= 1 variants, got {args.monte_carlo}")
    if args.chunk_size < 1:
        raise CliError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    car = load_car(args.car)
    speeds = tuple(args.mc_speeds_kph)
    if args.sweep:
        if not (0 < args.from_kph < args.to_kph and args.step_kph > 0 and args.resolution_kph > 0):
            raise CliError("--from-kph, --to-kph, --step-kph, --resolution-kph must be positive with from < to")
        speeds = tuple(float(s) for s in np.arange(args.from_kph, args.to_kph + 1e-9, args.step_kph))
    try:
        config.for_car(car)
        uncertainty = load_uncertainty(args.uncertainty) if args.uncertainty else default_uncertainty(car.name)
        study = Study(args.car, uncertainty, args.monte_carlo, maneuvers=tuple(args.mc_maneuvers),
                      speeds_kph=speeds, controllers=tuple(dict.fromkeys(args.mc_controllers)),
                      seed=args.seed, config=config, duration_s=args.duration_s)
    except (ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    out = args.out or Path("runs/sil-monte-carlo")
    with _executor(args) as executor:
        print(f"Monte Carlo{' lift-speed sweep' if args.sweep else ''}: {study.n_variants} variants x "
              f"{len(study.cases) if not args.sweep else len(study.maneuvers) * len(study.controllers)} cases "
              f"on {executor}")
        if args.sweep:
            from rig.monte_carlo_sweep import lift_speeds, write_lift_speeds
            table = lift_speeds(study, args.resolution_kph, executor, chunk_size=args.chunk_size)
        else:
            table = run_study(study, executor, chunk_size=args.chunk_size)
    written = write_lift_speeds(table, out) if args.sweep else write_study(table, out)
    report = out / ("lift_speeds.md" if args.sweep else "summary.md")
    print(report.read_text().split("\n\nUncertain parameters")[0].split("\n\n![")[0])
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
