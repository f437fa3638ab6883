"""Software-in-the-loop: the rollover controller at its own rate around the 8-DOF simulation.

The controller sees only modelled sensors (IMU on the sprung mass and wheel encoders with noise, bias,
quantisation and latency, seeded) and commands PWM duties that the car turns into torque through its
calibration map and the brake actuator model. The plant runs at its own stable step between ticks.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

import sim
from rig.control.config import ControllerConfig, load_config
from rig.control.controller import RolloverController
from rig.estimation import G_MPS2, SensorFrame, calibrate

KPH = 3.6


@dataclass(frozen=True)
class SensorConfig:
    """Sensor imperfections at full (reference-car) scale; `scaled` moves them to another Froude scale."""

    gyro_noise_radps: float = math.radians(0.05)
    gyro_bias_radps: tuple[float, float, float] = (math.radians(0.4), math.radians(-0.3), math.radians(0.25))
    gyro_lsb_radps: float = math.radians(250.0 / 32768.0)
    accel_noise_mps2: float = 0.03
    accel_bias_mps2: tuple[float, float, float] = (0.05, -0.08, 0.06)
    accel_lsb_mps2: float = 8.0 * G_MPS2 / 32768.0
    wheel_noise_radps: float = 0.02
    wheel_lsb_radps: float = 0.01
    imu_latency_s: float = 0.002
    wheel_latency_s: float = 0.005
    calibration_s: float = 1.0

    def scaled(self, length_ratio: float) -> "SensorConfig":
        """The Froude-similar sensors: times x sqrt(lambda_L), angular rates / sqrt, accelerations kept."""
        t = math.sqrt(length_ratio)
        return SensorConfig(
            gyro_noise_radps=self.gyro_noise_radps / t,
            gyro_bias_radps=tuple(b / t for b in self.gyro_bias_radps),
            gyro_lsb_radps=self.gyro_lsb_radps / t,
            accel_noise_mps2=self.accel_noise_mps2, accel_bias_mps2=self.accel_bias_mps2,
            accel_lsb_mps2=self.accel_lsb_mps2,
            wheel_noise_radps=self.wheel_noise_radps / t, wheel_lsb_radps=self.wheel_lsb_radps / t,
            imu_latency_s=self.imu_latency_s * t, wheel_latency_s=self.wheel_latency_s * t,
            calibration_s=self.calibration_s * t,
        )

    @classmethod
    def for_car(cls, params) -> "SensorConfig":
        """The reference sensors moved to the car's declared scale."""
        return cls().scaled(params.scale.length_ratio)


def _quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    return np.round(x / lsb) * lsb


class SensorModel:
    """Turns model outputs into the delayed, noisy, biased, quantised frames the car's sensors give."""

    def __init__(self, config: SensorConfig, period_s: float, seed: int = 0) -> None:
        self.config = config
        self.rng = np.random.default_rng(seed)
        self._imu = deque(maxlen=int(round(config.imu_latency_s / period_s)) + 1)
        self._wheel = deque(maxlen=int(round(config.wheel_latency_s / period_s)) + 1)

    @staticmethod
    def ideal_imu(truth) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame gyro and specific force of an IMU on the rolled sprung mass (no imperfections)."""
        s, c = math.sin(truth.roll_rad), math.cos(truth.roll_rad)
        r, ay = truth.yaw_rate_radps, truth.ay_mps2
        gyro = np.array([truth.roll_rate_radps, s * r, c * r])
        accel = np.array([truth.ax_mps2, c * ay + s * G_MPS2, -s * ay + c * G_MPS2])
        return gyro, accel

    def frame(self, truth) -> SensorFrame:
        """Sample the sensors now; returns what arrives at the controller (latency applied)."""
        c, rng = self.config, self.rng
        gyro, accel = self.ideal_imu(truth)
        gyro = _quantise(gyro + np.asarray(c.gyro_bias_radps) + rng.normal(0.0, c.gyro_noise_radps, 3),
                         c.gyro_lsb_radps)
        accel = _quantise(accel + np.asarray(c.accel_bias_mps2) + rng.normal(0.0, c.accel_noise_mps2, 3),
                          c.accel_lsb_mps2)
        wheel = _quantise(np.asarray(truth.wheel_speed_radps) + rng.normal(0.0, c.wheel_noise_radps, 4),
                          c.wheel_lsb_radps)
        self._imu.append((gyro, accel))
        self._wheel.append(wheel)
        (gyro_d, accel_d), wheel_d = self._imu[0], self._wheel[0]
        return SensorFrame(gyro_radps=gyro_d, accel_mps2=accel_d, wheel_speed_radps=wheel_d)


# Recorded per controller tick: name -> unit. Per-wheel signals are (n, 4) in WHEELS order.
SERIES = {
    "t_s": "s", "steer_rad": "rad", "speed_mps": "m/s", "roll_rad": "rad", "roll_rate_radps": "rad/s",
    "ay_mps2": "m/s^2", "ltr": "1", "x_m": "m", "y_m": "m",
    "roll_est_rad": "rad", "roll_rate_est_radps": "rad/s", "ltr_est": "1", "speed_est_mps": "m/s",
    "request_Nm": "N*m", "brake_command_Nm": "N*m", "brake_duty": "1", "brake_torque_Nm": "N*m",
    "normal_force_N": "N", "slip_ratio": "1", "slip_est": "1",
}


@dataclass(frozen=True)
class SilRun:
    """One closed-loop run: the recorded series and where it stopped."""

    car: str
    maneuver: str
    controller: str
    speed_mps: float
    rate_hz: float
    series: dict[str, np.ndarray]
    two_wheel_lift_time_s: float | None
    params: object = field(repr=False, default=None)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.series[name]

    def metrics(self, baseline: "SilRun | None" = None) -> dict[str, float | bool | None]:
        """Peaks (true model states), speed lost, peak torque; path deviation against a baseline run."""
        s = self.series
        out = {
            "peak_roll_rad": float(np.max(np.abs(s["roll_rad"]))),
            "peak_roll_rate_radps": float(np.max(np.abs(s["roll_rate_radps"]))),
            "peak_abs_ltr": float(np.max(np.abs(s["ltr"]))),
            "peak_ay_mps2": float(np.max(np.abs(s["ay_mps2"]))),
            "speed_lost_mps": float(self.speed_mps - s["speed_mps"][-1]),
            "peak_brake_torque_Nm": float(np.max(s["brake_torque_Nm"])),
            "min_slip_ratio": float(np.min(s["slip_ratio"])),
            "two_wheel_lift": self.two_wheel_lift_time_s is not None,
            "two_wheel_lift_time_s": self.two_wheel_lift_time_s,
            "peak_roll_est_error_rad": float(np.max(np.abs(s["roll_est_rad"] - s["roll_rad"]))),
        }
        out["path_deviation_m"] = path_deviation_m(self, baseline) if baseline is not None else None
        return out


def path_deviation_m(run: SilRun, baseline: SilRun) -> float:
    """Largest distance from the run's path to the baseline's, over the distance the baseline covered."""
    base = np.column_stack([baseline["x_m"], baseline["y_m"]])
    path = np.column_stack([run["x_m"], run["y_m"]])
    covered = np.sum(np.hypot(*np.diff(base, axis=0).T))
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    distance, _ = cKDTree(base).query(path[travelled <= covered])
    return float(np.max(distance))


def run_sil(params, maneuver, controller: str, config: ControllerConfig | None = None,
            sensors: SensorConfig | None = None, seed: int = 0, rate_hz: float | None = None,
            stop_at_two_wheel_lift: bool = True) -> SilRun:
    """Close the named controller around the model for one maneuver; returns the recorded run."""
    config = (config or load_config()).for_car(params)
    rate = float(rate_hz if rate_hz is not None else config.rate_hz)
    period = 1.0 / rate
    substeps = max(1, math.ceil(period / params.integration.max_step_s - 1e-9))
    dt_plant = period / substeps
    model = sim.Model(params)
    actuator = sim.BrakeActuator(params.brake, dt_plant)
    driver = maneuver.driver()
    sensor = SensorModel(sensors or SensorConfig.for_car(params), period, seed)
    ctrl = RolloverController(params, controller, config)

    x = model.initial_state(maneuver.speed_mps)
    inputs = sim.Inputs()
    rolling = model.outputs(x, inputs)
    warmup = [sensor.frame(rolling) for _ in range(max(1, int(round(sensor.config.calibration_s * rate))))]
    ctrl.reset(calibrate(warmup))

    n_ticks = int(math.floor(maneuver.duration_s * rate + 1e-9)) + 1
    rec: dict[str, list] = {name: [] for name in SERIES}
    lift_time = None
    for k in range(n_ticks):
        t = k * period
        y = model.outputs(x, inputs)
        tick = ctrl.step(sensor.frame(y), period)
        _record(rec, t, inputs, y, tick, actuator.torque_Nm)
        lifted = y.wheel_lifted
        if (lifted[0] and lifted[2]) or (lifted[1] and lifted[3]):
            lift_time = t
            if stop_at_two_wheel_lift:
                break
        command = params.brake.duty_to_torque_Nm(tick.command.duty)
        for _ in range(substeps):
            steer, throttle = driver.update(t, model.roll_rate_radps(x), dt_plant)
            drive = model.cruise_torque_Nm(x, maneuver) if throttle else np.zeros(4)
            inputs = sim.Inputs(steer_rad=steer, brake_torque_Nm=actuator.step(command), drive_torque_Nm=drive)
            x = model.step(x, inputs, dt_plant)
            t += dt_plant
    series = {name: np.asarray(values, dtype=float) for name, values in rec.items()}
    return SilRun(car=params.name, maneuver=maneuver.name, controller=controller, speed_mps=maneuver.speed_mps,
                  rate_hz=rate, series=series, two_wheel_lift_time_s=lift_time, params=params)


def _record(rec: dict[str, list], t: float, inputs, y, tick, torque_Nm: np.ndarray) -> None:
    est = tick.estimate
    values = (t, inputs.steer_rad, y.speed_mps, y.roll_rad, y.roll_rate_radps, y.ay_mps2, y.ltr, y.x_m, y.y_m,
              est.roll_rad, est.roll_rate_radps, est.ltr, est.speed_mps,
              tick.request.torque_Nm * tick.request.side, tick.command.torque_Nm, tick.command.duty, torque_Nm,
              y.normal_force_N, y.slip_ratio, est.slip_ratio)
    for name, value in zip(SERIES, values):
        rec[name].append(value)
