"""The measured channels of a run, on uniform time bases, and the inputs to re-simulate it.

Times are seconds since the maneuver's t = 0 (run.json t0_epoch_s, or what validation.window found in a
bare log; the first frame when none is given).
Each channel is resampled linearly onto a uniform grid at its frame's DBC rate (IMU 1 kHz, wheel
speeds 200 Hz), which removes bus and logging jitter. The IMU reads body axes and rolls with the
body (firmware_proto's CAN contract), so the model's yaw-frame quantities are recovered with the
roll estimate phi: a_y = f_y cos(phi) - f_z sin(phi) and r = w_z cos(phi) + w_y sin(phi). The roll
angle itself is estimated offline from the gyro: its bias is the mean roll rate over the straight
segment before the first steer (the pitch and yaw rates are de-biased the same way, which took a
0.3 % offset out of the yaw rate of the test factory's car), and the de-biased rate is integrated
from zero there; optionally
("fused") a complementary filter pulls the low frequencies towards the accelerometer's
quasi-static roll asin((f_y - u r) / g). The LTR estimate is sim.ltr_estimate of a_y and phi.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from scipy import signal as sps
from scipy.integrate import cumulative_trapezoid

import sim

from .decode import DecodedFrames, DecodedLog
from .inputs import Inputs

WHEEL_CHANNELS = tuple(f"wheel_speed_{w}_radps" for w in sim.WHEELS)
CHANNELS = ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps", *WHEEL_CHANNELS, "ltr_est")
UNITS = {"roll_rad": "rad", "roll_rate_radps": "rad/s", "ay_mps2": "m/s^2", "yaw_rate_radps": "rad/s",
         **{w: "rad/s" for w in WHEEL_CHANNELS}, "ltr_est": "1"}
ROLL_METHODS = ("gyro", "fused")
_IMU = ("IMU_GYRO", "IMU_ACCEL")  # roll, ay, yaw rate and LTR all use both (through the roll estimate)
CHANNEL_FRAMES = {**{c: _IMU for c in ("roll_rad", "roll_rate_radps", "ay_mps2", "yaw_rate_radps", "ltr_est")},
                  **{w: ("WHEEL_SPEED",) for w in WHEEL_CHANNELS}}  # the frames each channel is computed from
STEER_ONSET_RAD = 0.01  # a steer this far from its initial value marks the maneuver's start


class MeasurementError(sim.InputError, ValueError):
    """A log lacks what the analysis needs; the message says what."""


@dataclass(frozen=True)
class Channel:
    """One measured signal on a uniform grid."""

    name: str
    t_s: np.ndarray
    values: np.ndarray
    unit: str
    rate_hz: float
    source: str  # how it was obtained, for the report


@dataclass(frozen=True)
class Measured:
    """All measured channels over the analysis window, with the inputs and how they were derived."""

    channels: Mapping[str, Channel]
    inputs: Inputs
    t_start_s: float
    t_end_s: float
    steer_onset_s: float
    roll_bias_radps: float
    roll_method: str

    def __getitem__(self, name: str) -> Channel:
        return self.channels[name]


def _grid(t_start: float, t_end: float, period_s: float) -> np.ndarray:
    n = int(math.floor((t_end - t_start) / period_s + 1e-9)) + 1
    return t_start + np.arange(n) * period_s


def _frames(decoded: DecodedLog, name: str, min_count: int = 2) -> DecodedFrames:
    if name not in decoded or decoded[name].t_s.size < min_count:
        have = decoded[name].t_s.size if name in decoded else 0
        raise MeasurementError(f"{decoded.log.path}: needs at least {min_count} valid {name} frames, found {have}")
    return decoded[name]


def _nominal_period(frames: DecodedFrames, codec_period_s: float | None) -> float:
    return codec_period_s if codec_period_s else frames.period_s


def steer_onset_s(t_s: np.ndarray, steer_rad: np.ndarray, threshold_rad: float = STEER_ONSET_RAD) -> float:
    """Time the road-wheel angle first leaves its initial value by threshold_rad."""
    ref = np.median(steer_rad[: max(3, min(20, steer_rad.size))])
    moved = np.flatnonzero(np.abs(steer_rad - ref) > threshold_rad)
    if moved.size == 0:
        raise MeasurementError(f"the steering never moves by {threshold_rad} rad: no maneuver to analyse")
    return float(t_s[moved[0]])


def measure(decoded: DecodedLog, params: sim.VehicleParams, periods_s: Mapping[str, float | None], *,
            t0_epoch_s: float | None = None, maneuver_start_s: float | None = None,
            window_s: tuple[float | None, float | None] = (None, None), roll_method: str = "gyro",
            fusion_time_constant_s: float = 1.0, bias_margin_s: float = 0.01) -> Measured:
    """The measured channels and inputs of a decoded log (see the module docstring)."""
    if roll_method not in ROLL_METHODS:
        raise ValueError(f"roll_method {roll_method!r}; expected one of {', '.join(ROLL_METHODS)}")
    accel, gyro = _frames(decoded, "IMU_ACCEL"), _frames(decoded, "IMU_GYRO")
    wheels, steer = _frames(decoded, "WHEEL_SPEED"), _frames(decoded, "STEER_MEAS")
    t0 = float(t0_epoch_s) if t0_epoch_s is not None else float(decoded.log.t_range_s[0])

    steer_t = steer.t_s - t0
    steer_rad = steer["steer_angle_rad"]
    onset = float(maneuver_start_s) if maneuver_start_s is not None else steer_onset_s(steer_t, steer_rad)
    first = max(accel.t_s[0], gyro.t_s[0], wheels.t_s[0], steer.t_s[0]) - t0
    last = min(accel.t_s[-1], gyro.t_s[-1], wheels.t_s[-1], steer.t_s[-1]) - t0
    t_start = max(first, window_s[0] if window_s[0] is not None else 0.0)
    t_end = min(last, window_s[1]) if window_s[1] is not None else last
    if not t_end > onset > t_start:
        raise MeasurementError(f"analysis window {t_start:.3f}..{t_end:.3f} s must contain the first steer at "
                               f"{onset:.3f} s with a straight segment before it")

    imu_period = _nominal_period(gyro, periods_s.get("IMU_GYRO"))
    t_imu = _grid(t_start, t_end, imu_period)
    g = {k: np.interp(t_imu, gyro.t_s - t0, gyro[f"gyro_{k}_radps"]) for k in "xyz"}
    f = {k: np.interp(t_imu, accel.t_s - t0, accel[f"accel_{k}_mps2"]) for k in "xyz"}

    straight = t_imu < onset - bias_margin_s
    if straight.sum() < 5:
        raise MeasurementError(f"only {int(straight.sum())} IMU samples before the first steer at {onset:.3f} s; "
                               "the roll-rate bias needs a straight segment of at least 5 samples")
    bias = float(np.mean(g["x"][straight]))
    roll_rate = g["x"] - bias
    for k in "yz":  # pitch and yaw rate are zero on the straight too: their offsets would bias the yaw rate
        g[k] = g[k] - float(np.mean(g[k][straight]))
    roll = cumulative_trapezoid(roll_rate, t_imu, initial=0.0)

    wheel_period = _nominal_period(wheels, periods_s.get("WHEEL_SPEED"))
    t_wheel = _grid(t_start, t_end, wheel_period)
    wheel = {w: np.interp(t_wheel, wheels.t_s - t0, wheels[w]) for w in WHEEL_CHANNELS}
    speed_imu = np.interp(t_imu, t_wheel, np.mean([wheel[w] for w in WHEEL_CHANNELS], axis=0)) * params.wheel.radius_m
    if roll_method == "fused":
        roll = _fuse_roll(roll, f["y"], g["z"], speed_imu, imu_period, fusion_time_constant_s)

    c, s = np.cos(roll), np.sin(roll)
    ay = f["y"] * c - f["z"] * s
    yaw_rate = g["z"] * c + g["y"] * s
    ltr = sim.ltr_estimate(params, ay, roll)

    imu_rate = 1.0 / imu_period
    roll_src = ("gyro x integrated, bias from the straight segment" if roll_method == "gyro"
                else f"gyro x integrated, complementary fusion with the accelerometer (tau {fusion_time_constant_s:g} s)")
    chans = {
        "roll_rad": Channel("roll_rad", t_imu, roll, "rad", imu_rate, roll_src),
        "roll_rate_radps": Channel("roll_rate_radps", t_imu, roll_rate, "rad/s", imu_rate, "IMU_GYRO gyro_x, de-biased"),
        "ay_mps2": Channel("ay_mps2", t_imu, ay, "m/s^2", imu_rate, "IMU_ACCEL f_y cos(phi) - f_z sin(phi)"),
        "yaw_rate_radps": Channel("yaw_rate_radps", t_imu, yaw_rate, "rad/s", imu_rate,
                                  "IMU_GYRO w_z cos(phi) + w_y sin(phi), de-biased on the straight"),
        **{w: Channel(w, t_wheel, wheel[w], "rad/s", 1.0 / wheel_period, f"WHEEL_SPEED {w}") for w in WHEEL_CHANNELS},
        "ltr_est": Channel("ltr_est", t_imu, ltr, "1", imu_rate, "sim.ltr_estimate(a_y, phi)"),
    }
    head = t_wheel <= t_start + 0.05
    speed0 = float(np.mean([wheel[w][head] for w in WHEEL_CHANNELS])) * params.wheel.radius_m
    if not speed0 > 0.0:
        raise MeasurementError(f"{decoded.log.path}: entry speed {speed0:.3f} m/s at the window's start "
                               f"{t_start:.3f} s: the car is not moving there; expected a window that starts "
                               f"on the straight at the entry speed (--window T0:T1)")
    return Measured(MappingProxyType(chans), _inputs(decoded, params, t0, steer_t, steer_rad, speed0),
                    float(t_start), float(t_end), onset, bias, roll_method)


def _inputs(decoded: DecodedLog, params: sim.VehicleParams, t0: float, steer_t, steer_rad, speed0) -> Inputs:
    """Steer as measured; brake duty as commanded (BRAKE_CMD), zero where the log has none."""
    if "BRAKE_CMD" in decoded and decoded["BRAKE_CMD"].t_s.size:
        brake = decoded["BRAKE_CMD"]
        brake_t = brake.t_s - t0
        duty = np.stack([brake[f"brake_duty_{w}"] for w in sim.WHEELS], axis=1)
    else:
        brake_t = np.array([steer_t[0], steer_t[-1]])
        duty = np.zeros((2, 4))
    torque = params.brake.duty_to_torque_Nm(duty)
    return Inputs(steer_t, steer_rad, brake_t, duty, torque, speed0)


def _fuse_roll(roll_gyro, f_y, w_z, speed_mps, period_s, tau_s):
    """Complementary fusion: high-passed gyro roll plus low-passed accelerometer roll, zero-phase."""
    ay_kinematic = speed_mps * w_z
    roll_acc = np.arcsin(np.clip((f_y - ay_kinematic) / sim.G_MPS2, -1.0, 1.0))
    b, a = sps.butter(1, 1.0 / (2 * math.pi * tau_s), fs=1.0 / period_s)
    low_acc = sps.filtfilt(b, a, roll_acc)
    low_gyro = sps.filtfilt(b, a, roll_gyro)
    return roll_gyro - low_gyro + low_acc
