"""The car's sensor error models and its actuators (brake map, servo, drive)."""
from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

import sim
from firmware_proto.actuators import Brakes, Drive, SteeringServo
from firmware_proto.sensors import ChannelModel, SensorConfig, Sensors, imu_truth, measure_series
from rollover.settings import ConfigError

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


def test_imu_truth_of_a_series_is_the_truth_of_each_sample():
    n = 7
    series = SimpleNamespace(roll_rad=np.linspace(-0.2, 0.3, n), roll_rate_radps=np.linspace(1.0, -1.0, n),
                             yaw_rate_radps=np.linspace(0.0, 2.0, n), ax_mps2=np.linspace(-3.0, 1.0, n),
                             ay_mps2=np.linspace(6.0, -4.0, n))
    accel, gyro = imu_truth(series)
    assert accel.shape == gyro.shape == (n, 3)
    for i in range(n):
        one = imu_truth(SimpleNamespace(**{k: float(v[i]) for k, v in vars(series).items()}))
        assert accel[i] == pytest.approx(one[0], rel=1e-15) and gyro[i] == pytest.approx(one[1], rel=1e-15)


def test_whole_series_path_matches_the_streaming_sensors_sample_for_sample():
    gyro = ChannelModel(noise_std=0.01, bias=(0.02, -0.01, 0.005), resolution=0.002, latency_s=0.0023)
    config = dataclasses.replace(SensorConfig.ideal(), gyro=gyro, seed=7)
    dt, n = 0.00025, 2000
    t = np.arange(n) * dt
    truth = SimpleNamespace(roll_rad=0.1 * np.sin(9 * t), roll_rate_radps=0.9 * np.cos(9 * t),
                            yaw_rate_radps=np.sin(4 * t), ax_mps2=np.zeros(n), ay_mps2=3 * np.sin(4 * t))
    t_read = t[::4]  # frames at 1 kHz, plant at 4 kHz, latency not a whole number of steps
    sensors, streamed = Sensors(config), []
    for k in range(n):
        sensors.record(t[k], SimpleNamespace(**{f: float(v[k]) for f, v in vars(truth).items()},
                                             wheel_speed_radps=np.zeros(4)), 0.0)
        if k % 4 == 0:
            streamed.append(sensors.read("gyro", t[k]))
    series = measure_series(gyro, t, imu_truth(truth)[1], t_read, np.random.default_rng(7))
    assert np.array_equal(series, np.array(streamed))
    rate = imu_truth(truth)[1]
    ideal = measure_series(ChannelModel(latency_s=gyro.latency_s), t, rate, t_read, np.random.default_rng(0))
    shift = np.argmin([np.abs(ideal[40:] - rate[160 - s:n - s:4]).max() for s in range(12)])
    assert shift == 10  # 2.3 ms shows as the sample 2.5 ms old: the latest one at or before 2.3 ms ago


def test_froude_scaling_of_the_sensors():
    lam = 0.1
    config = SensorConfig(gyro=ChannelModel(noise_std=0.01, bias=(0.02, 0.0, -0.01), resolution=0.004,
                                            latency_s=0.002))
    small = config.scaled(lam)
    t = math.sqrt(lam)
    assert small.gyro.noise_std == pytest.approx(0.01 / t) and small.gyro.resolution == pytest.approx(0.004 / t)
    assert small.gyro.bias == pytest.approx((0.02 / t, 0.0, -0.01 / t))
    assert small.gyro.latency_s == pytest.approx(0.002 * t)
    assert small.wheel_speed.noise_std == pytest.approx(config.wheel_speed.noise_std / t)
    assert small.wheel_speed.latency_s == pytest.approx(config.wheel_speed.latency_s * t)
    assert small.accel.noise_std == config.accel.noise_std and small.accel.resolution == config.accel.resolution
    assert small.accel.latency_s == pytest.approx(config.accel.latency_s * t)
    assert small.steer.noise_std == config.steer.noise_std and small.seed == config.seed
    with pytest.raises(ConfigError, match="length_ratio"):
        config.scaled(0.0)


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
