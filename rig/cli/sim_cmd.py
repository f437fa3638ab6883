"""`rig sim`: one open-loop NHTSA maneuver on the 8-DOF model, peaks printed, series saved."""
from __future__ import annotations

import argparse
import math

import sim
from rig.cli import CliError
from rig.hil import entry_speed
from rollover.settings import ConfigError
from rig.cli.options import number, output_dir, preset_or_file, out_path, maneuver_name

# entry speeds, full-scale equivalent: NHTSA's rollover maneuvers enter at 35-80 km/h; no road car is
# tested for rollover above 250 km/h, and 0.1 km/h is a car standing still
FULL_SCALE_SPEED_KPH = entry_speed.FULL_SCALE_SPEED_KPH
SPEED_KPH = number(0.0, 1000.0, "km/h", "an entry speed; then held to 0.1-250 km/h full-scale equivalent",
                   lo_open=True)
DT_MS = number(0.01, 100.0, "ms", "below 0.01 ms a maneuver is millions of steps and gigabytes of series; and at most "
                                 "the car's stable step")


def register(sub) -> None:
    p = sub.add_parser("sim", help="simulate a maneuver (NHTSA, FMVSS 126, ISO, a CSV steering profile) on the 8-DOF",
                       description="Run one maneuver open loop and print its peaks.")
    add_car_arguments(p)
    p.add_argument("--maneuver", type=maneuver_name, default="fishhook", metavar="NAME|FILE.csv",
                   help=f"one of {', '.join(sim.catalog.NAMES)}, or a steering profile t_s,steer_rad")
    p.add_argument("--direction", choices=("left", "right"), default="left", help="first steer direction")
    p.add_argument("--dt-ms", type=DT_MS, default=None,
                   help="integration step, 0.01 ms up to the car's stable step (default: the stable step)")
    p.add_argument("--out", type=out_path, default=None, help="write series.csv and peaks.json here")
    p.set_defaults(func=run)


def add_car_arguments(p: argparse.ArgumentParser) -> None:
    """--car, --speed-kph and --speed-basis, shared by the commands that run a maneuver."""
    p.add_argument("--car", default="suv", type=preset_or_file,
                   help=f"preset ({', '.join(sim.preset_names())}) or a car TOML file")
    p.add_argument("--speed-kph", type=SPEED_KPH, default=50.0,
                   help=f"entry speed (full-scale equivalent {FULL_SCALE_SPEED_KPH[0]:g} to "
                        f"{FULL_SCALE_SPEED_KPH[1]:g} km/h)")
    p.add_argument("--speed-basis", choices=("auto", "car", "full-scale"), default="auto",
                   help="whether --speed-kph is the car's own speed or the full-scale-equivalent "
                        "(Froude) speed; auto: full-scale for a scaled car")


def load_car(spec: str) -> sim.VehicleParams:
    try:
        return sim.load_car(spec)
    except sim.ConfigError as exc:
        raise CliError(f"--car: {exc}") from None


def resolve_speed(car: sim.VehicleParams, speed_kph: float, basis: str,
                  limit_mps: float | None = None, limit_why: str = "") -> tuple[float, str]:
    """The car's entry speed in m/s and a sentence saying how it was read (rig.hil.entry_speed), or a CliError."""
    try:
        return entry_speed.resolve_speed(car, speed_kph, basis, limit_mps, limit_why)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def peak_rows(pk: dict, car: sim.VehicleParams) -> list[tuple[str, str]]:
    """Human-readable peak table (degrees and g at the edge)."""
    ts = car.scale.time_ratio
    rows = [
        ("peak roll angle", f"{math.degrees(pk['peak_roll_rad']):.2f} deg"),
        ("peak roll rate", f"{math.degrees(pk['peak_roll_rate_radps']):.1f} deg/s"),
        ("peak lateral acceleration", f"{pk['peak_ay_mps2'] / sim.G_MPS2:.3f} g"),
        ("peak yaw rate", f"{math.degrees(pk['peak_yaw_rate_radps']):.1f} deg/s"),
        ("peak |LTR|", f"{pk['peak_abs_ltr']:.3f}"),
        ("wheel lift", "yes" if pk["wheel_lift"] else "no"),
        ("two-wheel lift", f"yes at {pk['two_wheel_lift_time_s']:.3f} s" if pk["two_wheel_lift"] else "no"),
        ("speed lost", f"{pk['speed_lost_mps'] * 3.6:.2f} km/h"),
    ]
    if ts != 1.0:
        rows.insert(2, ("  full-scale equivalent", f"{math.degrees(pk['peak_roll_rate_radps']) * ts:.1f} deg/s"))
    return rows


def print_table(title: str, rows: list[tuple[str, str]]) -> None:
    width = max(len(k) for k, _ in rows)
    print(title)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")


def run(args) -> int:
    car = load_car(args.car)
    speed, note = resolve_speed(car, args.speed_kph, args.speed_basis)
    hw = sim.delta_03g(car)
    man = sim.build_maneuver(args.maneuver, car, speed, direction=1 if args.direction == "left" else -1,
                             handwheel_03g_rad=hw)
    dt = args.dt_ms / 1000 if args.dt_ms is not None else None
    if dt is not None and dt > car.integration.max_step_s:
        raise CliError(f"--dt-ms {args.dt_ms:g}: expected at most the stable RK4 step of {car.name}, "
                       f"{car.integration.max_step_s * 1e3:g} ms")
    if args.out:
        output_dir(args.out, "--out")
    res = sim.simulate(car, man, dt_s=dt)
    pk = res.peaks()
    print(f"{args.maneuver} on {car.name}: entry speed {note}")
    print(f"  delta_0.3g = {math.degrees(hw):.2f} deg handwheel (steering ratio {car.steering.ratio:g}), "
          f"amplitude {math.degrees(man.amplitude_rad):.2f} deg road wheel, dt = {res.dt_s * 1000:.4g} ms")
    if pk["countersteer_time_s"] is not None:
        print(f"  countersteer at {pk['countersteer_time_s'] - man.start_s:.3f} s after the first steer")
    print_table("peaks:", peak_rows(pk, car))
    if args.out:
        output_dir(args.out, "--out", create=True)
        res.to_csv(args.out / "series.csv")
        res.peaks_to_json(args.out / "peaks.json", extra={
            "speed_mps": speed, "speed_note": note, "handwheel_03g_rad": hw,
            "amplitude_rad": man.amplitude_rad, "direction": man.direction})
        print(f"wrote {args.out / 'series.csv'} and {args.out / 'peaks.json'}")
    return 0
