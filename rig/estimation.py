"""State estimation from the car's sensors: roll, roll rate, lateral acceleration, speed, slip and LTR.

Works on what an IMU on the sprung mass and four wheel encoders give (noisy, biased, quantised, late),
never on the model's states. Roll fuses the integrated roll-rate gyro (fast) with an accelerometer roll
(slow): the accelerometer's tilt from gravity, less the tilt of the kinematic lateral acceleration u·r. A
PI complementary filter does the fusion and tracks the roll-gyro bias; a level, straight calibration
before the run removes the initial biases. LTR is the spec 5.2 estimate from the car's own parameters plus the roll-inertia term that 5.2 neglects
(from the differentiated roll rate), which the quasi-static form misses by ~0.1 at fishhook peaks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

import sim

G_MPS2 = 9.81
# +1 for left wheels, -1 for right, in WHEELS order: the wheel's centre speed is u - side * r * t / 2.
_SIDE = np.array([1.0, -1.0, 1.0, -1.0])


@dataclass(frozen=True)
class SensorFrame:
    """One sample of the car's sensors: body-frame gyro (rad/s) and specific force (m/s²), wheel speeds (rad/s)."""

    gyro_radps: np.ndarray
    accel_mps2: np.ndarray
    wheel_speed_radps: np.ndarray


@dataclass(frozen=True)
class ImuBias:
    """Constant sensor offsets removed before fusion (body frame)."""

    gyro_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class EstimatorConfig:
    """Filter time constants at the car's own scale (seconds) and the slip denominator floor."""

    roll_fusion_tau_s: float = 10.0
    bias_tau_s: float = 50.0
    accel_filter_tau_s: float = 0.01
    roll_accel_filter_tau_s: float = 0.02
    slip_speed_floor_mps: float = 0.5

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"estimator {name} must be a finite number > 0, got {value!r}")

    def scaled(self, time: float) -> "EstimatorConfig":
        """The same filter at another Froude scale: times × time, speeds × time (both √λ_L)."""
        return EstimatorConfig(**{k: v * time for k, v in self.__dict__.items()})


@dataclass(frozen=True)
class Estimate:
    """What the laws see: ISO signs (roll > 0 right side down, LTR > 0 right wheels loaded)."""

    roll_rad: float
    roll_rate_radps: float
    roll_accel_radps2: float
    yaw_rate_radps: float
    ay_mps2: float
    speed_mps: float
    ltr: float
    slip_ratio: np.ndarray
    gyro_bias_radps: float


def calibrate(frames: list[SensorFrame]) -> ImuBias:
    """IMU offsets from samples taken level and straight (car at rest or rolling straight at constant speed)."""
    if not frames:
        raise ValueError("IMU calibration needs at least one sensor frame")
    gyro = np.mean([f.gyro_radps for f in frames], axis=0)
    accel = np.mean([f.accel_mps2 for f in frames], axis=0) - np.array([0.0, 0.0, G_MPS2])
    return ImuBias(gyro_radps=gyro, accel_mps2=accel)


def roll_inertia_ltr_per_radps2(params) -> float:
    """LTR lost per unit roll acceleration by the quasi-static spec 5.2 estimate fed with CG a_y.

    The exact load transfer is K φ + C p + (m_s h_R + m_u h_u) a_y, and the roll equation turns K φ + C p
    into m_s h (a_y + g φ) - (I_xs + m_s h²) ṗ, with a_y = a_y,cg + (m_s/m) h ṗ: what 5.2 leaves out is
    -(I_xs + m_s h² - (m_s (h + h_R) + m_u h_u) m_s h / m) ṗ, over m g t / 2.
    """
    g, ms, m = params.geometry, params.mass.sprung_kg, params.mass.total_kg
    h, h_r = g.sprung_cg_above_roll_axis_m, g.roll_axis_height_m
    mu_hu = (params.mass.unsprung_front_kg * g.unsprung_cg_height_front_m
             + params.mass.unsprung_rear_kg * g.unsprung_cg_height_rear_m)
    inertia = params.inertia.roll_sprung_kgm2 + ms * h * h - (ms * (h + h_r) + mu_hu) * ms * h / m
    return 2.0 * inertia / (m * G_MPS2 * g.track_mean_m)


@dataclass
class _FilterState:
    roll_rad: float = 0.0
    gyro_bias_radps: float = 0.0
    ay_mps2: float = math.nan
    roll_rate_radps: float = math.nan
    roll_accel_radps2: float = 0.0


class Estimator:
    """Stateful estimator for one car: `update(frame, dt_s) -> Estimate`."""

    def __init__(self, params, config: EstimatorConfig = EstimatorConfig(), bias: ImuBias = ImuBias()) -> None:
        self.params = params
        self.config = config
        self.bias = bias
        self.radius_m = params.wheel.radius_m
        g = params.geometry
        self._half_track_m = 0.5 * np.array([g.track_front_m, g.track_front_m, g.track_rear_m, g.track_rear_m])
        self._ltr_per_roll_accel = roll_inertia_ltr_per_radps2(params)
        self.state = _FilterState()

    def reset(self, bias: ImuBias | None = None) -> None:
        """Start again (optionally with a new calibration)."""
        if bias is not None:
            self.bias = bias
        self.state = _FilterState()

    def wheel_centre_speeds(self, wheel_speed_radps: np.ndarray, yaw_rate_radps: float) -> np.ndarray:
        """Each wheel's speed moved to the CG track by the yaw rate: equal to u for a free-rolling wheel."""
        return self.radius_m * wheel_speed_radps + _SIDE * yaw_rate_radps * self._half_track_m

    def speed_and_slip(self, wheel_speed_radps: np.ndarray, yaw_rate_radps: float) -> tuple[float, np.ndarray]:
        """Vehicle speed from the two fastest wheels (the laws brake at most two) and each wheel's slip ratio."""
        speed = float(np.mean(np.sort(self.wheel_centre_speeds(wheel_speed_radps, yaw_rate_radps))[2:]))
        v_wheel = speed - _SIDE * yaw_rate_radps * self._half_track_m
        v_tread = self.radius_m * wheel_speed_radps
        floor = np.maximum(np.maximum(np.abs(v_wheel), np.abs(v_tread)), self.config.slip_speed_floor_mps)
        return speed, (v_tread - v_wheel) / floor

    def update(self, frame: SensorFrame, dt_s: float) -> Estimate:
        """Fuse one sensor frame taken dt_s after the previous one."""
        cfg, s = self.config, self.state
        gyro = frame.gyro_radps - self.bias.gyro_radps
        fx, fy, fz = frame.accel_mps2 - self.bias.accel_mps2
        sin_r, cos_r = math.sin(s.roll_rad), math.cos(s.roll_rad)
        yaw_rate = sin_r * gyro[1] + cos_r * gyro[2]
        speed, slip = self.speed_and_slip(frame.wheel_speed_radps, yaw_rate)
        roll_acc = math.atan2(fy, fz) - math.atan2(speed * yaw_rate, G_MPS2)
        innovation = roll_acc - s.roll_rad
        roll_rate = gyro[0] - s.gyro_bias_radps
        s.roll_rad += dt_s * (roll_rate + innovation / cfg.roll_fusion_tau_s)
        s.gyro_bias_radps -= dt_s * innovation / (cfg.roll_fusion_tau_s * cfg.bias_tau_s)
        ay = cos_r * fy - sin_r * fz
        if s.ay_mps2 != s.ay_mps2:  # first sample: start the filters on it
            s.ay_mps2, s.roll_rate_radps = ay, roll_rate
        s.ay_mps2 += (ay - s.ay_mps2) * dt_s / (cfg.accel_filter_tau_s + dt_s)
        raw_accel = (roll_rate - s.roll_rate_radps) / dt_s
        s.roll_rate_radps = roll_rate
        s.roll_accel_radps2 += (raw_accel - s.roll_accel_radps2) * dt_s / (cfg.roll_accel_filter_tau_s + dt_s)
        ltr = float(sim.ltr_estimate(self.params, s.ay_mps2, s.roll_rad)) \
            - self._ltr_per_roll_accel * s.roll_accel_radps2
        return Estimate(roll_rad=s.roll_rad, roll_rate_radps=roll_rate, roll_accel_radps2=s.roll_accel_radps2,
                        yaw_rate_radps=yaw_rate,
                        ay_mps2=s.ay_mps2, speed_mps=speed, ltr=ltr, slip_ratio=slip,
                        gyro_bias_radps=s.gyro_bias_radps)
