"""Calibrations of a real car's actuators and IMU from measurements, written into a copy of its car file.

    brakes    per wheel, the brake torque at each PWM duty: a bench lever and spring scale (torque = force x arm),
              or the car's deceleration on a known floor with one wheel braked (T = m (a - a_coast) R_w)
              -> brake.torque_max_front_Nm / _rear_Nm, pwm_duty_points, pwm_torque_fraction_points and the
              per-wheel pwm_torque_fraction_points_fl ... _rr where a wheel differs from the common map
    steering  the road-wheel angle at each normalised servo command: a protractor (the two front wheels' mean),
              or a steady circle's radius at walking pace (delta = atan(L / R), the kinematic angle)
              -> steering.max_road_wheel_rad, servo_command_points, servo_road_wheel_angle_points_rad
    imu       still readings on a level floor, in the sensor's own axes (a CSV, or listened to over the bus with
              the car DISARMED): the car must be still (rig.control.estimation.check_still's limits), gravity
              gives the board's roll and pitch -> imu.mount_roll_rad, mount_pitch_rad; yaw is not seen by
              gravity and is kept (rig check's tilt and turn steps see it)

`calibrated_car` checks the new car file whole (sim.params.params_from_dict: the maps' shapes, the lock, the
servo's direction) and `write_calibrated` writes it with a record of how it was measured next to it,
`<out stem>.calibration.json` (runformat.jsonio): the previous car file's record carried over and one entry
per calibration (what, method, source and its SHA-256, the measured points, the keys written, notes). The car
file itself takes no extra table: its loader refuses unknown keys, so a car file stays a parameter set.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can
import numpy as np

import sim
from rig.control.estimation import G_MPS2, SensorFrame, StillLimits, check_still
from sim.params import ImuParams
from rollover.csvtable import CsvTable, read_table
from rollover.errors import RunFailed
from rollover.settings import ConfigError

log = logging.getLogger(__name__)

BRAKE_TORQUE_COLUMNS = ("torque_Nm", "force_N", "force_kg", "decel_mps2")
FIRST_SAMPLE_S = 2.0  # how long to wait for the car's first IMU sample (at rate scale 1)
MIN_BUS_SAMPLES = 200  # still samples listened for at least (0.2 s of a real car's 1 kHz IMU)
LOCK_MARGIN = 0.95  # a deceleration within 5 % of the tyre's grip: the wheel may have locked


@dataclass(frozen=True)
class Calibration:
    """One calibration's result: the car-file keys to write ({section: {key: value}}) and how they were found."""

    what: str
    method: str
    updates: dict[str, dict[str, Any]]
    points: list[dict[str, Any]]
    notes: tuple[str, ...] = ()
    summary: dict[str, Any] = field(default_factory=dict)


def read_csv(path: Path) -> CsvTable:
    """A calibration CSV: a header, then one row per reading (rollover.csvtable, the project's one CSV reader)."""
    return read_table(path, what="a CSV file: a header, then one row per reading")


# ---- brakes ----------------------------------------------------------------------------------------------


def brake_torques(path: Path, car: sim.VehicleParams) -> tuple[str, dict[str, dict[float, float]]]:
    """(method, {wheel: {duty: torque N m}}) from a CSV with columns wheel, duty and one of torque_Nm,
    force_N + arm_m, force_kg + arm_m (a spring scale in kg), decel_mps2 (the car's deceleration with that wheel
    braked, duty-0 rows its coast-down). Repeated readings of a wheel and duty are averaged."""
    table = read_csv(path)
    header = table.header
    table.need("wheel", "duty")
    kinds = [c for c in BRAKE_TORQUE_COLUMNS if c in header]
    if len(kinds) != 1:
        raise ConfigError(f"{path}: expected one of the columns {', '.join(BRAKE_TORQUE_COLUMNS)} (with force_N or "
                          f"force_kg also arm_m), got {', '.join(header)}")
    kind = kinds[0]
    if kind in ("force_N", "force_kg"):
        table.need("arm_m")
    readings: dict[str, dict[float, list[float]]] = {}
    coast: list[float] = []
    for row in table.rows:
        wheel = row.cells["wheel"].lower()
        if wheel not in sim.WHEELS:
            raise ConfigError(f"{path}: line {row.line}, column 'wheel': expected one of {', '.join(sim.WHEELS)}, "
                              f"got {row.cells['wheel']!r}")
        duty = table.number(row, "duty", 0.0, 1.0)
        if kind == "torque_Nm":
            torque = table.number(row, "torque_Nm", 0.0, 1e3)
        elif kind == "decel_mps2":
            decel = table.number(row, "decel_mps2", 0.0, 50.0)
            if duty == 0.0:
                coast.append(decel)
                continue
            torque = decel  # turned into a torque below, once the coast-down is known
        else:
            force = table.number(row, kind, 0.0, 1e4) * (G_MPS2 if kind == "force_kg" else 1.0)
            torque = force * table.number(row, "arm_m", 1e-3, 10.0)
        readings.setdefault(wheel, {}).setdefault(duty, []).append(torque)
    torques = {w: {d: float(np.mean(v)) for d, v in sorted(by.items())} for w, by in readings.items()}
    if kind != "decel_mps2":
        return ("bench lever and spring scale" if kind != "torque_Nm" else "bench torque"), torques
    if not coast:
        raise ConfigError(f"{path}: decel_mps2 needs duty-0 rows (the coast-down from the same speed: rolling "
                          f"resistance and the ESC's drag), got none")
    a0 = float(np.mean(coast))
    m, r_w = car.mass.total_kg, car.wheel.radius_m
    grip = car.tire.mu * car.static_normal_force_N * r_w
    for w, by in torques.items():
        i = sim.WHEELS.index(w)
        for d, a in by.items():
            torque = m * (a - a0) * r_w
            if torque < 0.0:
                raise ConfigError(f"{path}: wheel {w} at duty {d:g}: deceleration {a:g} m/s^2 below the coast-down's "
                                  f"{a0:g}: expected braking to slow the car more")
            if torque >= LOCK_MARGIN * grip[i]:
                raise ConfigError(f"{path}: wheel {w} at duty {d:g}: {torque:.4g} N m is at the tyre's grip "
                                  f"(mu Fz R_w = {grip[i]:.4g} N m): the wheel locks and the deceleration measures "
                                  f"the floor, not the brake; measure this duty on the bench")
            by[d] = torque
        by[0.0] = 0.0
        torques[w] = dict(sorted(by.items()))
    return f"deceleration on the floor (coast-down {a0:.4g} m/s^2 taken off)", torques


def brake_calibration(path: Path, car: sim.VehicleParams, tolerance: float = 0.02) -> Calibration:
    """The brake maps from per-wheel torques at duties (brake_torques).

    Every wheel needs the same duties, duty 1 among them (0 is added with no torque when not measured). Each
    axle's torque_max is its two wheels' mean at duty 1; each wheel's fractions are its torque over its own at
    duty 1, the common map their median (one odd brake does not move it), and a wheel gets its own map when it is more than `tolerance` of full
    torque off the common one."""
    method, torques = brake_torques(path, car)
    missing = [w for w in sim.WHEELS if w not in torques]
    if missing:
        raise ConfigError(f"{path}: no readings of wheel {missing[0]}; expected all of {', '.join(sim.WHEELS)}")
    for w in sim.WHEELS:
        by = torques[w]
        if by.get(0.0, 0.0) > 1e-3 * max(by.values()):
            raise ConfigError(f"{path}: wheel {w} holds {by[0.0]:g} N m at duty 0: expected none (a brake that "
                              f"drags when released)")
        by.setdefault(0.0, 0.0)
        torques[w] = dict(sorted(by.items()))
    duties = list(torques["fl"])
    for w in sim.WHEELS:
        if list(torques[w]) != duties:
            raise ConfigError(f"{path}: wheel {w} measured at duties {list(torques[w])}, wheel fl at {duties}: "
                              f"expected the same duties for every wheel (one map's points)")
    if duties[-1] != 1.0:
        raise ConfigError(f"{path}: no reading at duty 1 (full duty): expected one per wheel, it sets torque_max")
    full = {w: torques[w][1.0] for w in sim.WHEELS}
    fractions = {}
    for w in sim.WHEELS:
        if full[w] <= 0.0:
            raise ConfigError(f"{path}: wheel {w} holds no torque at duty 1: expected a brake that works")
        f = [torques[w][d] / full[w] for d in duties]
        for k in range(1, len(f)):
            if f[k] < f[k - 1]:
                raise ConfigError(f"{path}: wheel {w}'s torque falls from {torques[w][duties[k - 1]]:.4g} N m at duty "
                                  f"{duties[k - 1]:g} to {torques[w][duties[k]]:.4g} at {duties[k]:g}: expected it "
                                  f"not to decrease (measure again)")
        fractions[w] = f
    common = [float(v) for v in np.median([fractions[w] for w in sim.WHEELS], axis=0)]
    common[0], common[-1] = 0.0, 1.0
    front = 0.5 * (full["fl"] + full["fr"])
    rear = 0.5 * (full["rl"] + full["rr"])
    brake: dict[str, Any] = {"torque_max_front_Nm": front, "torque_max_rear_Nm": rear,
                             "pwm_duty_points": duties, "pwm_torque_fraction_points": common}
    own = []
    for w in sim.WHEELS:
        off = max(abs(a - b) for a, b in zip(fractions[w], common))
        brake[f"pwm_torque_fraction_points_{w}"] = [float(v) for v in fractions[w]] if off > tolerance else []
        if off > tolerance:
            own.append(w)
    notes = []
    for axle, (a, b) in (("front", ("fl", "fr")), ("rear", ("rl", "rr"))):
        mean = 0.5 * (full[a] + full[b])
        if abs(full[a] - full[b]) > tolerance * mean:
            notes.append(f"the {axle} wheels' full-duty torques differ: {a} {full[a]:.4g}, {b} {full[b]:.4g} N m; the "
                         f"car file holds their mean {mean:.4g}")
    points = [{"wheel": w, "duty": d, "torque_Nm": torques[w][d]} for w in sim.WHEELS for d in duties]
    return Calibration("brakes", method, {"brake": brake}, points, tuple(notes),
                       {"own_maps": own, "full_duty_torque_Nm": full})


# ---- steering --------------------------------------------------------------------------------------------


def steering_calibration(path: Path, car: sim.VehicleParams) -> Calibration:
    """The servo map from a CSV: command (-1 full right .. +1 full left) and angle_deg or angle_rad (the road
    wheels' mean, > 0 left), or angle_left_deg and angle_right_deg (each front wheel's), or radius_m (a steady
    circle at walking pace, > 0 a left turn, inf straight: delta = atan(wheelbase / R))."""
    table = read_csv(path)
    header = table.header
    table.need("command")
    if "radius_m" in header:
        method, column = "steady circle at walking pace (delta = atan(L / R))", "radius_m"
    elif "angle_left_deg" in header or "angle_right_deg" in header:
        table.need("angle_left_deg", "angle_right_deg")
        method, column = "protractor, both front wheels", "angle_left_deg"
    elif "angle_deg" in header or "angle_rad" in header:
        method, column = "protractor", "angle_deg" if "angle_deg" in header else "angle_rad"
    else:
        raise ConfigError(f"{path}: expected a column angle_deg, angle_rad, angle_left_deg + angle_right_deg or "
                          f"radius_m beside command, got {', '.join(header)}")
    wheelbase = car.geometry.wheelbase_m
    readings: dict[float, list[float]] = {}
    for row in table.rows:
        command = table.number(row, "command", -1.0, 1.0)
        if column == "radius_m":
            radius = table.number(row, "radius_m", allow_inf=True)
            if abs(radius) < wheelbase:
                raise ConfigError(f"{path}: line {row.line}, column 'radius_m': {radius:g} m is tighter than the "
                                  f"wheelbase {wheelbase:.3g} m: expected a circle's radius in metres")
            angle = math.atan(wheelbase / radius)
        elif column == "angle_left_deg":
            angle = math.radians(0.5 * (table.number(row, "angle_left_deg", -89.0, 89.0)
                                        + table.number(row, "angle_right_deg", -89.0, 89.0)))
        elif column == "angle_deg":
            angle = math.radians(table.number(row, "angle_deg", -89.0, 89.0))
        else:
            angle = table.number(row, "angle_rad", -1.55, 1.55)
        readings.setdefault(command, []).append(angle)
    commands = sorted(readings)
    angles = [float(np.mean(readings[c])) for c in commands]
    if commands[0] != -1.0 or commands[-1] != 1.0:
        raise ConfigError(f"{path}: commands {commands[0]:g}..{commands[-1]:g}: expected readings at -1 and +1 "
                          f"(the servo's full right and full left: they set the lock)")
    if angles[0] >= 0.0 or angles[-1] <= 0.0:
        raise ConfigError(f"{path}: the road wheels point {math.degrees(angles[0]):+.1f} deg at command -1 and "
                          f"{math.degrees(angles[-1]):+.1f} deg at +1: expected right (< 0) at -1 and left (> 0) at "
                          f"+1; a servo that turns the wrong way is fixed at the firmware, not in the map")
    for k in range(1, len(angles)):
        if angles[k] <= angles[k - 1]:
            raise ConfigError(f"{path}: the angle does not increase from command {commands[k - 1]:g} "
                              f"({math.degrees(angles[k - 1]):+.2f} deg) to {commands[k]:g} "
                              f"({math.degrees(angles[k]):+.2f} deg): expected it to grow with the command")
    lock = max(abs(angles[0]), abs(angles[-1]))
    steering = {"max_road_wheel_rad": lock, "servo_command_points": commands,
                "servo_road_wheel_angle_points_rad": angles}
    notes = []
    if abs(angles[0]) - abs(angles[-1]) > 0.05 * lock or abs(angles[-1]) - abs(angles[0]) > 0.05 * lock:
        notes.append(f"the servo's travel is uneven: {math.degrees(angles[0]):+.1f} deg full right, "
                     f"{math.degrees(angles[-1]):+.1f} deg full left; the lock is the larger")
    points = [{"command": c, "angle_rad": a} for c, a in zip(commands, angles)]
    return Calibration("steering", method, {"steering": steering}, points, tuple(notes), {"lock_rad": lock})


# ---- IMU -------------------------------------------------------------------------------------------------

IMU_COLUMNS = ("gyro_x_radps", "gyro_y_radps", "gyro_z_radps", "accel_x_mps2", "accel_y_mps2", "accel_z_mps2")


def imu_frames_from_csv(path: Path) -> list[SensorFrame]:
    """Still readings in the sensor's own axes (the IMU_GYRO and IMU_ACCEL signals' names as columns)."""
    table = read_csv(path)
    table.need(*IMU_COLUMNS)
    out = []
    for row in table.rows:
        v = [table.number(row, c, -100.0, 100.0) for c in IMU_COLUMNS]
        out.append(SensorFrame(np.array(v[:3]), np.array(v[3:]), np.zeros(4)))
    return out


def imu_frames_from_bus(bus: can.BusABC, car: sim.VehicleParams, seconds: float, rate_scale: float = 1.0) -> list[SensorFrame]:
    """Listen `seconds` to a DISARMED car (nothing is sent) and keep every IMU sample in the sensor's own axes;
    the time counts from the first sample (waited for up to FIRST_SAMPLE_S / rate_scale: the receive checks
    take a few frames to trust a sender), and goes on up to 3 x `seconds` longer for MIN_BUS_SAMPLES."""
    from rig.hil.check import Monitor
    unmounted = replace(car, imu=ImuParams())  # no mounting applied: the samples stay in the sensor's axes
    monitor = Monitor(bus, unmounted, rate_scale=rate_scale)
    frames: list[SensorFrame] = []
    monitor.on_sample = lambda s: frames.append(s.frame)
    monitor.listen(FIRST_SAMPLE_S / rate_scale, until=lambda: bool(frames))
    if not frames:
        raise RunFailed(f"no IMU samples within {FIRST_SAMPLE_S / rate_scale:g} s: no car sending IMU_ACCEL, "
                          f"IMU_GYRO and WHEEL_SPEED on the bus")
    frames.clear()
    monitor.listen(seconds)
    if len(frames) < MIN_BUS_SAMPLES:  # a car (or an emulated one on a busy machine) behind its rate: wait on
        monitor.listen(3.0 * seconds, until=lambda: len(frames) >= MIN_BUS_SAMPLES)  # the samples, not the time
    return frames


def imu_calibration(frames: list[SensorFrame], car: sim.VehicleParams, source: str,
                    limits: StillLimits | None = None) -> Calibration:
    """The board's roll and pitch from gravity in still readings (sensor axes), the car on a level floor.

    Gravity in the sensor's axes is R^T (0, 0, g) for R = Rz(yaw) Ry(pitch) Rx(roll) (sim.ImuParams):
    (-g sin pitch, g cos pitch sin roll, g cos pitch cos roll), so roll = atan2(a_y, a_z) and
    pitch = atan2(-a_x, hypot(a_y, a_z)); yaw turns nothing about gravity and is kept. A moving car is refused
    (check_still's gyro and |a| - g limits); how far the car file's present mounting put gravity from the body's
    z axis goes into the record (check_still refuses more than 5 deg at rig check and at every run)."""
    limits = limits or StillLimits()
    if len(frames) < 10:
        raise ConfigError(f"{source}: {len(frames)} IMU samples: expected at least 10 still readings")
    accel = np.mean([f.accel_mps2 for f in frames], axis=0)
    gyro = np.mean([f.gyro_radps for f in frames], axis=0)
    roll = math.atan2(accel[1], accel[2])
    pitch = math.atan2(-accel[0], math.hypot(accel[1], accel[2]))
    new = ImuParams(**{**{k: getattr(car.imu, k) for k in ("offset_x_m", "offset_y_m", "offset_z_m",
                                                              "mount_yaw_rad")},
                           "mount_roll_rad": roll, "mount_pitch_rad": pitch})

    def body(imu: ImuParams) -> list[SensorFrame]:
        r = imu.body_from_sensor
        return [SensorFrame(r @ f.gyro_radps, r @ f.accel_mps2, f.wheel_speed_radps) for f in frames]
    before = check_still(body(car.imu), limits)
    after = check_still(body(new), limits)
    moving = [p for p in after.problems if "moving" in p]
    if moving:
        raise ConfigError(f"{source}: {moving[0]}: calibrate the IMU with the car still on a level floor")
    notes = []
    if not before.ok:
        notes.append(f"the car file's mounting (roll {car.imu.mount_roll_rad:.4g}, pitch {car.imu.mount_pitch_rad:.4g} "
                     f"rad) put gravity {math.degrees(before.gravity_error_rad):.1f} deg off the body's z axis: "
                     f"rig check and every run's IMU calibration refuse it")
    summary = {"samples": len(frames), "gravity_norm_mps2": float(np.linalg.norm(accel)),
               "gyro_bias_radps": [float(v) for v in gyro], "gyro_rms_radps": after.gyro_rms_radps,
               "accel_norm_rms_error_mps2": after.accel_norm_rms_error_mps2,
               "gravity_off_z_before_rad": before.gravity_error_rad,
               "gravity_off_z_after_rad": after.gravity_error_rad}
    points = [{"mean_accel_mps2": [float(v) for v in accel], "mean_gyro_radps": [float(v) for v in gyro]}]
    return Calibration("imu", f"still readings on a level floor ({source})",
                       {"imu": {"mount_roll_rad": roll, "mount_pitch_rad": pitch}}, points, tuple(notes), summary)


# ---- the car file and its record -------------------------------------------------------------------------


def calibrated_car(car: sim.VehicleParams, calibration: Calibration, source: str) -> sim.VehicleParams:
    """The car with the calibration's keys, checked whole (one-line errors name the key)."""
    data = sim.params_to_dict(car)
    for section, keys in calibration.updates.items():
        data[section] = {**data.get(section, {}), **keys}
    return sim.params_from_dict(data, f"{source} calibrated ({calibration.what})")


def record_path(car_file: Path) -> Path:
    """The calibration record beside a car file: my_car.toml -> my_car.calibration.json."""
    return car_file.with_name(car_file.stem + ".calibration.json")


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_calibrated(car: sim.VehicleParams, car_source: str, calibration: Calibration, out: Path, force: bool,
                     measured_from: str, measured_sha256: str | None) -> Path:
    """Write the calibrated car file to `out` and its record beside it; never over a file without `force`."""
    from runformat import jsonio
    new = calibrated_car(car, calibration, car_source)
    record = record_path(out)
    for path in (out, record):
        if path.exists() and not force:
            raise ConfigError(f"--out {out}: {path} exists (pass --force to overwrite it)")
    previous = record_path(Path(car_source))
    entries = []
    if car_source.endswith(".toml") and previous.is_file():
        entries = list(jsonio.read(previous).get("calibrations", []))
    when = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    entries.append({"what": calibration.what, "method": calibration.method, "measured_utc": when,
                    "measured_from": measured_from, "measured_sha256": measured_sha256, "car_from": car_source,
                    "written": calibration.updates, "points": calibration.points, "notes": list(calibration.notes),
                    "summary": calibration.summary})
    text = sim.params_to_toml(new)
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write: {exc.strerror or exc}") from None
    jsonio.write_atomic(record, {"car_file": out.name, "car_sha256": hashlib.sha256(text.encode()).hexdigest(),
                                 "calibrations": entries})
    log.info("calibration %s written: %s, record %s", calibration.what, out, record)
    return record
