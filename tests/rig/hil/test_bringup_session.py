"""The session's safety steps on the deterministic loop world (tests/loop_world.py): the braked stop after the
maneuver, the refusal to arm on a low battery, the IMU calibration's refusal of a moving car or of a mounting
the car file does not describe."""
import dataclasses
import math

import numpy as np
import pytest

import sim
from loop_world import run_world
from rig.hil import session
from rig.control.estimation import G_MPS2, SensorFrame, StillLimits, check_still
from runformat.trace_schema import PHASE_CODES

BRAKE, MANEUVER = PHASE_CODES["phase"]["brake"], PHASE_CODES["phase"]["maneuver"]


def test_the_car_is_braked_to_a_stop_on_a_straight_line_after_the_maneuver(monkeypatch):
    config = session.SessionConfig()
    world, sink, result = run_world(monkeypatch, seconds=0.2, session_config=config)
    assert result.ok, result.status
    trace = sink.trace()
    braking = trace["phase"] == BRAKE
    assert braking.any(), "no brake phase in the trace"
    first = np.flatnonzero(braking)[0]
    assert trace["phase"][first - 1] == MANEUVER  # right after the maneuver
    assert np.all(trace["steer_cmd_rad"][braking] == 0.0) and np.all(trace["throttle_cmd"][braking] == 0.0)
    duty = np.stack([trace[f"brake_duty_{w}"][braking] for w in sim.WHEELS])
    assert duty.min(axis=0).max() == pytest.approx(config.braked_stop.duty, abs=2e-3)  # every wheel, the ramp's end
    assert world.car.model.speed_mps(world.car.state) < 0.2  # it stopped (before: it coasted at the entry speed)


def test_without_the_braked_stop_the_car_coasts(monkeypatch):
    """The broken variant: the same run with the stop off leaves the car rolling near its entry speed."""
    off = session.SessionConfig(braked_stop=session.BrakedStopConfig(enabled=False))
    world, sink, result = run_world(monkeypatch, seconds=0.2, session_config=off)
    assert result.ok
    assert not (sink.trace()["phase"] == BRAKE).any()
    assert world.car.model.speed_mps(world.car.state) > 1.0


def test_a_low_battery_is_not_armed(monkeypatch):
    config = session.SessionConfig(min_battery_V=8.0)  # the emulated car's battery reads 7.4 V
    world, sink, result = run_world(monkeypatch, seconds=0.1, session_config=config)
    assert not result.ok and "battery 7.4" in result.status and "min_battery_V 8" in result.status
    assert world.car.firmware.state.name != "ARMED"
    assert not (sink.trace()["car_state"] == 2).any()  # never ARMED


def _frames(n, gyro=(0.0, 0.0, 0.0), accel=(0.0, 0.0, G_MPS2), noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    return [SensorFrame(np.array(gyro) + noise * rng.standard_normal(3), np.array(accel) + noise * rng.standard_normal(3),
                        np.zeros(4)) for _ in range(n)]


def test_still_check_passes_a_car_at_rest_and_refuses_a_moving_or_tilted_one():
    assert check_still(_frames(200, noise=0.002)).ok
    moving = check_still(_frames(200, gyro=(0.2, 0.0, 0.0)))
    assert not moving.ok and "moving" in moving.problems[0] and "gyro rms 0.200" in moving.problems[0]
    shaken = check_still([*_frames(100, accel=(0.0, 0.0, G_MPS2 + 1.0)), *_frames(100, accel=(0.0, 0.0, G_MPS2 - 1.0))])
    assert not shaken.ok and "accelerometer norm" in shaken.problems[0]
    tilted = math.radians(8.0)
    off = check_still(_frames(200, accel=(0.0, G_MPS2 * math.sin(tilted), G_MPS2 * math.cos(tilted))))
    assert not off.ok and "8.0 deg" in off.problems[0] and "mount" in off.problems[0]
    assert check_still(_frames(200, accel=(0.0, G_MPS2 * math.sin(tilted), G_MPS2 * math.cos(tilted))),
                       StillLimits(max_mount_error_rad=math.radians(10))).ok


def test_calibration_refuses_an_imu_mounted_otherwise_than_the_car_file_says(monkeypatch):
    """The car file says the IMU is mounted upside down (roll pi); the emulated car's IMU is upright: the loop
    turns its frames by the car file's mounting, gravity then reads 180 deg off, and the run is not armed."""
    p = sim.load_preset("scale10")
    upside_down = dataclasses.replace(p, imu=dataclasses.replace(p.imu, mount_roll_rad=math.pi))
    _, _, result = run_world(monkeypatch, seconds=0.1, model_car=upside_down)
    assert not result.ok and "IMU calibration refused" in result.status and "180.0 deg" in result.status


def _past_the_maneuver(maneuver):
    """The session's plan one tick after the maneuver's end, the car ARMED."""
    from firmware_proto.codec import CarState
    from rig.hil.loop import TickView
    car = sim.load_preset("scale10")
    s = session.Session(car, None, maneuver, duration_s=0.5)
    view = TickView(tick=0, deadline_ns=10**9, t_mono_s=1.0, period_s=1e-3, car_state=CarState.ARMED,
                    car_status={}, sensors_valid=True, fresh=True, frame=None, estimate=None, speed_mps=3.0)
    s.phase, s.phase_start_ns, s.t0_ns = "maneuver", 0, 0
    return s.plan(view)


def test_the_braked_stop_is_for_scripted_maneuvers_a_human_driven_session_is_not_braked():
    """After a scripted maneuver the rig brakes the car to a stop (it steers and throttles it); a human-driven
    session (maneuver None: the rig only brakes, the car's radio steers) goes straight to DISARM, sending no
    DRIVE_CMD: the rig does not take the car from its driver. (`rig run --maneuver human` is refused with this
    firmware, which arms only on DRIVE_CMD.)"""
    car = sim.load_preset("scale10")
    scripted = _past_the_maneuver(sim.fishhook(car, 4.0))
    assert scripted.phase == "brake" and scripted.brake_floor is not None and scripted.send_drive
    human = _past_the_maneuver(None)
    assert human.phase == "stop" and human.brake_floor is None and not human.send_drive
