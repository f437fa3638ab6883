"""`rig calibrate brakes|steering|imu` (rig.hil.calibrate): the maps and the IMU mounting from measurements,
written into a copy of the car file with its record; every bad input a one-line error; the IMU read from the
emulated car over the virtual bus, and a deliberately wrong mounting shown caught by the still check."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import sim
from rig.cli import main
from rig.control.estimation import G_MPS2, SensorFrame
from rig.hil import calibrate as cal

CAR = sim.load_preset("scale10")
DUTIES = (0.0, 0.08, 0.5, 1.0)
COMMON = (0.0, 0.0, 0.55, 1.0)
RL = (0.0, 0.05, 0.7, 1.0)  # one brake that differs from the others


def _torques():
    """scale10's brakes, the rear left with its own map: {wheel: [(duty, torque)]}."""
    full = dict(zip(sim.WHEELS, CAR.brake.torque_max_Nm))
    return {w: [(d, f * full[w]) for d, f in zip(DUTIES, RL if w == "rl" else COMMON)] for w in sim.WHEELS}


def _write(path, header, rows):
    path.write_text(",".join(header) + "\n" + "".join(",".join(str(v) for v in r) + "\n" for r in rows))
    return path


def _lever_csv(tmp_path, arm_m=0.1):
    rows = [(w, d, t / arm_m / G_MPS2, arm_m) for w, points in _torques().items() for d, t in points]
    return _write(tmp_path / "brakes.csv", ("wheel", "duty", "force_kg", "arm_m"), rows)


def _run(*argv):
    return main([str(a) for a in argv])


def test_brake_maps_from_a_lever_and_spring_scale(tmp_path, capsys):
    out = tmp_path / "my_car.toml"
    assert _run("calibrate", "brakes", _lever_csv(tmp_path), "--car", "scale10", "--out", out) == 0
    car = sim.load_params(out)
    b = car.brake
    assert b.torque_max_front_Nm == pytest.approx(CAR.brake.torque_max_front_Nm, rel=1e-9)
    assert b.torque_max_rear_Nm == pytest.approx(CAR.brake.torque_max_rear_Nm, rel=1e-9)
    assert b.pwm_duty_points == DUTIES and b.pwm_torque_fraction_points == pytest.approx(COMMON, abs=1e-12)
    assert b.pwm_torque_fraction_points_rl == pytest.approx(RL, abs=1e-12)
    assert b.pwm_torque_fraction_points_fl == b.pwm_torque_fraction_points_fr == b.pwm_torque_fraction_points_rr == ()
    assert b.duty_to_torque_Nm(np.full(4, 0.5)) == pytest.approx(
        [0.55 * CAR.brake.torque_max_front_Nm] * 2 + [0.7 * CAR.brake.torque_max_rear_Nm, 0.55 * CAR.brake.torque_max_rear_Nm])
    assert car.steering == CAR.steering and car.imu == CAR.imu  # only the brakes changed
    record = json.loads((tmp_path / "my_car.calibration.json").read_text())
    entry, = record["calibrations"]
    assert record["car_file"] == "my_car.toml" and entry["what"] == "brakes"
    assert entry["method"] == "bench lever and spring scale" and len(entry["measured_sha256"]) == 64
    assert entry["written"]["brake"]["pwm_torque_fraction_points_rl"] == pytest.approx(list(RL))
    assert "pwm_torque_fraction_points_rl" in capsys.readouterr().out


def test_brake_torques_from_the_deceleration_on_a_known_floor(tmp_path):
    """T = m (a - a_coast) R_w with one wheel braked; the coast-down's 0.3 m/s^2 taken off. Brakes at 30 % of
    scale10's: its own front brake at full duty (0.51 N m) is beyond one tyre's grip (0.23 N m) and locks."""
    m, r_w, coast = CAR.mass.total_kg, CAR.wheel.radius_m, 0.3
    rows = [(w, 0.0, coast) for w in sim.WHEELS]
    rows += [(w, d, coast + 0.3 * t / (m * r_w)) for w, points in _torques().items() for d, t in points if d > 0]
    path = _write(tmp_path / "decel.csv", ("wheel", "duty", "decel_mps2"), rows)
    result = cal.brake_calibration(path, CAR)
    assert "deceleration" in result.method
    brake = result.updates["brake"]
    assert brake["torque_max_front_Nm"] == pytest.approx(0.3 * CAR.brake.torque_max_front_Nm, rel=1e-9)
    assert brake["pwm_torque_fraction_points_rl"] == pytest.approx(RL, abs=1e-9)


def test_a_calibration_never_overwrites_without_force_and_carries_the_record(tmp_path):
    out, steer = tmp_path / "a.toml", _write(tmp_path / "s.csv", ("command", "angle_deg"),
                                             [(-1, -33), (-0.5, -16), (0, 0.5), (0.5, 17), (1, 34)])
    assert _run("calibrate", "brakes", _lever_csv(tmp_path), "--car", "scale10", "--out", out) == 0
    before = out.read_text()
    assert _run("calibrate", "brakes", _lever_csv(tmp_path), "--car", "scale10", "--out", out) == 2
    assert out.read_text() == before
    assert _run("calibrate", "steering", steer, "--car", out, "--out", out) == 2   # the car file itself
    out2 = tmp_path / "b.toml"
    assert _run("calibrate", "steering", steer, "--car", out, "--out", out2) == 0
    record = json.loads((tmp_path / "b.calibration.json").read_text())
    assert [e["what"] for e in record["calibrations"]] == ["brakes", "steering"]
    car = sim.load_params(out2)
    assert car.brake.pwm_torque_fraction_points_rl == pytest.approx(RL) and car.steering.servo_command_points
    assert _run("calibrate", "steering", steer, "--car", out, "--out", out2, "--force") == 0


def test_the_servo_map_from_protractor_readings(tmp_path):
    path = _write(tmp_path / "s.csv", ("command", "angle_left_deg", "angle_right_deg"),
                  [(1, 36, 32), (-1, -32, -34), (0, 0.2, 0.0), (0.5, 18, 16), (-0.5, -16, -17)])
    s = cal.calibrated_car(CAR, cal.steering_calibration(path, CAR), "scale10").steering
    assert s.servo_command_points == (-1.0, -0.5, 0.0, 0.5, 1.0)
    assert s.max_road_wheel_rad == pytest.approx(math.radians(34.0))
    assert s.angle_for_command(0.5) == pytest.approx(math.radians(17.0))
    assert s.command_for_angle(math.radians(-16.5)) == pytest.approx(-0.5)


def test_the_servo_map_from_steady_circles(tmp_path):
    """At walking pace a circle of radius R is the kinematic angle atan(L / R)."""
    wheelbase = CAR.geometry.wheelbase_m
    path = _write(tmp_path / "c.csv", ("command", "radius_m"), [(-1, -0.4), (0, "inf"), (1, 0.38), (0.5, 0.8)])
    angles = cal.steering_calibration(path, CAR).updates["steering"]["servo_road_wheel_angle_points_rad"]
    assert angles == pytest.approx([math.atan(wheelbase / -0.4), 0.0, math.atan(wheelbase / 0.8),
                                    math.atan(wheelbase / 0.38)])


def _still(n=400, roll=0.0, pitch=0.0, gyro_rms=0.002, seed=1):
    """Still readings of a board turned by (roll, pitch) against the level car: gravity R^T (0, 0, g)."""
    rng = np.random.default_rng(seed)
    imu = sim.params.ImuParams(mount_roll_rad=roll, mount_pitch_rad=pitch)
    g_sensor = imu.body_from_sensor.T @ np.array([0.0, 0.0, G_MPS2])
    return [SensorFrame(gyro_rms * rng.standard_normal(3), g_sensor + 0.02 * rng.standard_normal(3), np.zeros(4))
            for _ in range(n)]


def _still_csv(path, frames):
    rows = [(*f.gyro_radps, *f.accel_mps2) for f in frames]
    return _write(path, cal.IMU_COLUMNS, rows)


def test_the_imu_mounting_from_still_readings(tmp_path, capsys):
    """A board fitted 12 deg rolled and 4 deg pitched: the calibration finds both within 0.1 deg; the car file's
    level mounting put gravity 12.6 deg off z (the still check refuses it), the calibrated one under 0.1."""
    frames = _still(roll=math.radians(12.0), pitch=math.radians(-4.0))
    out = tmp_path / "imu.toml"
    assert _run("calibrate", "imu", _still_csv(tmp_path / "still.csv", frames), "--car", "scale10", "--out", out) == 0
    imu = sim.load_params(out).imu
    assert math.degrees(imu.mount_roll_rad) == pytest.approx(12.0, abs=0.1)
    assert math.degrees(imu.mount_pitch_rad) == pytest.approx(-4.0, abs=0.1)
    entry, = json.loads((tmp_path / "imu.calibration.json").read_text())["calibrations"]
    assert math.degrees(entry["summary"]["gravity_off_z_before_rad"]) > 10.0
    assert math.degrees(entry["summary"]["gravity_off_z_after_rad"]) < 0.1
    assert "rig check and every run's IMU calibration refuse it" in entry["notes"][0]
    assert "note:" in capsys.readouterr().out


def _imu_still_item(model_car, driven):
    """rig check's imu_still item (rig.hil.check.run_check, no guided steps) of the emulated car `driven`,
    judged with `model_car`'s IMU mounting."""
    from rig.hil import check as chk
    from rig.hil import harness
    from rig.hil.busconfig import BusConfig
    settings = chk.CheckSettings(rate_scale=0.25, rate_tolerance=0.9, listen_s=0.5, still_s=0.3)
    bus_config = BusConfig.parse(f"virtual:calibrate-check-{id(model_car)}")
    with harness.emulated_car(driven, bus_config, settings.rate_scale):
        bus = bus_config.open()
        try:
            outcome = chk.run_check(chk.Monitor(bus, model_car, rate_scale=settings.rate_scale), None, settings,
                                    steps=())
        finally:
            bus.shutdown()
    return next(i for i in outcome.items if i.name == "imu_still")


@pytest.mark.hil
def test_the_imu_calibration_from_the_emulated_car_over_the_bus_mends_a_wrong_mounting(tmp_path):
    """The emulated car's IMU is mounted level; a car file saying it is rolled 0.2 rad (11.5 deg) is the
    deliberately wrong calibration: rig check's imu_still item (the still check of every run too) refuses it.
    The calibration read over the virtual bus puts the mounting back within 0.5 deg of level, which it passes."""
    wrong_file = tmp_path / "wrong.toml"
    wrong = sim.params_from_dict({**sim.params_to_dict(CAR), "imu": {**sim.params_to_dict(CAR)["imu"],
                                                                    "mount_roll_rad": 0.2}})
    wrong_file.write_text(sim.params_to_toml(wrong))
    out = tmp_path / "mended.toml"
    assert _run("calibrate", "imu", "--emulate", "--seconds", "1.5", "--car", wrong_file, "--out", out) == 0
    mended = sim.load_params(out)
    assert abs(mended.imu.mount_roll_rad) < math.radians(0.5) and abs(mended.imu.mount_pitch_rad) < math.radians(0.5)
    entry, = json.loads((tmp_path / "mended.calibration.json").read_text())["calibrations"]
    assert entry["measured_from"] == "bus virtual:rig-calibrate (emulated car)" and entry["summary"]["samples"] > 20
    refused = _imu_still_item(wrong, CAR)
    assert not refused.ok and "not mounted as the car file" in refused.detail
    assert _imu_still_item(mended, CAR).ok


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


BRAKE_HEADER = ("wheel", "duty", "torque_Nm")
GOOD = [(w, d, t) for w, points in _torques().items() for d, t in points]


@pytest.mark.parametrize("header, rows, says", [
    (("wheel", "duty"), [("fl", 1)], "expected one of the columns torque_Nm"),
    (("wheel", "torque_Nm"), [("fl", 1)], "no column 'duty'"),
    (("wheel", "duty", "force_N"), [("fl", 1, 2)], "no column 'arm_m'"),
    (BRAKE_HEADER, [("xx", 1, 0.5)], "column 'wheel': expected one of fl, fr, rl, rr, got 'xx'"),
    (BRAKE_HEADER, [("fl", 1.5, 0.5)], "column 'duty': expected 0..1, got '1.5'"),
    (BRAKE_HEADER, [("fl", 1, "lots")], "column 'torque_Nm': expected a number, got 'lots'"),
    (BRAKE_HEADER, [("fl", 1, "nan")], "column 'torque_Nm': expected a finite number, got 'nan'"),
    (BRAKE_HEADER, [("fl", 1, "2000")], "column 'torque_Nm': expected 0..1000, got '2000'"),
    (BRAKE_HEADER, [("fl", 1, 0.5, 7)], "line 2: 'fl,1,0.5,7' has 4 fields; expected 3 (wheel,duty,torque_Nm)"),
    (BRAKE_HEADER, [r for r in GOOD if r[0] != "rr"], "no readings of wheel rr"),
    (BRAKE_HEADER, [r for r in GOOD if r[:2] != ("fr", 0.5)], "expected the same duties for every wheel"),
    (BRAKE_HEADER, [r for r in GOOD if r[1] != 1.0], "no reading at duty 1"),
    (BRAKE_HEADER, [(w, d, 0.1 if d == 0 else t) for w, d, t in GOOD], "at duty 0: expected none"),
    (BRAKE_HEADER, [(w, d, 0.5 * t if (w, d) == ("fl", 1.0) else t) for w, d, t in GOOD], "torque falls from"),
    (("wheel", "duty", "decel_mps2"), [(w, 1.0, 3.0) for w in sim.WHEELS], "needs duty-0 rows"),
    (("wheel", "duty", "decel_mps2"), [(w, d, 12.0 * d) for w in sim.WHEELS for d in (0.0, 1.0)], "the wheel locks"),
    (("wheel", "duty", "torque_Nm"), [], "0 data rows; expected at least 1 after the header"),
])
def test_bad_brake_measurements_are_one_line_errors(tmp_path, capsys, header, rows, says):
    path = _write(tmp_path / "b.csv", header, rows)
    assert _run("calibrate", "brakes", path, "--car", "scale10", "--out", tmp_path / "o.toml") == 2
    assert says in _err(capsys)
    assert not (tmp_path / "o.toml").exists() and not (tmp_path / "o.calibration.json").exists()


@pytest.mark.parametrize("header, rows, says", [
    (("command",), [(1,)], "expected a column angle_deg"),
    (("command", "angle_deg"), [(-1, -30), (0.5, 15)], "expected readings at -1 and +1"),
    (("command", "angle_deg"), [(-1, 30), (1, -30)], "fixed at the firmware"),
    (("command", "angle_deg"), [(-1, -30), (0, 5), (0.5, 2), (1, 30)], "the angle does not increase"),
    (("command", "angle_deg"), [(-2, -30), (1, 30)], "column 'command': expected -1..1"),
    (("command", "angle_deg"), [(-1, -80), (1, 80)], "steering.max_road_wheel_rad"),
    (("command", "radius_m"), [(-1, -0.1), (1, 0.4)], "tighter than the wheelbase"),
    (("command", "angle_left_deg"), [(-1, -30), (1, 30)], "no column 'angle_right_deg'"),
])
def test_bad_steering_measurements_are_one_line_errors(tmp_path, capsys, header, rows, says):
    path = _write(tmp_path / "s.csv", header, rows)
    assert _run("calibrate", "steering", path, "--car", "scale10", "--out", tmp_path / "o.toml") == 2
    assert says in _err(capsys)


def test_bad_imu_input_is_a_one_line_error(tmp_path, capsys):
    moving = [SensorFrame(f.gyro_radps + 0.3, f.accel_mps2, f.wheel_speed_radps) for f in _still()]
    for frames, says in ((moving, "the car is moving"), (_still(n=5), "expected at least 10 still readings")):
        path = _still_csv(tmp_path / "m.csv", frames)
        assert _run("calibrate", "imu", path, "--car", "scale10", "--out", tmp_path / "o.toml") == 2
        assert says in _err(capsys)
    path = _write(tmp_path / "x.csv", ("gyro_x_radps",), [(0.0,)])
    assert _run("calibrate", "imu", path, "--car", "scale10", "--out", tmp_path / "o.toml") == 2
    assert "no column 'gyro_y_radps'" in _err(capsys)
    assert _run("calibrate", "imu", path, "--emulate", "--car", "scale10", "--out", tmp_path / "o.toml") == 2
    assert "not both" in _err(capsys)
    assert _run("calibrate", "brakes", tmp_path / "none.csv", "--car", "scale10", "--out", tmp_path / "o.toml") == 2
    assert "none.csv" in _err(capsys)


@pytest.mark.parametrize("roll_deg, pitch_deg", [(180.0, 0.0), (-90.0, 0.0), (0.0, 30.0), (3.0, -2.0)])
def test_the_mounting_is_found_whichever_way_the_board_is_fitted(roll_deg, pitch_deg):
    """Upside down (roll pi), on its side, pitched: the board's roll and pitch from gravity; the car file's yaw
    (which gravity does not see) is kept."""
    car = sim.params_from_dict({**sim.params_to_dict(CAR), "imu": {**sim.params_to_dict(CAR)["imu"],
                                                                  "mount_yaw_rad": 1.0}})
    result = cal.imu_calibration(_still(roll=math.radians(roll_deg), pitch=math.radians(pitch_deg)), car, "test")
    imu = cal.calibrated_car(car, result, "test").imu
    assert math.degrees(abs(math.remainder(imu.mount_roll_rad - math.radians(roll_deg), 2 * math.pi))) < 0.2
    assert math.degrees(imu.mount_pitch_rad) == pytest.approx(pitch_deg, abs=0.2)
    assert imu.mount_yaw_rad == 1.0


@pytest.mark.hil
def test_no_car_on_the_bus_fails_in_one_line(tmp_path, capsys):
    assert _run("calibrate", "imu", "--bus", "virtual:calibrate-nobody", "--rate-scale", "1", "--car", "scale10",
                "--out", tmp_path / "o.toml") == 1
    assert "no IMU samples within 2 s" in _err(capsys) and not (tmp_path / "o.toml").exists()
