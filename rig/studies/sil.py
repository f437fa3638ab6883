"""Software-in-the-loop: the rollover controller at its own rate around the 8-DOF simulation.

The controller sees only modelled sensors: the car's sensor model (firmware_proto.sensors: IMU on the
sprung mass and wheel encoders with latency, bias, seeded noise and quantisation) with the reference
sensors of rig.control.sensors, Froude-scaled to the car. It is calibrated on a level, straight warm-up before the
maneuver, and commands PWM duties that the car turns into torque through its calibration map and the
brake actuator model. The plant runs at its own stable step between ticks. rig.studies.sil_batch runs many such
runs in lockstep through compiled kernels and gives the same numbers (tests/rig/studies/test_sil_batch.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

import sim
from firmware_proto.sensors import SensorConfig, Sensors
from rig.control.config import ControllerConfig, load_config
from rig.control.estimation import SensorFrame, calibrate
from rig.control.loading import rollover_controller
from rig.control.sensors import reference_sensors

KPH = 3.6

CALIBRATION_FULL_SCALE_S = 1.0  # level, straight IMU calibration before the maneuver (x sqrt(lambda_L) on the car)


def sense(sensors: Sensors, t_s: float, truth, steer_rad: float = 0.0) -> SensorFrame:
    """Record the truth at t_s and return what the IMU and wheel encoders deliver to the controller then."""
    sensors.record(t_s, truth, steer_rad)
    return SensorFrame(gyro_radps=sensors.read("gyro", t_s), accel_mps2=sensors.read("accel", t_s),
                       wheel_speed_radps=sensors.read("wheel_speed", t_s))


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


def imu_at_cg(params):
    """The car with its IMU at the CG (no lever arm to compensate): what the SIL's sensor model simulates."""
    imu = params.imu
    if imu.offset_x_m == imu.offset_y_m == imu.offset_z_m == 0.0:
        return params
    return replace(params, imu=replace(imu, offset_x_m=0.0, offset_y_m=0.0, offset_z_m=0.0))


def run_sil(params, maneuver, controller, config: ControllerConfig | None = None,
            sensors: SensorConfig | None = None, seed: int = 0, rate_hz: float | None = None,
            stop_at_two_wheel_lift: bool = True) -> SilRun:
    """Close the named controller around the model for one maneuver; returns the recorded run.

    controller: a built-in law's name, a spec or LoadedController of rig.control.loading, or a controller
    object of rig.control.interface. sensors defaults to reference_sensors(params); seed is the sensor-noise seed
    (it replaces sensors.seed).
    """
    config = (config or load_config()).for_car(params)
    rate = float(rate_hz if rate_hz is not None else config.rate_hz)
    period = 1.0 / rate
    substeps = max(1, math.ceil(period / params.integration.max_step_s - 1e-9))
    dt_plant = period / substeps
    model = sim.Model(params)
    actuator = sim.BrakeActuator(params.brake, dt_plant)
    driver = maneuver.driver()
    sensor = Sensors(replace(sensors or reference_sensors(params), seed=seed))
    # the sensor model's IMU sits at the sprung CG: its estimator is told so, whatever the car file's [imu] offset
    ctrl = rollover_controller(imu_at_cg(params), controller, config)

    x = model.initial_state(maneuver.speed_mps)
    inputs = sim.Inputs()
    rolling = model.outputs(x, inputs)
    n_calibration = max(1, int(round(CALIBRATION_FULL_SCALE_S * params.scale.time_ratio * rate)))
    ctrl.reset(calibrate([sense(sensor, (k - n_calibration) * period, rolling) for k in range(n_calibration)]))

    n_ticks = int(math.floor(maneuver.duration_s * rate + 1e-9)) + 1
    rec: dict[str, list] = {name: [] for name in SERIES}
    lift_time = None
    for k in range(n_ticks):
        t = k * period
        y = model.outputs(x, inputs)
        tick = ctrl.step(sense(sensor, t, y, inputs.steer_rad), period)
        if maneuver.brake_program:  # the brake program open loop, as the rig's loop plays it: the law may ask more
            tick = replace(tick, command=replace(tick.command, duty=np.maximum(tick.command.duty,
                                                                                maneuver.brake_duty(t))))
        _record(rec, t, inputs, y, tick, actuator.torque_Nm)
        lifted = y.wheel_lifted
        if (lifted[0] and lifted[2]) or (lifted[1] and lifted[3]):
            if lift_time is None:  # the first tick with two wheels up (a run that goes on may lift again)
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
    return SilRun(car=params.name, maneuver=maneuver.name, controller=ctrl.name, speed_mps=maneuver.speed_mps,
                  rate_hz=rate, series=series, two_wheel_lift_time_s=lift_time, params=params)


def _record(rec: dict[str, list], t: float, inputs, y, tick, torque_Nm: np.ndarray) -> None:
    est = tick.estimate
    values = (t, inputs.steer_rad, y.speed_mps, y.roll_rad, y.roll_rate_radps, y.ay_mps2, y.ltr, y.x_m, y.y_m,
              est.roll_rad, est.roll_rate_radps, est.ltr, est.speed_mps,
              tick.request.torque_Nm * tick.request.side, tick.command.torque_Nm, tick.command.duty, torque_Nm,
              y.normal_force_N, y.slip_ratio, est.slip_ratio)
    for name, value in zip(SERIES, values):
        rec[name].append(value)
