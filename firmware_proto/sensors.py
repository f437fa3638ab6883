"""The car's sensors: what its IMU, wheel encoders, steering feedback and battery monitor report.

Truth comes from sim.Outputs (or any object with the same fields, one value or one per sample). The
IMU sits at the sprung CG and rolls with the body: it reads specific force (gravity included, z about
+9.81 at rest) and angular rate in body axes, so at roll phi: f = (ax, ay cos phi + g sin phi,
-ay sin phi + g cos phi) and w = (p, r sin phi, r cos phi), where ax, ay are the CG accelerations of
the yaw frame. Each channel group then gets, in this order: latency (the latest truth sampled at or
before latency_s ago), bias, white Gaussian noise from a seeded RNG, and quantisation to the sensor's
own resolution (the DBC adds its own on the bus).

Two paths share that error model: `Sensors` streams (record truth every plant step, read a frame when
it is due: the emulated car, the rig's SIL) and `measure_series` applies a ChannelModel to a whole
recorded series at once (synthetic logs). `SensorConfig.scaled` moves a sensor set to another Froude
scale.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

import sim
from rollover.settings import require

WHEEL_SIGNALS = tuple(f"wheel_speed_{w}_radps" for w in sim.WHEELS)
FRAME_SIGNALS = {
    "IMU_ACCEL": ("accel", ("accel_x_mps2", "accel_y_mps2", "accel_z_mps2")),
    "IMU_GYRO": ("gyro", ("gyro_x_radps", "gyro_y_radps", "gyro_z_radps")),
    "WHEEL_SPEED": ("wheel_speed", WHEEL_SIGNALS),
    "STEER_MEAS": ("steer", ("steer_angle_rad",)),
}
CHANNEL_SIZES = {"accel": 3, "gyro": 3, "wheel_speed": 4, "steer": 1, "battery": 1}
_TIME_TOLERANCE_S = 1e-9  # a sample stamped this close after the cutoff still counts as due


@dataclass(frozen=True)
class ChannelModel:
    """Error model of one sensor group, in the group's SI unit."""

    noise_std: float = 0.0
    bias: tuple[float, ...] = ()  # per axis; empty = none, one value = every axis
    resolution: float = 0.0  # 0 = no quantisation of its own
    latency_s: float = 0.0

    def __post_init__(self):
        require(self.noise_std >= 0, "noise_std", ">= 0", self.noise_std)
        require(self.resolution >= 0, "resolution", ">= 0", self.resolution)
        require(self.latency_s >= 0, "latency_s", ">= 0 s", self.latency_s)

    def bias_vector(self, size: int) -> np.ndarray:
        """The bias of each of `size` axes."""
        bias = np.asarray(self.bias, dtype=float)
        if bias.size not in (0, 1, size):
            raise ValueError(f"bias has {bias.size} values, expected 0, 1 or {size}")
        return np.broadcast_to(bias if bias.size else 0.0, (size,)).copy()

    def scaled(self, value_factor: float, time_factor: float) -> ChannelModel:
        """The same sensor with noise, bias and resolution times value_factor and latency times time_factor."""
        return ChannelModel(noise_std=self.noise_std * value_factor, bias=tuple(b * value_factor for b in self.bias),
                            resolution=self.resolution * value_factor, latency_s=self.latency_s * time_factor)


@dataclass(frozen=True)
class SensorConfig:
    """Error models of the car's sensors; defaults are typical of a MEMS IMU and hall encoders."""

    accel: ChannelModel = ChannelModel(noise_std=0.015, resolution=0.0012, latency_s=0.001)
    gyro: ChannelModel = ChannelModel(noise_std=0.0011, resolution=0.00053, latency_s=0.001)
    wheel_speed: ChannelModel = ChannelModel(noise_std=0.2, resolution=0.1, latency_s=0.0025)
    steer: ChannelModel = ChannelModel(noise_std=0.002, resolution=0.0015)
    battery: ChannelModel = ChannelModel(noise_std=0.01, resolution=0.02)
    battery_V: float = 7.4
    seed: int = 0

    def __post_init__(self):
        require(self.battery_V >= 0, "battery_V", ">= 0 V", self.battery_V)

    @classmethod
    def ideal(cls, battery_V: float = 7.4) -> SensorConfig:
        """Sensors without noise, bias, quantisation or latency."""
        none = ChannelModel()
        return cls(accel=none, gyro=none, wheel_speed=none, steer=none, battery=none, battery_V=battery_V)

    def scaled(self, length_ratio: float) -> SensorConfig:
        """The Froude-similar sensors: latencies x sqrt(lambda_L), angular rates / sqrt, accelerations, angles kept."""
        require(length_ratio > 0, "length_ratio", "> 0", length_ratio)
        t = math.sqrt(length_ratio)
        return replace(self, accel=self.accel.scaled(1.0, t), gyro=self.gyro.scaled(1.0 / t, t),
                       wheel_speed=self.wheel_speed.scaled(1.0 / t, t), steer=self.steer.scaled(1.0, t),
                       battery=self.battery.scaled(1.0, t))


def imu_truth(truth, gravity_mps2: float = sim.G_MPS2) -> tuple[np.ndarray, np.ndarray]:
    """(specific force, angular rate) in body axes of an IMU at the sprung CG: (3,) each, or (n, 3) for series."""
    s, c = np.sin(truth.roll_rad), np.cos(truth.roll_rad)
    ay, r = truth.ay_mps2, truth.yaw_rate_radps
    zero = 0.0 * s  # gives ax and p the shape of the roll series (np.broadcast_to costs 3x more per call)
    accel = np.array([truth.ax_mps2 + zero, ay * c + gravity_mps2 * s, -ay * s + gravity_mps2 * c]).T
    gyro = np.array([truth.roll_rate_radps + zero, r * s, r * c]).T
    return accel, gyro


def _cutoff_s(t_read_s, latency_s: float):
    """Latest sample time a reading at t_read_s may show: latency_s earlier (within the time tolerance)."""
    return np.asarray(t_read_s, dtype=float) - latency_s + _TIME_TOLERANCE_S


def delayed(t_s: np.ndarray, values: np.ndarray, t_read_s: np.ndarray, latency_s: float) -> np.ndarray:
    """Per reading time, the latest of values (sampled at sorted t_s) at least latency_s old (else the first)."""
    idx = np.searchsorted(t_s, _cutoff_s(t_read_s, latency_s), side="right") - 1
    return np.asarray(values)[np.clip(idx, 0, len(t_s) - 1)]


def _corrupt(model: ChannelModel, value: np.ndarray, bias: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Bias, white noise (one draw per value, in order) and quantisation of delayed truth."""
    value = value + bias
    if model.noise_std > 0:
        value = value + rng.normal(0.0, model.noise_std, value.shape)
    if model.resolution > 0:
        value = np.round(value / model.resolution) * model.resolution
    return value


def measure_series(model: ChannelModel, t_s: np.ndarray, truth: np.ndarray, t_read_s: np.ndarray,
                   rng: np.random.Generator) -> np.ndarray:
    """What a sensor reports at each of t_read_s, from truth (n,) or (n, axes) sampled at sorted t_s."""
    truth = np.asarray(truth, dtype=float)
    bias = model.bias_vector(int(np.prod(truth.shape[1:]))).reshape(truth.shape[1:])
    return _corrupt(model, delayed(t_s, truth, t_read_s, model.latency_s), bias, rng)


class _Channel:
    """One sensor group: a delay line of truth values, then bias, noise and quantisation."""

    def __init__(self, model: ChannelModel, size: int, rng: np.random.Generator):
        self.model = model
        self.bias = model.bias_vector(size)
        self.rng = rng
        self.size = size
        self.history: deque[tuple[float, np.ndarray]] = deque()

    def record(self, t_s: float, truth: np.ndarray) -> None:
        self.history.append((t_s, np.asarray(truth, dtype=float).reshape(self.size)))

    def read(self, t_s: float) -> np.ndarray:
        if not self.history:
            raise RuntimeError("sensor read before any truth was recorded")
        cutoff = _cutoff_s(t_s, self.model.latency_s)
        while len(self.history) > 1 and self.history[1][0] <= cutoff:
            self.history.popleft()  # what delayed() would pick, keeping only what later reads can still need
        return _corrupt(self.model, self.history[0][1], self.bias, self.rng)


class Sensors:
    """The car's sensor suite: record truth every plant step, read frame values when a frame is due."""

    def __init__(self, config: SensorConfig = SensorConfig(), gravity_mps2: float = sim.G_MPS2):
        self.config = config
        self.gravity_mps2 = gravity_mps2
        rng = np.random.default_rng(config.seed)
        self.channels = {name: _Channel(getattr(config, name), n, rng) for name, n in CHANNEL_SIZES.items()}

    def record(self, t_s: float, outputs: sim.Outputs, steer_angle_rad: float) -> None:
        """Store the truth at t_s: plant outputs and the servo's actual road-wheel angle."""
        accel, gyro = imu_truth(outputs, self.gravity_mps2)
        ch = self.channels
        ch["accel"].record(t_s, accel)
        ch["gyro"].record(t_s, gyro)
        ch["wheel_speed"].record(t_s, outputs.wheel_speed_radps)
        ch["steer"].record(t_s, np.array([steer_angle_rad]))
        ch["battery"].record(t_s, np.array([self.config.battery_V]))

    def read(self, channel: str, t_s: float) -> np.ndarray:
        """Measured values of one channel group (accel, gyro, wheel_speed, steer, battery) at t_s."""
        if channel not in self.channels:
            raise KeyError(f"{channel} is not a sensor channel; expected one of {sorted(CHANNEL_SIZES)}")
        return self.channels[channel].read(t_s)

    def values(self, frame: str, t_s: float) -> dict[str, float]:
        """Measured signal values of a sensor frame (IMU_ACCEL, IMU_GYRO, WHEEL_SPEED, STEER_MEAS)."""
        try:
            channel, signals = FRAME_SIGNALS[frame]
        except KeyError:
            raise KeyError(f"{frame} is not a sensor frame; expected one of {sorted(FRAME_SIGNALS)}") from None
        return dict(zip(signals, (float(v) for v in self.read(channel, t_s))))

    def battery_V(self, t_s: float) -> float:
        """Measured battery voltage."""
        return float(self.read("battery", t_s)[0])
