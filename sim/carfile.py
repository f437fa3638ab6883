"""A commented car file: every parameter with its meaning, unit, sign and how it is measured, valued from a
preset, so the template loads as it is and a person edits the numbers they measured (docs/car-file.md).

    text = template("scale10")        # TOML text; sim.params_from_dict(tomllib.loads(text)) == the preset

The comments come from the parameter classes' own doc strings (sim.params), the units from the names
(`_kg`, `_m`, `_Nm_per_rad`, ...), the measurement hints from HOW below.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from . import params as P

SIGN = {"positive": "> 0", "nonneg": ">= 0", "any": "any sign"}

# how each parameter is measured on a 1/10 car (docs/car-file.md has the procedures)
HOW = {
    "mass.total_kg": "four scales, one under each wheel: the sum",
    "mass.sprung_kg": "total less the unsprung masses",
    "mass.unsprung_front_kg": "weigh a front wheel, hub, upright and half of each link, x 2",
    "mass.unsprung_rear_kg": "as the front",
    "geometry.cg_to_front_axle_m": "wheelbase x rear-axle load / total (rig car cg-height)",
    "geometry.cg_to_rear_axle_m": "wheelbase - cg_to_front_axle_m",
    "geometry.track_front_m": "ruler between the tyres' centre lines",
    "geometry.track_rear_m": "ruler between the tyres' centre lines",
    "geometry.cg_height_m": "rear axle lift on the scales, suspension locked (rig car cg-height)",
    "geometry.sprung_cg_height_m": "from cg_height_m and the unsprung masses at wheel-centre height",
    "geometry.roll_axis_height_front_m": "roll centre of the front linkage, from a drawing or a photo",
    "geometry.roll_axis_height_rear_m": "as the front",
    "geometry.unsprung_cg_height_front_m": "about the wheel radius",
    "geometry.unsprung_cg_height_rear_m": "about the wheel radius",
    "inertia.roll_sprung_kgm2": "bifilar/trifilar pendulum, car nose up (rig car inertia), less the unsprung part",
    "inertia.yaw_kgm2": "bifilar/trifilar pendulum, car level (rig car inertia)",
    "suspension.roll_stiffness_front_Nm_per_rad": "free roll decay (rig car roll-decay), split by spring rates",
    "suspension.roll_damping_front_Nms_per_rad": "free roll decay (rig car roll-decay)",
    "wheel.radius_m": "roll the car 10 wheel turns, distance / (20 pi)",
    "wheel.inertia_kgm2": "spin-down or a bifilar pendulum of one wheel",
    "inertia.roll_yaw_product_kgm2": "0 for a car symmetric enough; else a pendulum about a tilted axis",
    "suspension.roll_stiffness_rear_Nm_per_rad": "as the front",
    "suspension.roll_damping_rear_Nms_per_rad": "as the front",
    "wheel.rolling_resistance": "coast-down from a push on the test floor: deceleration / g",
    "wheel.brake_sign_rate_radps": "a model constant: keep the preset's",
    "tire.mu": "pull the car sideways on the test floor with a spring scale: force / weight",
    "tire.cornering_stiffness_front_N_per_rad": "steady circles (rig sim/identify on logged runs) or a tyre rig",
    "tire.cornering_stiffness_rear_N_per_rad": "as the front",
    "tire.longitudinal_stiffness_front_N": "braking runs with wheel speeds and IMU (rig identify)",
    "tire.longitudinal_stiffness_rear_N": "as the front",
    "tire.load_sensitivity": "tyre rig at two loads; keep the preset's without one",
    "tire.friction_speed_decay_s_per_m": "0 unless measured",
    "tire.slip_speed_floor_mps": "a model constant: keep the preset's",
    "brake.rate_limit_Nm_per_s": "bench: the torque's steepest slope after a full-duty step",
    "brake.torque_max_rear_Nm": "as the front",
    "brake.delay_s": "bench: command to the first torque rise",
    "brake.pwm_torque_fraction_points": "bench: torque at each duty / torque at full duty (rig calibrate brakes)",
    "steering.ratio": "the full-scale car's handwheel ratio the maneuvers are scaled from (not a servo property)",
    "steering.servo_road_wheel_angle_points_rad": "bench: command sweep, road-wheel angle at each (rig calibrate steering)",
    "esc.max_brake_accel_mps2": "full reverse throttle from a steady speed: the IMU's a_x",
    "esc.throttle_points": "throttle steps on the floor, steady acceleration at each",
    "esc.accel_fraction_points": "acceleration at each throttle / at full throttle",
    "imu.offset_y_m": "as offset_x_m, > 0 left",
    "imu.offset_z_m": "as offset_x_m, > 0 up (cg_height_m less the board's height)",
    "imu.mount_pitch_rad": "as mount_roll_rad",
    "imu.mount_yaw_rad": "as mount_roll_rad; tilt_right and turn_left of rig check see a wrong yaw",
    "aero.drag_area_m2": "0 at a 1/10 car's speeds",
    "integration.max_step_s": "a model constant: the preset's, or smaller",
    "brake.time_constant_s": "bench: step the duty, 63 % of the final torque",
    "brake.torque_max_front_Nm": "bench: torque arm and scale at full duty (rig calibrate brakes)",
    "brake.pwm_duty_points": "bench: duty sweep, torque at each duty",
    "steering.max_road_wheel_rad": "bench: full servo command, road-wheel angle by protractor or phone (rig calibrate steering)",
    "steering.max_rate_radps": "bench: command a step, time the road wheel from lock to lock",
    "steering.servo_command_points": "bench: command sweep, road-wheel angle at each",
    "esc.max_drive_accel_mps2": "full throttle from rest on the floor: the IMU's a_x",
    "imu.offset_x_m": "ruler from the CG mark to the board's marked sensor origin",
    "imu.mount_roll_rad": "still on a level floor: rig calibrate imu; rig check finds a disagreement",
}


def _unit(name: str) -> str:
    for suffix, unit in (("_Nms_per_rad", "N m s/rad"), ("_Nm_per_rad", "N m/rad"), ("_Nm_per_s", "N m/s"),
                         ("_N_per_rad", "N/rad"), ("_kgm2", "kg m^2"), ("_kgpm3", "kg/m^3"), ("_m2", "m^2"),
                         ("_Nm", "N m"), ("_kg", "kg"), ("_mps2", "m/s^2"), ("_mps", "m/s"), ("_radps", "rad/s"),
                         ("_rad", "rad"), ("_s_per_m", "s/m"), ("_s", "s"), ("_m", "m"), ("_N", "N")):
        if name.endswith(suffix):
            return unit
    return "1"


def _value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, float) and math.isfinite(v):
        return repr(v)
    return str(v)


def template(preset: str = "scale10") -> str:
    """The car file text: a preset's values, each with its doc, unit, sign and measurement."""
    car = P.load_preset(preset)
    out = [f"# A car file for the rig, valued from the {preset!r} preset: replace each number with your car's.",
           "# SI units (the unit is in the key's name), ISO 8855 axes and signs: x forward, y left, z up;",
           "# roll > 0 right side down, steering > 0 left. How to measure each: docs/car-file.md.",
           "# Check it loads: rig sim --car THIS_FILE; then bring the car up: rig check --car THIS_FILE.",
           "",
           f"name = {_value('my-car')}",
           f"description = {_value('my 1/10 car, measured YYYY-MM-DD')}", ""]
    for section in dataclasses.fields(car):
        value = getattr(car, section.name)
        if not dataclasses.is_dataclass(value):
            continue
        cls = type(value)
        out.append(f"[{section.name}]")
        if cls.__doc__ and not cls.__doc__.startswith(cls.__name__ + "("):
            out += [f"# {line.strip()}" if line.strip() else "#" for line in cls.__doc__.strip().splitlines()]
        for f in dataclasses.fields(value):
            key = f"{section.name}.{f.name}"
            doc = f.metadata.get("doc", "")
            sign = f.metadata.get("check")
            bits = [doc] if doc else []
            unit = _unit(f.name)
            if unit != "1" or "dim" in f.metadata:
                bits.append(f"[{unit}]")
            if "dim" in f.metadata:
                sign_name = next((k for k in SIGN if sign is not None and _accepts(sign, k)), "any")
                bits.append(SIGN[sign_name])
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                bits.append("required")
            how = HOW.get(key)
            out.append(f"# {'; '.join(bits)}" + (f" -- measure: {how}" if how else ""))
            out.append(f"{f.name} = {_value(getattr(value, f.name))}")
        out.append("")
    return "\n".join(out)


def _accepts(check: Callable[[float], str | None], sign: str) -> bool:
    """Which sign rule a field's check is (sim.params._sign_check): probe it."""
    zero, negative = check(0.0) is None, check(-1.0) is None
    return {"positive": not zero, "nonneg": zero and not negative, "any": negative}[sign]
