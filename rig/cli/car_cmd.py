"""`rig car`: the car file of a real car -- a commented template, and the parameters a formula gives from bench
measurements (sim.carfile, sim.measure; docs/car-file.md says how to measure) -- and the car's E-stop CLEAR
(rig.hil.session.clear_estop), asked for by the operator. This module parses and prints: each tool prints the
car-file lines to paste."""
from __future__ import annotations

import math

import numpy as np

import sim
from rig.cli import CliError, busargs, sim_cmd
from rig.cli.options import input_file, number, out_path, output_file, preset_or_file
from sim import measure as M
from rollover.csvtable import read_table
from rollover.settings import ConfigError

LENGTH = number(1e-4, 10.0, "m", "a 1/10 car's lengths are centimetres", lo_open=False)
MASS = number(0.0, 1000.0, "kg", "a scale reading")
PERIOD = number(0.01, 100.0, "s", "a pendulum's period")
ANGLE_DEG = number(0.1, 89.9, "deg", "a tip angle between flat and vertical")
SHARE = number(0.0, 1.0, "", "the front axle's share")


def register(sub) -> None:
    p = sub.add_parser("car", help="the car file of a real car: a commented template and parameters from "
                                   "bench measurements; the car's E-stop CLEAR",
                       description="Write a commented car-file template, or compute car-file parameters from "
                                   "measurements (docs/car-file.md has the procedures; each tool prints the lines "
                                   "to paste into the car file), or take the car out of E-stop (clear-estop).")
    tools = p.add_subparsers(dest="tool", required=True, metavar="TOOL")

    t = tools.add_parser("template", help="write a commented car file valued from a preset")
    t.add_argument("--out", type=out_path, required=True, help="the car file to write, e.g. my_car.toml")
    t.add_argument("--from", dest="preset", default="scale10", choices=sim.preset_names(),
                   help="the preset whose values fill it (default scale10)")
    t.add_argument("--force", action="store_true", help="overwrite an existing file")
    t.set_defaults(func=template_main)

    c = tools.add_parser("cg-height", help="CG position and height from four scales and an axle lift, or a tip angle")
    c.add_argument("--wheelbase-m", type=LENGTH, help="axle to axle")
    c.add_argument("--loads-kg", type=MASS, nargs=4, metavar=("FL", "FR", "RL", "RR"),
                   help="the four scale readings, car level")
    c.add_argument("--lift-m", type=LENGTH, help="how far the rear wheel centres were raised")
    c.add_argument("--lifted-front-kg", type=MASS, help="the two front scales' sum with the rear lifted")
    c.add_argument("--wheel-radius-m", type=LENGTH, help="loaded wheel radius (the axles' height)")
    c.add_argument("--track-m", type=LENGTH, help="track (with --loads-kg: the CG's lateral offset too)")
    c.add_argument("--tip-angle-deg", type=ANGLE_DEG, help="instead of a lift: the side tilt at which the car tips")
    c.set_defaults(func=cg_main)

    i = tools.add_parser("inertia", help="an inertia from a bifilar or trifilar pendulum's period")
    i.add_argument("method", choices=("bifilar", "trifilar"))
    i.add_argument("--mass-kg", type=MASS, required=True, help="the suspended car's mass")
    i.add_argument("--wire-length-m", type=LENGTH, required=True)
    i.add_argument("--period-s", type=PERIOD, required=True, help="one swing's period (time 20 swings / 20)")
    i.add_argument("--wire-spacing-m", type=LENGTH, help="bifilar: distance between the two wires")
    i.add_argument("--radius-m", type=LENGTH, help="trifilar: radius of the wires' circle")
    i.add_argument("--platform-kg", type=MASS, default=0.0, help="trifilar: the platform's mass")
    i.add_argument("--platform-period-s", type=PERIOD, help="trifilar: the empty platform's period")
    i.add_argument("--axis", choices=("yaw", "roll"), default="yaw",
                   help="yaw: car level; roll: car hung nose up (printed as the whole car's, to reduce with "
                        "--car to the sprung roll inertia)")
    i.add_argument("--car", type=preset_or_file, default=None,
                   help="with --axis roll: the car file whose masses and heights reduce it to inertia.roll_sprung_kgm2")
    i.set_defaults(func=inertia_main)

    r = tools.add_parser("roll-decay", help="roll stiffness and damping from a free-decay trace (log decrement)")
    r.add_argument("trace", type=input_file, metavar="TRACE.csv",
                   help="CSV with a header: time and roll angle (or roll rate) after a push on one side")
    r.add_argument("--time-column", default="t_s", help="the time column, in s (default t_s)")
    r.add_argument("--column", default="roll_rad", help="the signal column (default roll_rad; gyro_x_radps works too)")
    r.add_argument("--car", type=preset_or_file, required=True,
                   help="the car file giving the sprung mass, roll arm and sprung roll inertia")
    r.add_argument("--front-share", type=SHARE, default=None,
                   help="the front axle's share of stiffness and damping (default: the car file's stiffness split)")
    r.set_defaults(func=decay_main)

    e = tools.add_parser("clear-estop", help="take the car on the bus out of E-stop (it refuses unless it stands)",
                         description="Sends the car a CLEAR with its session token, after 50 ms of a released "
                                     "BRAKE_CMD, a zero-throttle DRIVE_CMD and a heartbeat without the E-stop bit "
                                     "(rig.hil.session.clear_estop). The car leaves E-stop for DISARMED only when "
                                     "every wheel stands and nothing is demanded; it says so in CAR_STATUS. Asks for "
                                     "the operator's y first (--yes: no question).")
    busargs.add_bus_arguments(e)
    e.add_argument("--yes", action="store_true", help="do not ask for confirmation (scripted use)")
    e.add_argument("--timeout-s", type=number(0.01, 60.0, "s", "a wait for the car's CAR_STATUS"), default=1.0,
                   help="how long to wait for the car's CAR_STATUS (default 1)")
    e.add_argument("--rate-scale", type=number(0.01, 1.0, "", "the car's rate scale", lo_open=False), default=1.0,
                   help="the car's rate scale (default 1; the emulated car in a slow guest runs at 0.25)")
    e.set_defaults(func=clear_estop_main)


def _need(args, *names: str, why: str) -> None:
    missing = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n) is None]
    if missing:
        raise CliError(f"rig car {args.tool}: {why} needs {', '.join(missing)}")


def template_main(args) -> int:
    from sim.carfile import template
    path = output_file(args.out, "--out")
    if path.exists() and not args.force:
        raise CliError(f"--out {path}: the file exists (pass --force to overwrite it)")
    path.write_text(template(args.preset) + "\n", encoding="utf-8")
    print(f"car file template (values of {args.preset}): {path}")
    print(f"  edit its numbers, then: rig sim --car {path}; rig check --car {path}")
    return 0


def cg_main(args) -> int:
    try:
        if args.tip_angle_deg is not None:
            _need(args, "track_m", why="a tip angle")
            h = M.cg_height_from_tip_angle(args.track_m, math.radians(args.tip_angle_deg))
            print("[geometry]")
            print(f"cg_height_m = {h:.6g}")
            return 0
        _need(args, "wheelbase_m", "loads_kg", why="a CG from the scales")
        level = M.AxleLoads(*args.loads_kg)
        cg = M.cg_from_axle_lift(args.wheelbase_m, level, args.wheel_radius_m, args.lifted_front_kg, args.lift_m,
                                 args.track_m)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    print(f"# total {cg.total_kg:.4g} kg" + (f", CG {cg.cg_left_of_centre_m * 1e3:+.1f} mm left of the centre line"
                                              if cg.cg_left_of_centre_m is not None else ""))
    print("[mass]")
    print(f"total_kg = {cg.total_kg:.6g}")
    print("[geometry]")
    print(f"cg_to_front_axle_m = {cg.cg_to_front_axle_m:.6g}")
    print(f"cg_to_rear_axle_m = {cg.cg_to_rear_axle_m:.6g}")
    if cg.cg_height_m is not None:
        print(f"cg_height_m = {cg.cg_height_m:.6g}")
    return 0


def inertia_main(args) -> int:
    try:
        if args.method == "bifilar":
            _need(args, "wire_spacing_m", why="a bifilar pendulum")
            inertia = M.bifilar_inertia_kgm2(args.mass_kg, args.wire_spacing_m, args.wire_length_m, args.period_s)
        else:
            _need(args, "radius_m", why="a trifilar pendulum")
            inertia = M.trifilar_inertia_kgm2(args.mass_kg, args.radius_m, args.wire_length_m, args.period_s,
                                              args.platform_kg, args.platform_period_s)
        if args.axis == "yaw":
            print("[inertia]")
            print(f"yaw_kgm2 = {inertia:.6g}")
            return 0
        print(f"# the whole car's roll inertia about its CG: {inertia:.6g} kg m^2")
        if args.car is None:
            print("# pass --car CAR_FILE to reduce it to the sprung roll inertia")
            return 0
        car = sim_cmd.load_car(args.car)
        g, m = car.geometry, car.mass
        ixs = M.sprung_roll_inertia_kgm2(inertia, m.total_kg, g.cg_height_m, m.sprung_kg, g.sprung_cg_height_m,
                                         car.unsprung_kg, 0.5 * (g.unsprung_cg_height_front_m
                                                                 + g.unsprung_cg_height_rear_m), g.track_mean_m)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    print("[inertia]")
    print(f"roll_sprung_kgm2 = {ixs:.6g}")
    return 0


def decay_main(args) -> int:
    car = sim_cmd.load_car(args.car)
    trace = read_table(args.trace, (args.time_column, args.column),
                       what=f"a CSV file with a header: {args.time_column}, {args.column}")
    cols = {name: np.asarray(trace.column(name)) for name in (args.time_column, args.column)}
    s = car.suspension
    share = args.front_share if args.front_share is not None else \
        s.roll_stiffness_front_Nm_per_rad / s.roll_stiffness_Nm_per_rad
    try:
        decay = M.roll_decay(cols[args.time_column], cols[args.column])
        roll = M.roll_stiffness_damping(decay, car.mass.sprung_kg, car.geometry.sprung_cg_above_roll_axis_m,
                                        car.inertia.roll_sprung_kgm2, share)
    except ConfigError as exc:
        raise CliError(f"{args.trace}: {exc}") from None
    print(f"# {decay.peaks} peaks: damped {decay.damped_frequency_hz:.3f} Hz, natural {decay.natural_frequency_hz:.3f} "
          f"Hz, damping ratio {decay.damping_ratio:.4f} (log decrement {decay.log_decrement:.4f} per period)")
    print(f"# total roll stiffness {roll.stiffness_Nm_per_rad:.5g} N m/rad, damping {roll.damping_Nms_per_rad:.5g} "
          f"N m s/rad, front share {share:.3f}")
    print("[suspension]")
    print(f"roll_stiffness_front_Nm_per_rad = {roll.front_stiffness:.6g}")
    print(f"roll_stiffness_rear_Nm_per_rad = {roll.rear_stiffness:.6g}")
    print(f"roll_damping_front_Nms_per_rad = {roll.front_damping:.6g}")
    print(f"roll_damping_rear_Nms_per_rad = {roll.rear_damping:.6g}")
    return 0


CLEAR_RULE = ("the car takes a CLEAR only at rest: every wheel under 1 rad/s, no brake or throttle demanded, no "
              "E-stop bit in the rig's heartbeat, and its current session token")


def confirm(question: str, yes: bool, refusal: str) -> None:
    """The operator's y; --yes answers it; no terminal on stdin is a refusal (one line, exit 2)."""
    import sys
    if yes:
        return
    if not sys.stdin.isatty():
        raise CliError(f"{refusal}: {question} needs the operator's y at a terminal, and stdin is not one "
                       f"(pass --yes for scripted use)")
    try:
        answer = input(f"{question}? [y/N] ").strip().lower()
    except EOFError:
        answer = ""
    if answer not in ("y", "yes"):
        raise CliError(f"{refusal}: the operator answered {answer or 'nothing'!r} (expected y)")


def clear_estop_main(args) -> int:
    from rig.hil.busconfig import BusOpenError
    from rig.hil.session import clear_estop
    bus_config = busargs.bus_config(args)
    confirm(f"clear the E-stop of the car on {bus_config.name} (stand clear, the car stays DISARMED)", args.yes,
            "not clearing")
    try:
        bus = bus_config.open()
    except BusOpenError as exc:
        raise CliError(str(exc)) from None
    try:
        outcome = clear_estop(bus, timeout_s=args.timeout_s, rate_scale=args.rate_scale)
    finally:
        bus.shutdown()
    print(f"car state: {outcome.state.name}")
    if outcome.refused:
        print(f"the car refused the CLEAR (CAR_STATUS fault_clear_refused): {CLEAR_RULE}; stop the car and "
              f"clear again")
        return 1
    if outcome.state.name in ("ESTOP", "FAILSAFE"):
        print(f"the car is still in {outcome.state.name}: it did not answer the CLEAR in time")
        return 1
    return 0
