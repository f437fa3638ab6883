"""`rig sil`: a rollover controller closed around the simulation (software-in-the-loop).

One run (`--car --maneuver --speed-kph --controller`), the seed study's table (`--compare`) or the
rollover-speed sweep (`--sweep`).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import sim
from rig.cli import CliError
from rig.cli.controller_args import SPEC_HELP, builtin_config, check_for_cars, controller_spec, load
from rig.cli.options import bounded_type, input_file, maneuver_name, number, output_dir, out_path
from rig.cli.sim_cmd import FULL_SCALE_SPEED_KPH, add_car_arguments, load_car, print_table, resolve_speed
from rig.control.config import RATE_BOUND, ConfigError, load_config
from rig.control.laws import LAW_NAMES
from rig.studies.sil import KPH, SERIES, run_sil
from runformat import jsonio


RATE_HZ = bounded_type(RATE_BOUND)
SEED = number(0, 2**63 - 1, "", "numpy's generators take non-negative seeds", integer=True)
SWEEP_KPH = number(*FULL_SCALE_SPEED_KPH, "km/h", "full-scale equivalent")
STEP_KPH = number(0.1, 50.0, "km/h", "the sweep's grid")
RESOLUTION_KPH = number(0.01, 10.0, "km/h", "the bisection's last interval")
PROCESSES = number(1, 256, "", "worker processes", integer=True)
MC_VARIANTS = number(1, 1_000_000, "", "car variants", integer=True)
CHUNK = number(1, 65536, "", "variants per batched task", integer=True)
DURATION_S = number(0.5, 60.0, "s", "a maneuver's length")
MAX_SWEEP_POINTS = 500  # grid points per controller and maneuver: each is a full closed-loop simulation


def register(sub) -> None:
    p = sub.add_parser("sil", help="close a rollover controller around the simulation",
                       description="Software-in-the-loop: controller at its own rate, modelled sensors, "
                                   "brake actuator model. One run, --compare or --sweep.")
    add_car_arguments(p)
    p.add_argument("--maneuver", type=maneuver_name, default="fishhook", metavar="NAME|FILE.csv",
                   help=f"one of {', '.join(sim.catalog.NAMES)}, or a steering profile t_s,steer_rad")
    p.add_argument("--controller", type=controller_spec, default="pid-ltr", metavar="SPEC",
                   help=f"the controller: {SPEC_HELP} (default pid-ltr)")
    p.add_argument("--controller-config", type=input_file, default=None, metavar="FILE.toml",
                   help="the controller's settings (for a built-in law: a controller file, as --config)")
    p.add_argument("--config", type=input_file, default=None,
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
    p.add_argument("--monte-carlo", type=MC_VARIANTS, default=None, metavar="N",
                   help="Monte Carlo study of N car variants (1 to 1e6) drawn from --uncertainty, batched SIL; with "
                        "--sweep: each variant's lift-threshold speed over the --from/--to/--step-kph grid")
    mc = p.add_argument_group("Monte Carlo (--monte-carlo N)")
    mc.add_argument("--uncertainty", type=input_file, default=None, metavar="FILE.toml",
                    help="parameter distributions (default: the shipped file of the car: suv or scale10)")
    mc.add_argument("--mc-maneuvers", nargs="+", type=maneuver_name, default=["fishhook"], metavar="NAME|FILE.csv")
    mc.add_argument("--mc-speeds-kph", nargs="+", type=SWEEP_KPH, default=[50.0],
                    help="full-scale-equivalent entry speeds")
    mc.add_argument("--mc-controllers", nargs="+", type=controller_spec, default=["none", "pid-ltr", "fuzzy"],
                    metavar="SPEC", help="controllers to compare (built-in names or specs as --controller; "
                                         "--controller-config holds the settings of the plain-Python ones)")
    mc.add_argument("--duration-s", type=DURATION_S, default=None,
                    help="maneuver length, full-scale equivalent, 0.5 to 60 s (default: the maneuver's own)")
    mc.add_argument("--chunk-size", type=CHUNK, default=256, help="variants per batched task, 1 to 65536")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="run --compare/--sweep/--monte-carlo on this Dask scheduler (default: "
                        "$DASK_SCHEDULER_ADDRESS, else a local cluster of --processes workers)")
    p.add_argument("--out", type=out_path, default=None,
                   help="output folder (default: runs/sil-compare, runs/sil-sweep; one run: nothing written)")
    p.set_defaults(func=run)


def _config(path: Path | None):
    try:
        return load_config(path)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def _check_rate(args, config, car) -> None:
    """The controller's rate scaled to the car within RATE_BOUND (ControllerConfig.for_car checks it), said
    with the file it came from: a config file's rate_hz = 1e9 would hang the run as surely as the option did."""
    try:
        config.for_car(car)  # also a car with no scale to the reference: bad input
    except ConfigError as exc:
        raise CliError(f"{args.config or 'the shipped controller settings'}: {exc}") from None


def run(args) -> int:
    config = _config(args.config)
    if args.monte_carlo is not None:
        if args.compare:
            raise CliError("--monte-carlo combines with --sweep, not with --compare")
        return _monte_carlo(args, config)
    if args.controller_config is not None and args.config is not None and args.controller in LAW_NAMES:
        raise CliError(f"--config {args.config} and --controller-config {args.controller_config}: both give the "
                       f"settings of the built-in law {args.controller}; expected one")
    args.loaded = load(args.controller, args.controller_config)
    config = builtin_config(args.loaded, args.controller_config, config)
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
    _check_rate(args, config, car)
    loaded = args.loaded
    check_for_cars([loaded], [car], config)
    maneuver = sim.build_maneuver(args.maneuver, car, speed, handwheel_03g_rad=sim.delta_03g(car))
    run_ = run_sil(car, maneuver, loaded, config=config, seed=args.seed, rate_hz=args.rate_hz)
    base = run_sil(car, maneuver, "none", config=config, seed=args.seed, rate_hz=args.rate_hz) \
        if loaded.builtin != "none" else None
    m = run_.metrics(base)
    print(f"SIL {loaded.name} on {car.name}, {args.maneuver}, entry speed {note}, "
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
        (args.out / "metrics.json").write_text(jsonio.dumps(
            {"car": car.name, "maneuver": args.maneuver, "controller": loaded.name,
             "controller_source": loaded.source.as_dict(), "speed_mps": speed,
             "rate_hz": run_.rate_hz, "seed": args.seed, "metrics": m}))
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
    from rig.studies.sil_study import compare, write_compare
    cars = [load_car(car) for car in ("suv", "scale10")]  # the study's cars
    for car in cars:
        _check_rate(args, config, car)
    loaded = args.loaded
    check_for_cars([loaded], cars, config)
    controllers = LAW_NAMES if loaded.builtin else (*LAW_NAMES, loaded)
    out = output_dir(args.out or Path("runs/sil-compare"), "--out")
    with _executor(args) as executor:
        study = compare(config=config, seed=args.seed, executor=executor, controllers=controllers)
    written = write_compare(study, out)
    print((out / "compare.md").read_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _sweep(args, config) -> int:
    from rig.studies.sil_study import sweep, write_sweep
    if not args.from_kph < args.to_kph:
        raise CliError(f"--from-kph {args.from_kph:g} --to-kph {args.to_kph:g}: expected from < to")
    points = math.floor((args.to_kph - args.from_kph) / args.step_kph + 1e-9) + 1
    if points > MAX_SWEEP_POINTS:
        raise CliError(f"--step-kph {args.step_kph:g}: expected at most {MAX_SWEEP_POINTS} grid points from "
                       f"--from-kph to --to-kph, got {points}")
    car = load_car(args.car)
    _check_rate(args, config, car)  # the sweep runs at the config's rate
    loaded = args.loaded
    check_for_cars([loaded], [car], config)
    controllers = LAW_NAMES if loaded.builtin else (*LAW_NAMES, loaded)  # a plain-Python one beside the laws
    speeds = tuple(float(s) for s in np.arange(args.from_kph, args.to_kph + 1e-9, args.step_kph))
    out = output_dir(args.out or Path("runs/sil-sweep"), "--out")
    with _executor(args) as executor:
        study = sweep(car=args.car, speeds_kph=speeds, resolution_kph=args.resolution_kph, config=config,
                      executor=executor, controllers=controllers)
    written = write_sweep(study, out)
    print((out / "sweep.md").read_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _executor(args):
    from rig.studies.engine import make_executor
    return make_executor(args.processes, args.scheduler)


def _monte_carlo(args, config) -> int:
    from rig.studies.monte_carlo import Study, run_study, write_study
    from rig.studies.uncertainty import default_uncertainty, load_uncertainty
    car = load_car(args.car)
    speeds = tuple(args.mc_speeds_kph)
    if args.sweep:
        if not args.from_kph < args.to_kph:
            raise CliError(f"--from-kph {args.from_kph:g} --to-kph {args.to_kph:g}: expected from < to")
        speeds = tuple(float(s) for s in np.arange(args.from_kph, args.to_kph + 1e-9, args.step_kph))
    _check_rate(args, config, car)
    loaded = [load(spec, args.controller_config) if spec not in LAW_NAMES else spec
              for spec in dict.fromkeys(args.mc_controllers)]
    custom = tuple(k for k in loaded if not isinstance(k, str))
    check_for_cars(custom, [car], config)
    names = [k if isinstance(k, str) else k.name for k in loaded]
    if len(set(names)) < len(names):
        raise CliError(f"--mc-controllers {' '.join(args.mc_controllers)}: two controllers are called "
                       f"{next(n for n in names if names.count(n) > 1)!r}; expected distinct names")
    try:
        uncertainty = load_uncertainty(args.uncertainty) if args.uncertainty else default_uncertainty(car.name)
        study = Study(args.car, uncertainty, args.monte_carlo, maneuvers=tuple(args.mc_maneuvers),
                      speeds_kph=speeds, controllers=tuple(names), custom=custom,
                      seed=args.seed, config=config, duration_s=args.duration_s)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    out = output_dir(args.out or Path("runs/sil-monte-carlo"), "--out")
    with _executor(args) as executor:
        print(f"Monte Carlo{' lift-speed sweep' if args.sweep else ''}: {study.n_variants} variants x "
              f"{len(study.cases) if not args.sweep else len(study.maneuvers) * len(study.controllers)} cases "
              f"on {executor}")
        if args.sweep:
            from rig.studies.monte_carlo_sweep import lift_speeds, write_lift_speeds
            table = lift_speeds(study, args.resolution_kph, executor, chunk_size=args.chunk_size)
        else:
            table = run_study(study, executor, chunk_size=args.chunk_size)
    written = write_lift_speeds(table, out) if args.sweep else write_study(table, out)
    report = out / ("lift_speeds.md" if args.sweep else "summary.md")
    print(report.read_text().split("\n\nUncertain parameters")[0].split("\n\n![")[0])
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
