"""`rig identify`: fit the car's uncertain parameters to logged runs and write an updated car file."""
from __future__ import annotations

from pathlib import Path

from rig.cli import CliError
from runformat import jsonio
from rig.cli.options import inside, output_dir, output_file, safe_name, out_path
from rig.cli.report_cmd import add_source_arguments, load_inputs


def register(sub) -> None:
    # validation.identify is imported when the command runs: it pulls in scipy, which costs seconds to
    # import (tens of seconds in the vcan guest) in every `rig` process otherwise
    p = sub.add_parser("identify", help="fit the car's parameters (roll, tyres, CG, brakes) to runs",
                       description="Least-squares fit of the 8-DOF model to one or more runs; prints estimates "
                                   "with 95 % confidence intervals and the scores before and after.")
    add_source_arguments(p)
    p.add_argument("--params", default=None,
                   help="comma-separated parameters to fit, of one group: lateral (IMU channels of steering runs: "
                        "roll_stiffness, roll_damping, c_alpha_front, c_alpha_rear, cg_height, cg_to_front_axle, "
                        "yaw_inertia) or longitudinal (wheel speeds of straight runs: brake_delay, brake_gain, "
                        "rolling_resistance). Default: from the runs' maneuvers: steering runs the first five, "
                        "straight-braking runs brake_delay and brake_gain, coast-down runs rolling_resistance; an "
                        "unknown name lists what can be fitted")
    p.add_argument("--out", type=out_path, default=None,
                   help="identified car TOML to write (default: <car>_identified.toml here; the car inside is named "
                        "<car>_identified too)")
    p.set_defaults(func=run)


def run(args) -> int:
    import sim
    from validation.identify import PARAMETERS, default_parameters, group_of, identify
    config, car, window = load_inputs(args)
    if args.params is None:
        names = default_parameters(args.runs, car=car, dbc=args.dbc, car_source=args.car)
    else:
        names = tuple(n.strip() for n in args.params.split(",") if n.strip())
    unknown = [n for n in names if n not in PARAMETERS]
    if unknown or not names:
        raise CliError(f"--params: unknown parameter {unknown[0] if unknown else '(none)'}; "
                       f"expected some of {', '.join(PARAMETERS)}")
    group_of(names)  # one group, before the fit
    if args.out is not None:
        output_file(args.out, "--out")  # before the fit, which takes a while
    result = identify(args.runs, names, config=config, car=car, dbc=args.dbc, car_source=args.car,
                      log_window_s=window)
    for line in result.summary_lines():
        print(line)
    # the default name comes from run.json: a car named '../../x' must not choose where the file goes
    out = args.out or inside(Path.cwd(), f"{safe_name(result.params.name)}.toml")
    output_dir(out.parent, "--out", create=True)
    out.write_text(sim.params_to_toml(result.params))
    out.with_suffix(".json").write_text(jsonio.dumps(result.as_dict()))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0
