"""The estimator's IMU lever-arm compensation in the rig's loop on the emulated car (tests/loop_world.py: the
deterministic closed loop): the car's IMU sits 3 cm above its CG (firmware_proto.sensors' imu_offset_m
fault), and the rig's car file says so or not."""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

import loop_world
import sim
from firmware_proto.emulator import EmulatorConfig
from firmware_proto.sensors import CarFaults
from loop_world import run_world
from runformat.trace_schema import PHASE_CODES

MANEUVER = PHASE_CODES["phase"]["maneuver"]
OFFSET_M = (0.0, 0.0, 0.03)


def _ay_est(monkeypatch, imu_offset_m, told_offset_m):
    """The trace's a_y estimate over the maneuver: the car's IMU at imu_offset_m, the car file's at told."""
    if imu_offset_m:
        monkeypatch.setattr(loop_world, "EmulatorConfig",
                            functools.partial(EmulatorConfig, faults=CarFaults(imu_offset_m=imu_offset_m)))
    car = sim.load_preset("scale10")
    told = dataclasses.replace(car, imu=dataclasses.replace(car.imu, offset_x_m=told_offset_m[0],
                                                            offset_y_m=told_offset_m[1], offset_z_m=told_offset_m[2]))
    world, sink, result = run_world(monkeypatch, seconds=0.6, model_car=told)
    monkeypatch.undo()
    assert result.ok, result.status
    trace = sink.trace()
    return trace["ay_est_mps2"][trace["phase"] == MANEUVER]


def test_an_imu_above_the_cg_biases_a_y_unless_the_car_file_says_where_it_is(monkeypatch):
    """The fishhook's first 0.6 s: the a_y estimate of the IMU 3 cm up is 1.07 m/s^2 off the one at the CG when
    the car file says the IMU is at the CG (the broken variant), 0.05 when it gives the offset."""
    at_cg = _ay_est(monkeypatch, (), (0.0, 0.0, 0.0))
    told_wrong = _ay_est(monkeypatch, OFFSET_M, (0.0, 0.0, 0.0))
    told_right = _ay_est(monkeypatch, OFFSET_M, OFFSET_M)
    n = min(len(at_cg), len(told_wrong), len(told_right))
    assert n > 500
    uncompensated = np.max(np.abs(told_wrong[:n] - at_cg[:n]))
    compensated = np.max(np.abs(told_right[:n] - at_cg[:n]))
    assert uncompensated > 0.3
    assert compensated < 0.15 < uncompensated / 2
