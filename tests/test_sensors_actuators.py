"""The car's sensor error models and its actuators (brake map, servo, drive)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import sim
from firmware_proto.actuators import Brakes, Drive, SteeringServo
from firmware_proto.config import ConfigError
from firmware_proto.sensors import ChannelModel, SensorConfig, Sensors, imu_truth

PARAMS = sim.load_preset("scale10")
MODEL = sim.Model(PARAMS)


def outputs_at(speed_mps=0.0):
    return MODEL.outputs(MODEL.initial_state(speed_mps))


def test_imu_at_rest_reads_gravity_up():
    accel, gyro = imu_truth(outputs_at())
    assert accel == pytest.approx([0.0, 0.0, sim.G_MPS2])
    assert gyro == pytest.approx([0.0, 0.0, 0.0])


def test_imu_on_a_rolled_body_sees_gravity_and_yaw_in_body_axes():
    y = MODEL.outputs(MODEL.initial_state(3.0))
    rolled = dataclasses.replace(y, roll_rad=0.1, ay_mps2=5.0, yaw_rate_radps=1.5)
    accel, gyro = imu_truth(rolled)
    assert accel[1] == pytest.approx(5.0 * math.cos(0.1) + sim.G_MPS2 * math.sin(0.1))
    assert accel[2] == pytest.approx(-5.0 * math.sin(0.1) + sim.G_MPS2 * math.cos(0.1))
    assert np.linalg.norm(gyro) == pytest.approx(math.hypot(rolled.roll_rate_radps, 1.5))
    assert gyro[2] == pytest.approx(1.5 * math.cos(0.1))


def test_noise_bias_and_quantisation_statistics():
    config = SensorConfig(accel=ChannelModel(noise_std=0.05, bias=(0.1, -0.2, 0.0), resolution=0.001), seed=3)
    sensors = Sensors(config)
    y = outputs_at()
    samples = []
    for k in range(4000):
        t = k * 0.001
        sensors.record(t, y, 0.0)
        samples.append(list(sensors.values("IMU_ACCEL", t).values()))
    samples = np.array(samples)
    assert samples.mean(axis=0) == pytest.approx([0.1, -0.2, sim.G_MPS2], abs=0.005)
    assert samples.std(axis=0) == pytest.approx([0.05] * 3, rel=0.06)
    assert np.allclose(samples / 0.001, np.round(samples / 0.001), atol=1e-6)


def test_same_seed_same_measurements_and_different_seed_differs():
    def run(seed):
        sensors = Sensors(SensorConfig(seed=seed))
        sensors.record(0.0, outputs_at(2.0), 0.0)
        return [sensors.values("IMU_GYRO", 0.0)["gyro_x_radps"] for _ in range(50)]
    assert run(1) == run(1)
    assert run(1) != run(2)


def test_latency_delays_a_step():
    sensors = Sensors(dataclasses.replace(SensorConfig.ideal(), steer=ChannelModel(latency_s=0.003)))
    y = outputs_at()
    seen = []
    for k in range(10):
        t = k * 0.001
        sensors.record(t, y, 0.0 if k < 2 else 0.2)
        seen.append(sensors.values("STEER_MEAS", t)["steer_angle_rad"])
    assert seen == [0.0] * 5 + [0.2] * 5  # the step at 2 ms shows at 5 ms


def test_ideal_wheel_speeds_and_battery():
    sensors = Sensors(SensorConfig.ideal(battery_V=7.9))
    y = outputs_at(3.0)
    sensors.record(0.0, y, 0.0)
    wheels = sensors.values("WHEEL_SPEED", 0.0)
    assert list(wheels.values()) == pytest.approx([3.0 / PARAMS.wheel.radius_m] * 4)
    assert sensors.battery_V(0.0) == 7.9


def test_sensor_config_is_validated():
    with pytest.raises(ConfigError, match="noise_std"):
        ChannelModel(noise_std=-1.0)
    with pytest.raises(ValueError, match="bias has 2 values"):
        Sensors(SensorConfig(accel=ChannelModel(bias=(0.1, 0.2))))
    with pytest.raises(KeyError, match="not a sensor frame"):
        Sensors().values("CAR_STATUS", 0.0)


def test_brake_map_deadband_and_saturation():
    brakes = Brakes(PARAMS.brake, 0.001)
    tmax = PARAMS.brake.torque_max_Nm
    assert brakes.torque_command_Nm([0.05, 0.0, 0.08, 0.0]) == pytest.approx(np.zeros(4))
    assert brakes.torque_command_Nm([1.0, 1.0, 1.0, 1.0]) == pytest.approx(tmax)
    assert brakes.torque_command_Nm([0.5] * 4) == pytest.approx(0.55 * tmax)


def test_brake_torque_lags_the_duty():
    brakes = Brakes(PARAMS.brake, 0.001)
    torque = [brakes.step([1.0, 1.0, 1.0, 1.0])[0] for _ in range(200)]
    tmax = PARAMS.brake.torque_max_front_Nm
    assert 0 < torque[0] < 0.1 * tmax
    assert np.all(np.diff(torque) >= -1e-12)
    assert torque[-1] == pytest.approx(tmax, rel=0.01)
    brakes.reset()
    assert brakes.torque_Nm == pytest.approx(np.zeros(4))


def test_servo_rate_limit_and_saturation():
    servo = SteeringServo(PARAMS.steering, 0.001)
    rate = PARAMS.steering.max_rate_radps
    angles = [servo.step(1.0) for _ in range(200)]
    assert angles[9] == pytest.approx(10 * rate * 0.001)
    assert max(angles) == pytest.approx(PARAMS.steering.max_road_wheel_rad)
    assert np.all(np.diff(angles) <= rate * 0.001 + 1e-12)
    assert servo.step(0.6 - 1e-4) == pytest.approx(0.6 - 1e-4)


def test_drive_torque_from_throttle():
    drive = Drive(PARAMS, max_accel_mps2=3.0)
    full = drive.torque_Nm(1.0)
    assert full.sum() / PARAMS.wheel.radius_m == pytest.approx(PARAMS.mass.total_kg * 3.0)
    assert drive.torque_Nm(2.0) == pytest.approx(full)
    assert drive.torque_Nm(-0.5) == pytest.approx(-0.5 * full)
