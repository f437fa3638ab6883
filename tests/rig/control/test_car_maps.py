"""The car file's maps and poses: per-wheel brake maps (the params, the compiled allocation and the batched SIL's
car read the same one), the steering servo's map with its lock, the ESC's map, the IMU's pose; each refused in
one line when it is not a map."""
import dataclasses
import math
import tomllib

import numpy as np
import pytest

import sim
from rig.control.allocation import AllocationConfig, allocate, pack_allocation
from rollover.settings import ConfigError
from repo_paths import REPO

CAR = sim.load_preset("scale10")


def _with(section: str, **changes):
    doc = sim.params_to_dict(CAR)
    doc[section].update(changes)
    return doc


def test_a_wheel_with_its_own_brake_map():
    # the front left's deadband reaches 20 % (duties 0, 0.08, 0.5, 1 of the preset)
    car = sim.params_from_dict(_with("brake", pwm_torque_fraction_points_fl=[0.0, 0.0, 0.3, 1.0]))
    torque = car.brake.duty_to_torque_Nm(np.full(4, 0.5))
    assert torque[0] == pytest.approx(0.3 * car.brake.torque_max_front_Nm)
    assert torque[1] == pytest.approx(0.55 * car.brake.torque_max_front_Nm)  # the common map
    duty = car.brake.torque_to_duty(torque)
    assert duty == pytest.approx(np.full(4, 0.5))
    # the compiled allocation inverts each wheel's own map: left-side request (side < 0: fl and rl)
    A = pack_allocation(car.brake, AllocationConfig())
    out_t, out_d = np.zeros(4), np.zeros(4)
    allocate(A, float(torque[0]), -1, np.zeros(4), out_t, out_d)
    assert out_d[0] == pytest.approx(car.brake.torque_to_duty(out_t)[0])
    common = pack_allocation(CAR.brake, AllocationConfig())
    ref_t, ref_d = np.zeros(4), np.zeros(4)
    allocate(common, float(torque[0]), -1, np.zeros(4), ref_t, ref_d)
    assert out_d[0] > ref_d[0]  # the weaker brake needs more duty for the same torque


def test_without_per_wheel_maps_the_packed_allocation_is_the_common_map_four_times():
    A = pack_allocation(CAR.brake, AllocationConfig())
    from rig.control.allocation import AP_FRAC, MAX_PWM_POINTS
    n = len(CAR.brake.pwm_duty_points)
    rows = [A[AP_FRAC + i * MAX_PWM_POINTS:AP_FRAC + i * MAX_PWM_POINTS + n] for i in range(4)]
    assert all(np.array_equal(r, CAR.brake.pwm_torque_fraction_points) for r in rows)


@pytest.mark.parametrize("section, changes, says", [
    ("brake", {"pwm_torque_fraction_points_rr": [0.0, 1.0]}, "pwm_torque_fraction_points_rr must have one point per"),
    ("brake", {"pwm_torque_fraction_points_fl": [0.0, 0.5, 0.4, 1.0]}, "not decrease"),
    ("steering", {"servo_command_points": [-1.0, 0.0, 1.0], "servo_road_wheel_angle_points_rad": [-0.7, 0.0, 0.5]},
     "beyond the lock"),
    ("steering", {"servo_command_points": [-1.0, 1.0], "servo_road_wheel_angle_points_rad": [0.5, -0.5]},
     "must not decrease"),
    ("steering", {"servo_command_points": [-1.0, 1.0]}, "equal length"),
    ("steering", {"max_road_wheel_rad": 35.0}, "expected 0.05..1.2 rad"),
    ("esc", {"accel_fraction_points": [-1.0, 0.2, 1.0]}, "through 0 at throttle 0"),
    ("esc", {"throttle_points": [-1.0, 0.5, 0.4]}, "must increase from -1 to 1"),
    ("imu", {"mount_yaw_rad": 180.0}, "radians, not degrees"),
    ("imu", {"offset_x_m": 30.0}, "within the wheelbase"),
])
def test_a_map_or_pose_that_is_not_one_is_named(section, changes, says):
    with pytest.raises(ConfigError, match=says) as err:
        sim.params_from_dict(_with(section, **changes), "my_car.toml")
    assert "my_car.toml" in str(err.value) and "\n" not in str(err.value)


def test_the_servo_map_and_its_lock():
    car = sim.params_from_dict(_with("steering", servo_command_points=[-1.0, 0.0, 1.0],
                                     servo_road_wheel_angle_points_rad=[-0.5, 0.0, 0.6]))
    s = car.steering
    assert s.angle_for_command(1.0) == pytest.approx(0.6) and s.angle_for_command(-0.5) == pytest.approx(-0.25)
    assert s.command_for_angle(0.3) == pytest.approx(0.5) and s.command_for_angle(2.0) == pytest.approx(1.0)
    assert CAR.steering.angle_for_command(0.5) == pytest.approx(0.3)  # no map: linear to the lock


def test_the_esc_map_and_the_imu_rotation():
    assert CAR.esc.accel_mps2(1.0) == pytest.approx(3.0) and CAR.esc.accel_mps2(-0.5) == pytest.approx(-1.5)
    esc = dataclasses.replace(CAR.esc, throttle_points=(-1.0, -0.1, 0.1, 1.0), accel_fraction_points=(-1.0, 0.0, 0.0, 1.0))
    assert esc.accel_mps2(0.05) == 0.0  # the deadband
    imu = dataclasses.replace(CAR.imu, mount_roll_rad=math.pi)
    assert imu.body_from_sensor @ np.array([0.0, 0.0, -9.81]) == pytest.approx([0.0, 0.0, 9.81], abs=1e-12)
    yaw = dataclasses.replace(CAR.imu, mount_yaw_rad=math.pi / 2)
    assert yaw.body_from_sensor @ np.array([1.0, 0.0, 0.0]) == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
    assert CAR.imu.aligned and not imu.aligned


def test_presets_load_unchanged_and_round_trip_with_the_new_sections():
    for name in sim.preset_names():
        car = sim.load_preset(name)
        doc = tomllib.loads(sim.params_to_toml(car))
        assert sim.params_from_dict(doc) == car
        assert not car.brake.per_wheel_maps and car.imu.aligned


def test_the_car_file_guide_names_every_parameter():
    """docs/car-file.md's tables list every key of every section (a new parameter needs its row)."""
    text = (REPO / "docs" / "car-file.md").read_text()
    for section in dataclasses.fields(CAR):
        value = getattr(CAR, section.name)
        if dataclasses.is_dataclass(value):
            table = text[text.index(f"### [{section.name}]"):]
            for f in dataclasses.fields(value):
                assert f"| `{f.name}` |" in table.split("\n### ")[0], f"{section.name}.{f.name}"
