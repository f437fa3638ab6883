"""Vehicle parameter sets: frozen dataclasses in SI units, loaded from TOML with validation.

Every numeric field carries its physical dimension (length, mass, time exponents) in its
metadata, so that similitude scaling (sim.similitude) is one generic rule, not a list.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from rollover.settings import ConfigError, from_mapping, load_resource, load_toml

G_MPS2 = 9.81
WHEELS = ("fl", "fr", "rl", "rr")


def _sign_check(sign: str) -> Callable[[float], str | None]:
    """The loader's check of a number field: finite, and positive / not negative / any sign."""
    def check(value: float) -> str | None:
        if not math.isfinite(value):
            return "must be finite"
        if sign == "positive" and value <= 0:
            return "must be positive"
        if sign == "nonneg" and value < 0:
            return "must not be negative"
        return None
    return check


def q(dim: tuple[int | float, int | float, int | float], *, sign: str = "positive",
      default: float | None = None, doc: str = "") -> Any:
    """A physical quantity field with dimension (L, M, T) exponents; sign: positive, nonneg or any."""
    if sign not in ("positive", "nonneg", "any"):
        raise ValueError(f"sign must be positive, nonneg or any, got {sign!r}")
    meta = {"dim": dim, "check": _sign_check(sign), "doc": doc}
    if default is None:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


LENGTH, MASS, TIME = (1, 0, 0), (0, 1, 0), (0, 0, 1)
NONE = (0, 0, 0)
INERTIA = (2, 1, 0)
TORQUE = (2, 1, -2)            # also roll stiffness N·m/rad
ROLL_DAMPING = (2, 1, -1)      # N·m·s/rad
FORCE = (1, 1, -2)             # also cornering / longitudinal stiffness
SPEED = (1, 0, -1)
RATE = (0, 0, -1)
TORQUE_RATE = (2, 1, -3)
INV_SPEED = (-1, 0, 1)
AREA = (2, 0, 0)
DENSITY = (-3, 1, 0)


@dataclass(frozen=True)
class MassParams:
    total_kg: float = q(MASS, doc="total mass m")
    sprung_kg: float = q(MASS, doc="sprung mass m_s")
    unsprung_front_kg: float = q(MASS, doc="unsprung mass of the front axle m_uf")
    unsprung_rear_kg: float = q(MASS, doc="unsprung mass of the rear axle m_ur")


@dataclass(frozen=True)
class GeometryParams:
    cg_to_front_axle_m: float = q(LENGTH, doc="l_f, total CG to front axle")
    cg_to_rear_axle_m: float = q(LENGTH, doc="l_r, total CG to rear axle")
    track_front_m: float = q(LENGTH, doc="front track t_f, between the tyres' contact-patch centres")
    track_rear_m: float = q(LENGTH, doc="rear track t_r, between the tyres' contact-patch centres")
    cg_height_m: float = q(LENGTH, doc="total CG height h_cg")
    sprung_cg_height_m: float = q(LENGTH, doc="sprung CG height above ground h_s")
    roll_axis_height_front_m: float = q(LENGTH, sign="any", doc="front roll centre height h_Rf")
    roll_axis_height_rear_m: float = q(LENGTH, sign="any", doc="rear roll centre height h_Rr")
    unsprung_cg_height_front_m: float = q(LENGTH, doc="CG height of the front axle's unsprung mass h_uf "
                                                      "(about the wheel radius)")
    unsprung_cg_height_rear_m: float = q(LENGTH, doc="CG height of the rear axle's unsprung mass h_ur")
    tire_slip_point_above_roll_axis_m: float = q(
        LENGTH, sign="any", default=0.0,
        doc="z_t, height above the roll axis of the body point whose lateral velocity v - z_t p enters the "
            "slip angles; 0 (the 8-DOF's own kinematics, spec 4.1) unless reproducing CommonRoad's multi-body "
            "model, whose tires see the sprung CG (z_t = h; sim/README.md, 'The roll mode')")

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_axle_m + self.cg_to_rear_axle_m

    @property
    def lf_m(self) -> float:
        return self.cg_to_front_axle_m

    @property
    def lr_m(self) -> float:
        return self.cg_to_rear_axle_m

    @property
    def track_mean_m(self) -> float:
        return 0.5 * (self.track_front_m + self.track_rear_m)

    @property
    def roll_axis_height_m(self) -> float:
        """Roll-axis height at the sprung-CG station, h_R = (h_Rf l_r + h_Rr l_f) / L."""
        return (self.roll_axis_height_front_m * self.lr_m
                + self.roll_axis_height_rear_m * self.lf_m) / self.wheelbase_m

    @property
    def sprung_cg_above_roll_axis_m(self) -> float:
        """h = h_s - h_R, the roll moment arm."""
        return self.sprung_cg_height_m - self.roll_axis_height_m


@dataclass(frozen=True)
class InertiaParams:
    roll_sprung_kgm2: float = q(INERTIA, doc="I_xs, sprung roll inertia about its own CG")
    yaw_kgm2: float = q(INERTIA, doc="I_z, total yaw inertia")
    roll_yaw_product_kgm2: float = q(INERTIA, sign="any", default=0.0, doc="I_xz")


@dataclass(frozen=True)
class SuspensionParams:
    roll_stiffness_front_Nm_per_rad: float = q(TORQUE, doc="K_phi,f: roll moment of the front springs and "
                                                           "anti-roll bar per radian of body roll")
    roll_stiffness_rear_Nm_per_rad: float = q(TORQUE, doc="K_phi,r: the same at the rear")
    roll_damping_front_Nms_per_rad: float = q(ROLL_DAMPING, doc="C_phi,f: roll moment of the front dampers per "
                                                                "rad/s of roll rate")
    roll_damping_rear_Nms_per_rad: float = q(ROLL_DAMPING, doc="C_phi,r: the same at the rear")

    @property
    def roll_stiffness_Nm_per_rad(self) -> float:
        return self.roll_stiffness_front_Nm_per_rad + self.roll_stiffness_rear_Nm_per_rad

    @property
    def roll_damping_Nms_per_rad(self) -> float:
        return self.roll_damping_front_Nms_per_rad + self.roll_damping_rear_Nms_per_rad


@dataclass(frozen=True)
class WheelParams:
    radius_m: float = q(LENGTH, doc="effective rolling radius R_w")
    inertia_kgm2: float = q(INERTIA, doc="spin inertia I_w of one wheel")
    rolling_resistance: float = q(NONE, sign="nonneg", default=0.0, doc="f_rr")
    brake_sign_rate_radps: float = q(RATE, default=1.0,
                                     doc="omega_eps of sgn(omega) ~ tanh(omega/omega_eps), the sign of the "
                                         "brake torque and of the rolling resistance")


@dataclass(frozen=True)
class TireParams:
    mu: float = q(NONE, doc="peak road friction")
    cornering_stiffness_front_N_per_rad: float = q(FORCE, doc="C_alpha per front tire")
    cornering_stiffness_rear_N_per_rad: float = q(FORCE, doc="C_alpha per rear tire")
    longitudinal_stiffness_front_N: float = q(FORCE, doc="C_x per front tire")
    longitudinal_stiffness_rear_N: float = q(FORCE, doc="C_x per rear tire")
    load_sensitivity: float = q(NONE, sign="nonneg", default=0.0,
                                doc="kappa in C(Fz) = C0 (Fz/Fz0)(1 - kappa (Fz/Fz0 - 1)); "
                                    "0 gives stiffness proportional to load")
    friction_speed_decay_s_per_m: float = q(INV_SPEED, sign="nonneg", default=0.0,
                                            doc="epsilon_r in mu = mu0 (1 - epsilon_r V_s)")
    slip_speed_floor_mps: float = q(SPEED, default=0.5,
                                    doc="v_eps, the slip-ratio denominator floor")


@dataclass(frozen=True)
class BrakeParams:
    time_constant_s: float = q(TIME, doc="first-order lag tau_b")
    rate_limit_Nm_per_s: float = q(TORQUE_RATE, doc="fastest change of one wheel's brake torque")
    torque_max_front_Nm: float = q(TORQUE, doc="brake torque of one front wheel at full duty")
    torque_max_rear_Nm: float = q(TORQUE, doc="brake torque of one rear wheel at full duty")
    delay_s: float = q(TIME, sign="nonneg", default=0.0, doc="pure transport delay")
    pwm_duty_points: tuple[float, ...] = field(default=(0.0, 1.0), metadata={
        "doc": "brake PWM duties of the calibration map, increasing from 0 to 1"})
    pwm_torque_fraction_points: tuple[float, ...] = field(default=(0.0, 1.0), metadata={
        "doc": "fraction of the axle's torque_max at each duty, not decreasing from 0 to 1 (a flat start is the "
               "deadband)"})
    # per-wheel maps, on the same duties: a wheel whose brake differs from its axle's (empty: the common map)
    pwm_torque_fraction_points_fl: tuple[float, ...] = field(default=(), metadata={
        "doc": "front left's own torque fractions at pwm_duty_points (empty: pwm_torque_fraction_points)"})
    pwm_torque_fraction_points_fr: tuple[float, ...] = field(default=(), metadata={
        "doc": "front right's own torque fractions (empty: the common map)"})
    pwm_torque_fraction_points_rl: tuple[float, ...] = field(default=(), metadata={
        "doc": "rear left's own torque fractions (empty: the common map)"})
    pwm_torque_fraction_points_rr: tuple[float, ...] = field(default=(), metadata={
        "doc": "rear right's own torque fractions (empty: the common map)"})

    @property
    def torque_max_Nm(self) -> np.ndarray:
        """Per-wheel torque limit in WHEELS order."""
        f, r = self.torque_max_front_Nm, self.torque_max_rear_Nm
        return np.array([f, f, r, r])

    def wheel_fraction_points(self) -> tuple[tuple[float, ...], ...]:
        """Each wheel's torque fractions at pwm_duty_points, in WHEELS order (its own map, else the common one)."""
        own = (self.pwm_torque_fraction_points_fl, self.pwm_torque_fraction_points_fr,
               self.pwm_torque_fraction_points_rl, self.pwm_torque_fraction_points_rr)
        return tuple(tuple(w) if w else tuple(self.pwm_torque_fraction_points) for w in own)

    @property
    def per_wheel_maps(self) -> bool:
        return any((self.pwm_torque_fraction_points_fl, self.pwm_torque_fraction_points_fr,
                    self.pwm_torque_fraction_points_rl, self.pwm_torque_fraction_points_rr))

    def duty_to_torque_Nm(self, duty: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Brake PWM duty (0..1, per wheel) to torque command via the car's calibration map (each wheel's own)."""
        d = np.clip(duty, 0.0, 1.0)
        if not self.per_wheel_maps:
            return np.interp(d, self.pwm_duty_points, self.pwm_torque_fraction_points) * self.torque_max_Nm  # type: ignore[no-any-return]  # np.interp of ArrayLike is Any
        d = np.broadcast_to(np.asarray(d, dtype=float), (4,))
        frac = np.array([np.interp(d[i], self.pwm_duty_points, f) for i, f in enumerate(self.wheel_fraction_points())])
        return frac * self.torque_max_Nm  # type: ignore[no-any-return]  # array of np.interp scalars is Any

    def torque_to_duty(self, torque_Nm: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Inverse of duty_to_torque_Nm: the smallest duty giving the torque (0 for none), wheel by wheel."""
        frac = np.clip(np.asarray(torque_Nm, dtype=float) / self.torque_max_Nm, 0.0, 1.0)
        duty_pts = np.asarray(self.pwm_duty_points)
        out = np.zeros(4)
        for i, points in enumerate(self.wheel_fraction_points()):
            frac_pts = np.asarray(points)
            start = int(np.flatnonzero(frac_pts <= 0.0)[-1])   # end of the deadband
            out[i] = np.interp(frac[i], frac_pts[start:], duty_pts[start:]) if frac[i] > 0.0 else 0.0
        return out


@dataclass(frozen=True)
class SteeringParams:
    ratio: float = q(NONE, doc="handwheel angle / road-wheel angle i_s (a maneuver's handwheel input / i_s is "
                               "what the servo is asked for)")
    max_road_wheel_rad: float = q(NONE, default=0.6, doc="the servo's lock: the largest road-wheel angle, "
                                                         "either side")
    max_rate_radps: float = q(RATE, default=10.0, doc="road-wheel servo rate limit")
    # the servo's calibration: its normalised command (-1 full right .. +1 full left: the PWM pulse 1.0..2.0 ms
    # about 1.5 ms) against the road-wheel angle it holds on the ground (> 0 left, ISO 8855); empty lists:
    # linear, +-1 to +-max_road_wheel_rad
    servo_command_points: tuple[float, ...] = field(default=(), metadata={
        "doc": "normalised servo commands of the calibration map, increasing from -1 to 1"})
    servo_road_wheel_angle_points_rad: tuple[float, ...] = field(default=(), metadata={
        "doc": "road-wheel angle held at each command (> 0 left), increasing, within the lock"})

    def angle_for_command(self, command: float) -> float:
        """The road-wheel angle (rad, > 0 left) the servo holds at a normalised command -1..1."""
        c = min(max(float(command), -1.0), 1.0)
        if not self.servo_command_points:
            return c * self.max_road_wheel_rad
        return float(np.interp(c, self.servo_command_points, self.servo_road_wheel_angle_points_rad))

    def command_for_angle(self, angle_rad: float) -> float:
        """The normalised servo command that holds a road-wheel angle (saturated at the lock)."""
        if not self.servo_command_points:
            return min(max(float(angle_rad) / self.max_road_wheel_rad, -1.0), 1.0)
        angles = self.servo_road_wheel_angle_points_rad
        a = min(max(float(angle_rad), angles[0]), angles[-1])
        return float(np.interp(a, angles, self.servo_command_points))


@dataclass(frozen=True)
class ImuParams:
    """Where the IMU sits on the sprung body and how it is turned (body axes: x forward, y left, z up).

    The offsets put the sensor relative to the total CG (an IMU 3 cm ahead of the CG reads r^2 x 0.03 m/s^2
    of centripetal acceleration at yaw rate r that the CG does not; the rig's estimator takes the lever arm off). The mounting angles turn the sensor's
    axes into the body's, in the order yaw, pitch, roll (z-y-x, intrinsic): a board fitted upside down is
    mount_roll_rad = pi, one turned to face backwards mount_yaw_rad = pi."""

    offset_x_m: float = q(LENGTH, sign="any", default=0.0, doc="IMU ahead of the total CG (> 0 forward)")
    offset_y_m: float = q(LENGTH, sign="any", default=0.0, doc="IMU left of the total CG (> 0 left)")
    offset_z_m: float = q(LENGTH, sign="any", default=0.0, doc="IMU above the total CG (> 0 up)")
    mount_roll_rad: float = q(NONE, sign="any", default=0.0, doc="sensor axes' roll about body x, -pi..pi")
    mount_pitch_rad: float = q(NONE, sign="any", default=0.0, doc="sensor axes' pitch about body y, -pi/2..pi/2")
    mount_yaw_rad: float = q(NONE, sign="any", default=0.0, doc="sensor axes' yaw about body z, -pi..pi")

    @property
    def offset_m(self) -> np.ndarray:
        return np.array([self.offset_x_m, self.offset_y_m, self.offset_z_m])

    @property
    def body_from_sensor(self) -> np.ndarray:
        """The rotation taking a vector in the sensor's axes to the body's: Rz(yaw) Ry(pitch) Rx(roll)."""
        cr, sr = math.cos(self.mount_roll_rad), math.sin(self.mount_roll_rad)
        cp, sp = math.cos(self.mount_pitch_rad), math.sin(self.mount_pitch_rad)
        cy, sy = math.cos(self.mount_yaw_rad), math.sin(self.mount_yaw_rad)
        rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        return rz @ ry @ rx  # type: ignore[no-any-return]  # matmul of float arrays is Any to numpy stubs

    @property
    def aligned(self) -> bool:
        """True when the sensor's axes are the body's (no rotation to apply)."""
        return self.mount_roll_rad == self.mount_pitch_rad == self.mount_yaw_rad == 0.0


@dataclass(frozen=True)
class EscParams:
    """The ESC and motor: throttle (-1..1, DRIVE_CMD.throttle) to longitudinal acceleration of the car.

    The map gives the fraction of max_drive_accel_mps2 (> 0) or of max_brake_accel_mps2 (< 0, the ESC's
    drag brake) at each throttle point; a flat part about 0 is the ESC's deadband."""

    max_drive_accel_mps2: float = q((1, 0, -2), default=3.0, doc="full-throttle acceleration on a level floor")
    max_brake_accel_mps2: float = q((1, 0, -2), default=3.0, doc="full reverse-throttle (drag brake) deceleration")
    throttle_points: tuple[float, ...] = field(default=(-1.0, 0.0, 1.0), metadata={
        "doc": "throttle commands of the map, increasing from -1 to 1"})
    accel_fraction_points: tuple[float, ...] = field(default=(-1.0, 0.0, 1.0), metadata={
        "doc": "fraction of the drive (> 0) or drag-brake (< 0) acceleration at each throttle, not decreasing "
               "from -1 to 1, 0 at throttle 0"})

    def accel_mps2(self, throttle: float) -> float:
        """The acceleration a throttle asks for, through the map (> 0 forward)."""
        frac = float(np.interp(min(max(throttle, -1.0), 1.0), self.throttle_points, self.accel_fraction_points))
        return frac * (self.max_drive_accel_mps2 if frac >= 0 else self.max_brake_accel_mps2)


@dataclass(frozen=True)
class AeroParams:
    drag_area_m2: float = q(AREA, sign="nonneg", default=0.0, doc="C_d A")
    air_density_kgpm3: float = q(DENSITY, default=1.2, doc="rho; Froude-scaled presets carry a scaled density")


@dataclass(frozen=True)
class IntegrationParams:
    max_step_s: float = q(TIME, doc="largest stable RK4 step (spec 1.5)")

    def __post_init__(self) -> None:  # a car file's step that is no step (1e9 s hung `rig sim` and `rig report`)
        lo, hi = MAX_STEP_RANGE_S
        if not lo <= self.max_step_s <= hi:
            raise ConfigError(f"max_step_s: expected [{lo:g}, {hi:g}] s (an RK4 step on the car's roll "
                              f"and tire modes), got {self.max_step_s!r}")


MAX_STEP_RANGE_S = (1e-6, 0.01)


@dataclass(frozen=True)
class ScaleParams:
    """Where this car stands against its full-size target (spec 8.3, 11.1)."""
    reference: str = field(default="self", metadata={"doc": "the preset this car is scaled from, or self"})
    length_ratio: float = q(NONE, default=1.0, doc="lambda_L")
    mass_ratio: float = q(NONE, default=1.0, doc="lambda_m")

    @property
    def time_ratio(self) -> float:
        """Froude time scale sqrt(lambda_L)."""
        return math.sqrt(self.length_ratio)


@dataclass(frozen=True)
class VehicleParams:
    name: str = field(metadata={"doc": "a string naming the car"})
    mass: MassParams
    geometry: GeometryParams
    inertia: InertiaParams
    suspension: SuspensionParams
    wheel: WheelParams
    tire: TireParams
    brake: BrakeParams
    steering: SteeringParams
    integration: IntegrationParams
    aero: AeroParams = AeroParams()
    scale: ScaleParams = ScaleParams()
    imu: ImuParams = ImuParams()
    esc: EscParams = EscParams()
    description: str = ""

    @property
    def ssf(self) -> float:
        """Static stability factor t / (2 h_cg), mean track."""
        return self.geometry.track_mean_m / (2.0 * self.geometry.cg_height_m)

    @property
    def unsprung_kg(self) -> float:
        return self.mass.unsprung_front_kg + self.mass.unsprung_rear_kg

    @property
    def static_normal_force_N(self) -> np.ndarray:
        """Per-wheel static load in WHEELS order."""
        g = self.geometry
        front = self.mass.total_kg * G_MPS2 * g.lr_m / (2 * g.wheelbase_m)
        rear = self.mass.total_kg * G_MPS2 * g.lf_m / (2 * g.wheelbase_m)
        return np.array([front, front, rear, rear])

    @property
    def roll_gradient_rad_per_mps2(self) -> float:
        """Steady roll per unit lateral acceleration, m_s h / (K_phi - m_s g h)."""
        msh = self.mass.sprung_kg * self.geometry.sprung_cg_above_roll_axis_m
        return msh / (self.suspension.roll_stiffness_Nm_per_rad - msh * G_MPS2)

    @property
    def roll_natural_frequency_hz(self) -> float:
        ms, h = self.mass.sprung_kg, self.geometry.sprung_cg_above_roll_axis_m
        k = self.suspension.roll_stiffness_Nm_per_rad - ms * G_MPS2 * h
        return math.sqrt(k / (self.inertia.roll_sprung_kgm2 + ms * h * h)) / (2 * math.pi)

    @property
    def roll_damping_ratio(self) -> float:
        ms, h = self.mass.sprung_kg, self.geometry.sprung_cg_above_roll_axis_m
        k = self.suspension.roll_stiffness_Nm_per_rad - ms * G_MPS2 * h
        return self.suspension.roll_damping_Nms_per_rad / (
            2 * math.sqrt(k * (self.inertia.roll_sprung_kgm2 + ms * h * h)))


def params_from_dict(data: dict[str, Any], source: str = "<dict>") -> VehicleParams:
    """Build and validate a VehicleParams from a TOML-shaped dict."""
    params = from_mapping(VehicleParams, data, source)
    validate(params, source)
    return params


def validate(p: VehicleParams, source: str = "<params>") -> None:
    """Cross-field checks: mass balance, CG heights, SSF, roll stability, brake map."""
    m = p.mass
    parts = m.sprung_kg + m.unsprung_front_kg + m.unsprung_rear_kg
    if abs(parts - m.total_kg) > 1e-3 * m.total_kg:
        raise ConfigError(f"{source}: mass.total_kg = {m.total_kg} but sprung + unsprung = {parts:.6g}")
    g = p.geometry
    if not g.sprung_cg_height_m > g.roll_axis_height_m:
        raise ConfigError(f"{source}: geometry.sprung_cg_height_m must lie above the roll axis "
                          f"({g.sprung_cg_height_m} <= {g.roll_axis_height_m:.4g})")
    # proportions any wheeled vehicle has (passenger cars and the 1/10 car: R_w/L 0.13-0.14, track/L
    # 0.62-0.64): each dimension is only checked positive, so a unit slip (mm for m) or a radius of 1e-300
    # would otherwise pass and give a car whose wheels spin at 1e300 rad/s
    for key, length, lo, hi in (("wheel.radius_m", p.wheel.radius_m, 0.02, 1.0),
                                ("geometry.track_front_m", g.track_front_m, 0.2, 2.0),
                                ("geometry.track_rear_m", g.track_rear_m, 0.2, 2.0)):
        if not lo <= length / g.wheelbase_m <= hi:
            raise ConfigError(f"{source}: {key} / wheelbase = {length / g.wheelbase_m:.3g} ({key} = {length:g}, "
                              f"wheelbase {g.wheelbase_m:.3g} m); expected {lo:g}..{hi:g} (check the lengths' units)")
    if not 0.3 <= p.ssf <= 3.0:
        raise ConfigError(f"{source}: geometry.track / (2 geometry.cg_height_m) gives SSF "
                          f"{p.ssf:.3g}; expected 0.3..3 (check track and CG height units)")
    ms_g_h = m.sprung_kg * G_MPS2 * g.sprung_cg_above_roll_axis_m
    if p.suspension.roll_stiffness_Nm_per_rad <= ms_g_h:
        raise ConfigError(f"{source}: suspension roll stiffness {p.suspension.roll_stiffness_Nm_per_rad:.4g} "
                          f"N·m/rad must exceed m_s g h = {ms_g_h:.4g} (else the body falls over)")
    if not 0 < p.tire.mu <= 3:
        raise ConfigError(f"{source}: tire.mu = {p.tire.mu}; expected 0 < mu <= 3")
    d, f = p.brake.pwm_duty_points, p.brake.pwm_torque_fraction_points
    if len(d) != len(f) or len(d) < 2:
        raise ConfigError(f"{source}: brake.pwm_duty_points and brake.pwm_torque_fraction_points "
                          "must be lists of equal length >= 2")
    if np.any(np.diff(d) <= 0) or d[0] != 0.0 or d[-1] != 1.0:
        raise ConfigError(f"{source}: brake.pwm_duty_points must increase from 0 to 1")
    if np.any(np.diff(f) < 0) or f[0] != 0.0 or f[-1] != 1.0:
        raise ConfigError(f"{source}: brake.pwm_torque_fraction_points must not decrease, from 0 to 1")
    for wheel in WHEELS:
        own = getattr(p.brake, f"pwm_torque_fraction_points_{wheel}")
        if own and (len(own) != len(d) or np.any(np.diff(own) < 0) or own[0] != 0.0 or own[-1] != 1.0):
            raise ConfigError(f"{source}: brake.pwm_torque_fraction_points_{wheel} must have one point per "
                              f"pwm_duty_points ({len(d)}) and not decrease, from 0 to 1; got {list(own)}")
    _validate_maps(p, source)


def _map(source: str, xs_key: str, xs: tuple[float, ...], ys_key: str, ys: tuple[float, ...],
         x_range: tuple[float, float]) -> None:
    """A calibration map: xs increasing from x_range[0] to x_range[1], ys as many and not decreasing."""
    if len(xs) != len(ys) or len(xs) < 2:
        raise ConfigError(f"{source}: {xs_key} and {ys_key} must be lists of equal length >= 2, got "
                          f"{len(xs)} and {len(ys)}")
    if np.any(np.diff(xs) <= 0) or xs[0] != x_range[0] or xs[-1] != x_range[1]:
        raise ConfigError(f"{source}: {xs_key} must increase from {x_range[0]:g} to {x_range[1]:g}, got {list(xs)}")
    if np.any(np.diff(ys) < 0):
        raise ConfigError(f"{source}: {ys_key} must not decrease, got {list(ys)}")


def _validate_maps(p: VehicleParams, source: str) -> None:
    """The steering servo's and the ESC's maps and the IMU's pose."""
    s = p.steering
    if not 0.05 <= s.max_road_wheel_rad <= 1.2:
        raise ConfigError(f"{source}: steering.max_road_wheel_rad = {s.max_road_wheel_rad:g}; expected 0.05..1.2 rad "
                          f"(3..69 deg: a road wheel's lock)")
    if s.servo_command_points or s.servo_road_wheel_angle_points_rad:
        _map(source, "steering.servo_command_points", s.servo_command_points,
             "steering.servo_road_wheel_angle_points_rad", s.servo_road_wheel_angle_points_rad, (-1.0, 1.0))
        angles = s.servo_road_wheel_angle_points_rad
        if max(abs(angles[0]), abs(angles[-1])) > s.max_road_wheel_rad + 1e-9:
            raise ConfigError(f"{source}: steering.servo_road_wheel_angle_points_rad reach "
                              f"{max(abs(angles[0]), abs(angles[-1])):.4g} rad, beyond the lock "
                              f"steering.max_road_wheel_rad = {s.max_road_wheel_rad:g}")
        if not angles[0] < 0.0 < angles[-1]:
            raise ConfigError(f"{source}: steering.servo_road_wheel_angle_points_rad must go from right (< 0) to "
                              f"left (> 0), got {list(angles)} (a servo that turns the wrong way: swap its sign "
                              f"at the firmware, not here)")
    e = p.esc
    _map(source, "esc.throttle_points", e.throttle_points, "esc.accel_fraction_points", e.accel_fraction_points,
         (-1.0, 1.0))
    at_zero = float(np.interp(0.0, e.throttle_points, e.accel_fraction_points))
    if e.accel_fraction_points[0] != -1.0 or e.accel_fraction_points[-1] != 1.0 or at_zero != 0.0:
        raise ConfigError(f"{source}: esc.accel_fraction_points must go from -1 to 1 through 0 at throttle 0, got "
                          f"{list(e.accel_fraction_points)}")
    for key, accel in (("esc.max_drive_accel_mps2", e.max_drive_accel_mps2),
                       ("esc.max_brake_accel_mps2", e.max_brake_accel_mps2)):
        if not accel <= 50.0:
            raise ConfigError(f"{source}: {key} = {accel:g}; expected at most 50 m/s^2 (5 g)")
    i = p.imu
    reach = p.geometry.wheelbase_m
    for key, offset in (("imu.offset_x_m", i.offset_x_m), ("imu.offset_y_m", i.offset_y_m),
                        ("imu.offset_z_m", i.offset_z_m)):
        if abs(offset) > reach:
            raise ConfigError(f"{source}: {key} = {offset:g} m; expected within the wheelbase "
                              f"(+-{reach:.3g} m) of the CG (check the units)")
    for key, angle, limit in (("imu.mount_roll_rad", i.mount_roll_rad, math.pi),
                              ("imu.mount_pitch_rad", i.mount_pitch_rad, math.pi / 2),
                              ("imu.mount_yaw_rad", i.mount_yaw_rad, math.pi)):
        if abs(angle) > limit + 1e-9:
            raise ConfigError(f"{source}: {key} = {angle:g} rad; expected -{limit:.4g}..{limit:.4g} rad "
                              f"(radians, not degrees)")


def load_params(path: str | Path) -> VehicleParams:
    """Load a car from a TOML file."""
    return load_toml(params_from_dict, path, what="car file")


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("sim.presets").iterdir()
                  if p.name.endswith(".toml"))


def load_preset(name: str) -> VehicleParams:
    """Load a shipped car ("suv", "scale10", ...)."""
    if name not in preset_names():
        raise ConfigError(f"unknown car preset {name!r}; expected one of {', '.join(preset_names())}")
    return load_resource(params_from_dict, "sim.presets", f"{name}.toml")


def load_car(spec: str) -> VehicleParams:
    """A preset name or a path to a TOML file (the CLI's --car)."""
    if spec.endswith(".toml") or "/" in spec:
        return load_params(spec)
    return load_preset(spec)


def params_to_dict(p: VehicleParams) -> dict[str, Any]:
    """The TOML-shaped dict of a parameter set (inverse of params_from_dict)."""
    out: dict[str, Any] = {"name": p.name}
    if p.description:
        out["description"] = p.description
    for section in dataclasses.fields(p):
        sec = getattr(p, section.name)
        if dataclasses.is_dataclass(sec):
            out[section.name] = {f.name: (list(v) if isinstance(v := getattr(sec, f.name), tuple) else v)
                                 for f in dataclasses.fields(sec)}
    return out


def params_to_toml(p: VehicleParams) -> str:
    import tomli_w
    return tomli_w.dumps(params_to_dict(p))
