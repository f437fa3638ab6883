"""The sensors the controller is designed and simulated against: the car's sensor model
(firmware_proto.sensors) with the reference IMU and wheel encoders below, Froude-scaled to a car.

The SIL runs the controller on them (rig.studies.sil) and the tuner takes the sensor latency of its
loops from them (rig.control.tuning).
"""
from __future__ import annotations

import math

from firmware_proto.sensors import ChannelModel, SensorConfig
from rig.control.estimation import G_MPS2

# The sensors at full (reference-car) scale: a 16-bit MEMS IMU (+-250 deg/s, +-8 g) with offsets, and wheel
# encoders; `reference_sensors` moves them to a car's scale.
REFERENCE_SENSORS = SensorConfig(
    accel=ChannelModel(noise_std=0.03, bias=(0.05, -0.08, 0.06), resolution=8.0 * G_MPS2 / 32768.0, latency_s=0.002),
    gyro=ChannelModel(noise_std=math.radians(0.05), bias=(math.radians(0.4), math.radians(-0.3), math.radians(0.25)),
                      resolution=math.radians(250.0 / 32768.0), latency_s=0.002),
    wheel_speed=ChannelModel(noise_std=0.02, resolution=0.01, latency_s=0.005),
)


def reference_sensors(params) -> SensorConfig:
    """The reference sensors moved to the car's declared Froude scale."""
    return REFERENCE_SENSORS.scaled(params.scale.length_ratio)
