"""`rig calibrate brakes|steering|imu`: a real car's brake maps, servo map and IMU mounting from measurements,
written into a copy of its car file with a record of how they were measured (rig.hil.calibrate;
docs/car-file.md has the procedures). This module parses and prints."""
from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import sim

from rig.cli import CliError, busargs, sim_cmd
from rig.cli.options import input_file, number, out_path, output_file, preset_or_file
from rollover.settings import ConfigError

if TYPE_CHECKING:
    from rig.hil.calibrate import Calibration

SECONDS = number(0.1, 60.0, "s", "a still reading of up to a minute")
TOLERANCE = number(0.0, 0.5, "", "a fraction of full torque", lo_open=False)
EMULATED_RATE_SCALE = 0.25


def _common(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--car", type=preset_or_file, required=True, help="the car file (or preset) to start from")
    p.add_argument("--out", type=out_path, required=True,
                   help=f"the calibrated car file to write (a copy: the {what} replaced); its record goes beside it "
                        f"as <stem>.calibration.json")
    p.add_argument("--force", action="store_true", help="overwrite --out and its record if they exist")


def register(sub: Any) -> None:
    p = sub.add_parser("calibrate", help="brake maps, servo map and IMU mounting from measurements, into a copy of "
                                         "the car file",
                       description="Computes a car-file calibration from measurements (docs/car-file.md: Brakes, "
                                   "Steering servo, IMU pose) and writes a copy of the car file with it, beside it "
                                   "a record of how it was measured (<stem>.calibration.json).")
    kinds = p.add_subparsers(dest="what", required=True, metavar="WHAT")

    b = kinds.add_parser("brakes", help="per-wheel brake torque at each duty: bench lever or floor deceleration")
    b.add_argument("measurements", type=input_file, metavar="BRAKES.csv",
                   help="columns wheel (fl, fr, rl, rr), duty (0..1) and torque_Nm, force_N + arm_m, force_kg + "
                        "arm_m (a spring scale on a lever) or decel_mps2 (the car's deceleration with that wheel "
                        "braked; duty-0 rows: the coast-down)")
    b.add_argument("--tolerance", type=TOLERANCE, default=0.02,
                   help="a wheel more than this fraction of full torque off the common map gets its own map "
                        "(default 0.02)")
    _common(b, "brake maps")
    b.set_defaults(func=main)

    s = kinds.add_parser("steering", help="the servo map from protractor readings or steady circles")
    s.add_argument("measurements", type=input_file, metavar="STEERING.csv",
                   help="columns command (-1 full right .. +1 full left) and angle_deg, angle_rad, angle_left_deg + "
                        "angle_right_deg (protractor, > 0 left) or radius_m (a steady circle at walking pace, > 0 "
                        "left, inf straight)")
    _common(s, "servo map")
    s.set_defaults(func=main)

    i = kinds.add_parser("imu", help="the IMU's mounting roll and pitch from still readings on a level floor")
    i.add_argument("measurements", type=input_file, nargs="?", metavar="STILL.csv",
                   help="still readings in the sensor's axes (columns gyro_x_radps ... accel_z_mps2); without it: "
                        "listen to the car over the bus (it stays DISARMED: nothing is sent)")
    busargs.add_bus_arguments(i)
    i.add_argument("--emulate", action="store_true", help="listen to the emulated car (in this process, on a virtual "
                                                          "bus)")
    i.add_argument("--seconds", type=SECONDS, default=2.0, help="how long to listen (default 2)")
    i.add_argument("--rate-scale", type=number(0.01, 1.0, "", "the car's rate scale", lo_open=False), default=None,
                   help=f"the car's rate scale (default 1; with --emulate {EMULATED_RATE_SCALE:g})")
    _common(i, "IMU mounting")
    i.set_defaults(func=main)


def _imu(args: argparse.Namespace, car: sim.VehicleParams) -> tuple[Calibration, str, str | None]:
    from rig.hil import calibrate as cal
    from rig.hil.busconfig import BusOpenError
    if args.measurements is not None:
        if args.emulate or args.bus or args.interface:
            raise CliError(f"{args.measurements}: expected either a STILL.csv or a bus to listen to, not both")
        return cal.imu_calibration(cal.imu_frames_from_csv(args.measurements), car, str(args.measurements)), \
            str(args.measurements), cal.file_sha256(args.measurements)
    scale = args.rate_scale if args.rate_scale is not None else (EMULATED_RATE_SCALE if args.emulate else 1.0)
    bus_config = busargs.bus_config(args, default="virtual:rig-calibrate" if args.emulate else "virtual:rig")
    if args.emulate and bus_config.interface != "virtual":
        raise CliError(f"--emulate: the emulated car runs in this process on a virtual bus, got --bus {bus_config.name}")
    print(f"rig calibrate imu: listening {args.seconds:g} s to the car on {bus_config.name}"
          + (" (emulated)" if args.emulate else "") + ": keep it still on a level floor", flush=True)
    try:
        if args.emulate:
            from rig.hil import harness
            with harness.emulated_car(car, bus_config, scale):
                bus = bus_config.open()
                try:
                    frames = cal.imu_frames_from_bus(bus, car, args.seconds, scale)
                finally:
                    bus.shutdown()
        else:
            bus = bus_config.open()
            try:
                frames = cal.imu_frames_from_bus(bus, car, args.seconds, scale)
            finally:
                bus.shutdown()
    except BusOpenError as exc:
        raise CliError(str(exc)) from None
    source = f"bus {bus_config.name}" + (" (emulated car)" if args.emulate else "")
    return cal.imu_calibration(frames, car, source), source, None


def main(args: argparse.Namespace) -> int:
    from rig.hil import calibrate as cal
    car = sim_cmd.load_car(args.car)
    out = output_file(args.out, "--out")
    if Path(args.car).exists() and Path(args.car).resolve() == Path(out).resolve() and not args.force:
        raise CliError(f"--out {out}: the car file itself (pass --force to overwrite it)")
    sha: str | None
    try:
        if args.what == "brakes":
            result = cal.brake_calibration(args.measurements, car, args.tolerance)
            source, sha = str(args.measurements), cal.file_sha256(args.measurements)
        elif args.what == "steering":
            result = cal.steering_calibration(args.measurements, car)
            source, sha = str(args.measurements), cal.file_sha256(args.measurements)
        else:
            result, source, sha = _imu(args, car)
        record = cal.write_calibrated(car, args.car, result, Path(out), args.force, source, sha)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    print(f"rig calibrate {args.what}: {result.method}")
    for section, keys in result.updates.items():
        print(f"[{section}]")
        for key, value in keys.items():
            print(f"{key} = {_show(value)}")
    for note in result.notes:
        print(f"  note: {note}")
    if args.what == "imu":
        s = result.summary
        print(f"  {s['samples']} samples, |g| {s['gravity_norm_mps2']:.3f} m/s^2, gyro rms {s['gyro_rms_radps']:.4f} "
              f"rad/s; gravity {math.degrees(s['gravity_off_z_before_rad']):.2f} deg off z with the car file's "
              f"mounting, {math.degrees(s['gravity_off_z_after_rad']):.2f} with these (yaw kept: rig check's tilt "
              f"and turn steps see it)")
    print(f"car file: {out}  record: {record}")
    print(f"  then: rig check --car {out}")
    return 0


def _show(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:.6g}" for v in value) + "]"
    return f"{value:.6g}"
