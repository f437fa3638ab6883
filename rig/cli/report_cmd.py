"""`rig report`: sim-vs-measured validation report of one or more logged runs."""
from __future__ import annotations

from pathlib import Path

from rig.cli.options import input_file, output_dir, preset_or_file, usable_path, out_path


def register(sub) -> None:
    p = sub.add_parser("report", help="validate the 8-DOF model against logged runs (HTML, Markdown, JSON, CSV/Parquet, rrd)",
                       description="Re-simulate each run with its measured inputs and score the model per channel "
                                   "(RMSE, peaks, Pearson r, ISO/TS 18571 with each channel's noise floor). Several runs "
                                   "of one test give means, spreads and corridor plots; figures as PNG, SVG "
                                   "and PDF, the aligned series as CSV and Parquet.")
    add_source_arguments(p)
    p.add_argument("--out", type=out_path, default=Path("report"), help="output directory (default: ./report)")
    p.add_argument("--reference", choices=("car", "full-scale"), default="car",
                   help="model parameters: the car's own, or its full-size reference Froude-scaled to it")
    p.set_defaults(func=run)


def add_source_arguments(p) -> None:
    """RUN positional arguments and --car, --dbc, --config, shared with `rig identify`."""
    p.add_argument("runs", nargs="+", metavar="RUN", type=usable_path,
                   help="run directory (run.json + frames.log, .blf or .mf4) or a CAN log (.log, .asc, .blf, .mf4; needs --car)")
    p.add_argument("--car", default=None, type=preset_or_file,
                   help="car preset or TOML file (default: the car in run.json)")
    p.add_argument("--dbc", type=input_file, default=None, help="DBC file (default: the packaged car.dbc)")
    p.add_argument("--config", type=input_file, default=None,
                   help="validation settings TOML (default: validation/defaults.toml)")
    p.add_argument("--window", default=None, metavar="T0:T1",
                   help="score only T0..T1, seconds from the log's first frame (default: run.json's t0 to the log's "
                        "end; for a bare log, the maneuver found from the rig's session, ARM/DISARM or steering frames)")


def load_inputs(args):
    """(config, car or None, window or None) from the shared arguments; bad ones are sim.InputError (rig.cli
    answers them)."""
    from rig.cli.sim_cmd import load_car
    from validation.config import load_config
    from validation.window import parse_window
    config = load_config(args.config)
    car = load_car(args.car) if args.car else None
    window = parse_window(args.window) if args.window is not None else None
    return config, car, window


def run(args) -> int:
    from validation.report import make_report, summary_lines
    config, car, window = load_inputs(args)
    output_dir(args.out, "--out")
    # bad runs and logs are validation's RunError, LogError, MeasurementError: InputErrors, exit 2; any other
    # exception (a ValueError included) is a bug and keeps its traceback
    paths = make_report(args.runs, args.out, config=config, car=car, dbc=args.dbc, reference=args.reference,
                        car_source=args.car, log_window_s=window)
    import json
    doc = json.loads(paths["scores"].read_text())
    for line in summary_lines(doc):
        print(line)
    print(f"wrote {paths['html']}, {paths['markdown']}, {paths['scores']}, {paths['rrd']}, "
          f"{len(paths['figures'])} figures in {Path(args.out) / 'plots'} (PNG, SVG, PDF), "
          f"{len(paths['series'])} series tables in {Path(args.out) / 'series'} (CSV, Parquet)")
    return 0 if doc["passed"] else 1
