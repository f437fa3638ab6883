"""The car's sensors: what its IMU, wheel encoders, steering feedback and battery monitor report.

Truth comes from sim.Outputs (or any object with the same fields, one value or one per sample). The
IMU sits at the sprung CG and rolls with the body: it reads specific force (gravity included, z about
+9.81 at rest) and angular rate in body axes, so at roll phi: f = (ax, ay cos phi + g sin phi,
-ay sin phi + g cos phi) and w = (p, r sin phi, r cos phi), where ax, ay are the CG accelerations of
the yaw frame. Each channel group then gets, in this order: latency (the latest truth sampled at or
before latency_s ago), bias, white Gaussian noise from a seeded RNG, and quantisation to the sensor's
own resolution (the DBC adds its own on the bus).

`CarFaults` are faults a real car can have (all off by default): an IMU turned about z or mounted away
from the CG, two wheel-speed channels swapped, encoder counts instead of a speed (quantised at low
speed), a battery that sags under load; `Sensors` applies the sensor ones to the truth before the
error model, and firmware_proto.emulator applies the steering and battery ones.

Two paths share that error model: `Sensors` streams (record truth every plant step, read a frame when
it is due: the emulated car, the rig's SIL) and `measure_series` applies a ChannelModel to a whole
recorded series at once (synthetic logs). `SensorConfig.scaled` moves a sensor set to another Froude
scale.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

import sim
from rollover.settings import bounded, check_fields, require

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


@dataclass(frozen=True)
class CarFaults:
    """Faults of the emulated car, the [faults] table of its settings; the defaults are a healthy car.

    imu_yaw_rad          the IMU's axes turned about z from the car's (pi: mounted backwards, so x and y read
                         minus the car's): f_imu = Rz(-psi) f_body, the same for the rates
    imu_offset_m         (x, y, z) of the IMU from the sprung CG in body axes: the accelerometer adds the lever
                         arm's w_dot x r + w x (w x r) (w_dot from successive truth samples); rates unchanged
    wheel_speed_swap     two wheels (fl, fr, rl, rr) whose speed channels are exchanged (a crossed connector)
    steering_sign        -1: the servo turns the other way from its command (a reversed linkage or channel)
    servo_lock_rad       the servo's own travel limit when it is below the car's max_road_wheel_rad (0: none)
    battery_sag_*_V      the pack's drop at full throttle and at all four brakes at full duty (internal
                         resistance times each load's current; they add, linear in throttle and mean duty);
                         the ESC's torque falls with the voltage
    encoder_counts_per_rev, encoder_window_s
                         a wheel-speed sensor that counts edges (0: reports the speed itself): the speed is
                         the counts in the last window x 2 pi / (counts x window), so below one count per
                         window it reads 0 and steps by 2 pi / (counts x window) rad/s
    """

    imu_yaw_rad: float = field(default=0.0, metadata=bounded(-math.pi, math.pi, "rad", "a turn about z"))
    imu_offset_m: tuple[float, ...] = ()
    wheel_speed_swap: tuple[str, ...] = ()
    steering_sign: int = 1
    servo_lock_rad: float = field(default=0.0, metadata=bounded(
        0.0, math.pi / 2, "rad", "a road-wheel lock; 0 = the car's own"))
    battery_sag_full_throttle_V: float = field(default=0.0, metadata=bounded(0.0, 10.0, "V", "a pack's drop"))
    battery_sag_full_brake_V: float = field(default=0.0, metadata=bounded(0.0, 10.0, "V", "a pack's drop"))
    encoder_counts_per_rev: int = field(default=0, metadata=bounded(0, 100_000, "", "edges per wheel turn, 0 = off"))
    encoder_window_s: float = field(default=0.02, metadata=bounded(
        1e-4, 1.0, "s", "the edge-counting window", lo_open=False))

    def __post_init__(self):
        check_fields(self, "faults")
        require(len(self.imu_offset_m) in (0, 3) and all(math.isfinite(v) and abs(v) <= 1.0 for v in self.imu_offset_m),
                "faults.imu_offset_m", "[] or three finite offsets within +-1 m (x, y, z)", list(self.imu_offset_m))
        require(len(self.wheel_speed_swap) in (0, 2) and len(set(self.wheel_speed_swap)) == len(self.wheel_speed_swap)
                and set(self.wheel_speed_swap) <= set(sim.WHEELS), "faults.wheel_speed_swap",
                f"[] or two different wheels of {', '.join(sim.WHEELS)}", list(self.wheel_speed_swap))
        require(self.steering_sign in (1, -1), "faults.steering_sign", "1 or -1", self.steering_sign)

    @property
    def healthy(self) -> bool:
        return self == CarFaults()

    def battery_sag_V(self, throttle: float, brake_duty) -> float:
        """The pack's drop under this load (throttle -1..1, brake duties 0..1)."""
        if self.battery_sag_full_throttle_V == 0.0 and self.battery_sag_full_brake_V == 0.0:
            return 0.0  # a healthy pack: nothing to compute on the car's tick
        duty = float(np.mean(np.clip(np.asarray(brake_duty, dtype=float), 0.0, 1.0)))
        return (self.battery_sag_full_throttle_V * min(abs(float(throttle)), 1.0)
                + self.battery_sag_full_brake_V * duty)


class _FaultedTruth:
    """The sensor faults of CarFaults, applied to each truth sample in time order."""

    def __init__(self, faults: CarFaults):
        self.faults = faults
        c, s = math.cos(faults.imu_yaw_rad), math.sin(faults.imu_yaw_rad)
        self.rotation = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # body -> IMU axes
        self.lever = np.asarray(faults.imu_offset_m, dtype=float) if faults.imu_offset_m else None
        self.swap = [sim.WHEELS.index(w) for w in faults.wheel_speed_swap]
        self.prev: tuple[float, np.ndarray] | None = None          # last (t, body rates) for w_dot
        self.angle_rad = np.zeros(4)                               # encoder: integrated wheel angle
        self.prev_wheel: tuple[float, np.ndarray] | None = None
        self.counts: deque[tuple[float, np.ndarray]] = deque()

    def imu(self, t_s: float, accel: np.ndarray, gyro: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.lever is not None:
            wdot = np.zeros(3)
            if self.prev is not None and t_s > self.prev[0]:
                wdot = (gyro - self.prev[1]) / (t_s - self.prev[0])
            self.prev = (t_s, gyro.copy())
            accel = accel + np.cross(wdot, self.lever) + np.cross(gyro, np.cross(gyro, self.lever))
        if self.faults.imu_yaw_rad != 0.0:
            accel, gyro = self.rotation @ accel, self.rotation @ gyro
        return accel, gyro

    def wheels(self, t_s: float, omega: np.ndarray) -> np.ndarray:
        omega = np.asarray(omega, dtype=float).copy()
        n = self.faults.encoder_counts_per_rev
        if n:
            if self.prev_wheel is not None:
                self.angle_rad += 0.5 * (omega + self.prev_wheel[1]) * (t_s - self.prev_wheel[0])
            self.prev_wheel = (t_s, omega.copy())
            counts = np.floor(self.angle_rad * n / (2 * math.pi))
            self.counts.append((t_s, counts))
            window = self.faults.encoder_window_s
            while len(self.counts) > 1 and self.counts[1][0] <= t_s - window + 1e-12:
                self.counts.popleft()
            t_old, c_old = self.counts[0]
            span = t_s - t_old
            omega = (counts - c_old) * 2 * math.pi / n / span if span > 0 else np.zeros(4)
        if self.swap:
            i, j = self.swap
            omega[[i, j]] = omega[[j, i]]
        return omega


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

    def __init__(self, config: SensorConfig = SensorConfig(), gravity_mps2: float = sim.G_MPS2,
                 faults: CarFaults | None = None):
        self.config = config
        self.gravity_mps2 = gravity_mps2
        rng = np.random.default_rng(config.seed)
        self.channels = {name: _Channel(getattr(config, name), n, rng) for name, n in CHANNEL_SIZES.items()}
        self._faults = _FaultedTruth(faults) if faults is not None and not faults.healthy else None

    def record(self, t_s: float, outputs: sim.Outputs, steer_angle_rad: float, battery_sag_V: float = 0.0) -> None:
        """Store the truth at t_s: plant outputs, the servo's actual road-wheel angle, the pack's drop under
        load (through the car's sensor faults, if any)."""
        accel, gyro = imu_truth(outputs, self.gravity_mps2)
        wheels = outputs.wheel_speed_radps
        if self._faults is not None:
            accel, gyro = self._faults.imu(t_s, accel, gyro)
            wheels = self._faults.wheels(t_s, wheels)
        ch = self.channels
        ch["accel"].record(t_s, accel)
        ch["gyro"].record(t_s, gyro)
        ch["wheel_speed"].record(t_s, wheels)
        ch["steer"].record(t_s, np.array([steer_angle_rad]))
        ch["battery"].record(t_s, np.array([self.config.battery_V - battery_sag_V]))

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
