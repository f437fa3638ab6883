"""The car's sensors: what its IMU, wheel encoders, steering feedback and battery monitor report.

Truth comes from sim.Outputs. The IMU sits at the sprung CG and rolls with the body: it reads
specific force (gravity included, z about +9.81 at rest) and angular rate in body axes, so at roll
phi: f = (ax, ay cos phi + g sin phi, -ay sin phi + g cos phi) and w = (p, r sin phi, r cos phi),
where ax, ay are the CG accelerations of the yaw frame. Each channel group then gets, in this
order: latency (the value of latency_s ago), bias, white Gaussian noise from one seeded RNG, and
quantisation to the sensor's own resolution (the DBC adds its own on the bus).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

import sim
from firmware_proto.config import require

WHEEL_SIGNALS = tuple(f"wheel_speed_{w}_radps" for w in sim.WHEELS)
FRAME_SIGNALS = {
    "IMU_ACCEL": ("accel", ("accel_x_mps2", "accel_y_mps2", "accel_z_mps2")),
    "IMU_GYRO": ("gyro", ("gyro_x_radps", "gyro_y_radps", "gyro_z_radps")),
    "WHEEL_SPEED": ("wheel_speed", WHEEL_SIGNALS),
    "STEER_MEAS": ("steer", ("steer_angle_rad",)),
}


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


def imu_truth(outputs: sim.Outputs, gravity_mps2: float = sim.G_MPS2) -> tuple[np.ndarray, np.ndarray]:
    """(specific force, angular rate) in body axes of an IMU at the sprung CG."""
    s, c = math.sin(outputs.roll_rad), math.cos(outputs.roll_rad)
    ay, r = outputs.ay_mps2, outputs.yaw_rate_radps
    accel = np.array([outputs.ax_mps2, ay * c + gravity_mps2 * s, -ay * s + gravity_mps2 * c])
    gyro = np.array([outputs.roll_rate_radps, r * s, r * c])
    return accel, gyro


class _Channel:
    """One sensor group: a delay line of truth values, then bias, noise and quantisation."""

    def __init__(self, model: ChannelModel, size: int, rng: np.random.Generator):
        bias = np.asarray(model.bias, dtype=float)
        if bias.size not in (0, 1, size):
            raise ValueError(f"bias has {bias.size} values, expected 0, 1 or {size}")
        self.model = model
        self.bias = np.broadcast_to(bias if bias.size else 0.0, (size,)).copy()
        self.rng = rng
        self.size = size
        self.history: deque[tuple[float, np.ndarray]] = deque()

    def record(self, t_s: float, truth: np.ndarray) -> None:
        self.history.append((t_s, np.asarray(truth, dtype=float).reshape(self.size)))

    def read(self, t_s: float) -> np.ndarray:
        cutoff = t_s - self.model.latency_s + 1e-9
        while len(self.history) > 1 and self.history[1][0] <= cutoff:
            self.history.popleft()
        if not self.history:
            raise RuntimeError("sensor read before any truth was recorded")
        value = self.history[0][1] + self.bias
        if self.model.noise_std > 0:
            value = value + self.rng.normal(0.0, self.model.noise_std, self.size)
        if self.model.resolution > 0:
            value = np.round(value / self.model.resolution) * self.model.resolution
        return value


class Sensors:
    """The car's sensor suite: record truth every plant step, read frame values when a frame is due."""

    def __init__(self, config: SensorConfig = SensorConfig(), gravity_mps2: float = sim.G_MPS2):
        self.config = config
        self.gravity_mps2 = gravity_mps2
        rng = np.random.default_rng(config.seed)
        sizes = {"accel": 3, "gyro": 3, "wheel_speed": 4, "steer": 1, "battery": 1}
        self.channels = {name: _Channel(getattr(config, name), n, rng) for name, n in sizes.items()}

    def record(self, t_s: float, outputs: sim.Outputs, steer_angle_rad: float) -> None:
        """Store the truth at t_s: plant outputs and the servo's actual road-wheel angle."""
        accel, gyro = imu_truth(outputs, self.gravity_mps2)
        ch = self.channels
        ch["accel"].record(t_s, accel)
        ch["gyro"].record(t_s, gyro)
        ch["wheel_speed"].record(t_s, outputs.wheel_speed_radps)
        ch["steer"].record(t_s, np.array([steer_angle_rad]))
        ch["battery"].record(t_s, np.array([self.config.battery_V]))

    def values(self, frame: str, t_s: float) -> dict[str, float]:
        """Measured signal values of a sensor frame (IMU_ACCEL, IMU_GYRO, WHEEL_SPEED, STEER_MEAS)."""
        try:
            channel, signals = FRAME_SIGNALS[frame]
        except KeyError:
            raise KeyError(f"{frame} is not a sensor frame; expected one of {sorted(FRAME_SIGNALS)}") from None
        return dict(zip(signals, (float(v) for v in self.channels[channel].read(t_s))))

    def battery_V(self, t_s: float) -> float:
        """Measured battery voltage."""
        return float(self.channels["battery"].read(t_s)[0])
