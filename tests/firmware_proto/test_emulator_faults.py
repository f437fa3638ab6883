"""A real car's faults on the emulated car ([faults] of its settings): each changes what the car reports on the
bus the way that fault would, and a healthy car (the default) is the car of tests/firmware_proto/test_emulator.py."""
from __future__ import annotations

import math

import numpy as np
import pytest

import sim
from firmware_proto.codec import CarState, Codec, RigCommand, Transmitter
from firmware_proto.emulator import EmulatedCar, EmulatorConfig
from firmware_proto.rx_check import RxChecker
from firmware_proto.sensors import CarFaults, SensorConfig
from rollover.settings import ConfigError

CODEC = Codec()
PARAMS = sim.load_preset("scale10")
DUTIES = ("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr")


class Rig:
    """Arms the car, then steers, throttles and brakes it tick by tick; keeps every decoded frame."""

    def __init__(self, faults: CarFaults | None = None, speed_mps: float = 2.0, **config):
        config.setdefault("sensors", SensorConfig.ideal())
        config.setdefault("faults", faults or CarFaults())
        self.car = EmulatedCar(PARAMS, EmulatorConfig(initial_speed_mps=speed_mps, **config), CODEC)
        self.tx = Transmitter(CODEC)
        self.rx = RxChecker(CODEC, receiver="RIG")
        self.frames: dict[str, list[dict]] = {}
        for k in range(100):
            self.tick(command=RigCommand.ARM if k == 99 else None)
        assert self.car.firmware.state == CarState.ARMED, self.car.firmware.arm_refused

    def send(self, name, values):
        self.car.receive(self.tx.message(name, values), self.car.t_s)

    def token(self) -> int:
        status = self.frames.get("CAR_STATUS")
        return int(status[-1]["session_token"]) if status else 0

    def challenge(self) -> int:
        """The car's latest freshness challenge (IMU_ACCEL), which every BRAKE_CMD echoes."""
        accel = self.frames.get("IMU_ACCEL")
        return int(accel[-1]["challenge"]) if accel else 0

    def tick(self, steer=0.0, throttle=0.0, brake=0.0, command=None):
        k = self.car.ticks
        if k % 10 == 0:
            self.send("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0})
        if k % 5 == 0:
            self.send("DRIVE_CMD", {"steer_cmd_rad": steer, "throttle": throttle})
        self.send("BRAKE_CMD", {**dict.fromkeys(DUTIES, brake), "challenge": self.challenge()})
        if command is not None:
            self.send("RIG_COMMAND", {"command": int(command), "session_token": self.token()})
        for msg in self.car.tick():
            result = self.rx.check(msg, self.car.t_s)
            if result.ok:
                self.frames.setdefault(result.name, []).append(result.decoded.values)

    def drive(self, seconds, **kw) -> Rig:
        for _ in range(int(round(seconds / self.car.dt_s))):
            self.tick(**kw)
        return self

    def last(self, frame, signal, n=1) -> float:
        """Mean of the last n values of a signal."""
        return float(np.mean([f[signal] for f in self.frames[frame][-n:]]))


TURN = {"steer": 0.2}


@pytest.fixture(scope="module")
def healthy_turn():
    return Rig().drive(1.0, **TURN)


def test_an_imu_mounted_backwards_reads_minus_x_and_y(healthy_turn):
    turned = Rig(CarFaults(imu_yaw_rad=math.pi)).drive(1.0, **TURN)
    for frame, signal in (("IMU_ACCEL", "accel_x_mps2"), ("IMU_ACCEL", "accel_y_mps2"), ("IMU_GYRO", "gyro_x_radps"),
                          ("IMU_GYRO", "gyro_y_radps")):
        assert turned.last(frame, signal) == pytest.approx(-healthy_turn.last(frame, signal), abs=0.02), signal
    for frame, signal in (("IMU_ACCEL", "accel_z_mps2"), ("IMU_GYRO", "gyro_z_radps")):
        assert turned.last(frame, signal) == pytest.approx(healthy_turn.last(frame, signal), abs=0.02), signal
    assert healthy_turn.last("IMU_ACCEL", "accel_y_mps2") > 2.0 and healthy_turn.last("IMU_GYRO", "gyro_z_radps") > 1.0
    quarter = Rig(CarFaults(imu_yaw_rad=math.pi / 2)).drive(1.0, **TURN)   # x now reads the car's y
    assert quarter.last("IMU_ACCEL", "accel_x_mps2") == pytest.approx(healthy_turn.last("IMU_ACCEL", "accel_y_mps2"),
                                                                      abs=0.02)


def test_an_imu_ahead_of_the_cg_reads_the_centripetal_lever_arm(healthy_turn):
    """10 cm ahead of the CG in a steady turn: a_x gains w x (w x r) = -(w_y^2 + w_z^2) x (the yaw rate is
    steady, so w_dot x r is small); the rates are those of the rigid body, unchanged."""
    ahead = Rig(CarFaults(imu_offset_m=(0.1, 0.0, 0.0))).drive(1.0, **TURN)
    wy, wz = healthy_turn.last("IMU_GYRO", "gyro_y_radps", 20), healthy_turn.last("IMU_GYRO", "gyro_z_radps", 20)
    want = -(wy ** 2 + wz ** 2) * 0.1
    got = ahead.last("IMU_ACCEL", "accel_x_mps2", 20) - healthy_turn.last("IMU_ACCEL", "accel_x_mps2", 20)
    assert want < -0.2 and got == pytest.approx(want, rel=0.1)
    assert ahead.last("IMU_GYRO", "gyro_z_radps", 20) == pytest.approx(wz, abs=1e-3)


def test_swapped_wheel_channels_report_each_other(healthy_turn):
    crossed = Rig(CarFaults(wheel_speed_swap=("fl", "fr"))).drive(1.0, **TURN)
    fl, fr = (healthy_turn.last("WHEEL_SPEED", f"wheel_speed_{w}_radps") for w in ("fl", "fr"))
    assert fl < fr - 1.0                                 # the inner (left) wheel of a left turn is the slower
    assert crossed.last("WHEEL_SPEED", "wheel_speed_fl_radps") == fr
    assert crossed.last("WHEEL_SPEED", "wheel_speed_fr_radps") == fl
    rl = healthy_turn.last("WHEEL_SPEED", "wheel_speed_rl_radps")
    assert crossed.last("WHEEL_SPEED", "wheel_speed_rl_radps") == rl


def test_an_inverted_steering_turns_the_car_the_other_way(healthy_turn):
    inverted = Rig(CarFaults(steering_sign=-1)).drive(1.0, **TURN)
    assert healthy_turn.last("STEER_MEAS", "steer_angle_rad") == pytest.approx(0.2, abs=0.003)
    assert inverted.last("STEER_MEAS", "steer_angle_rad") == pytest.approx(-0.2, abs=0.003)
    assert inverted.last("IMU_GYRO", "gyro_z_radps") == pytest.approx(-healthy_turn.last("IMU_GYRO", "gyro_z_radps"),
                                                                      rel=0.02)


def test_a_servo_with_a_smaller_lock_stops_short():
    command = 0.4                                        # within the car's lock
    assert PARAMS.steering.max_road_wheel_rad >= command
    full = Rig().drive(0.5, steer=command)
    short = Rig(CarFaults(servo_lock_rad=0.25)).drive(0.5, steer=command)
    assert full.last("STEER_MEAS", "steer_angle_rad") == pytest.approx(command, abs=0.003)
    assert short.last("STEER_MEAS", "steer_angle_rad") == pytest.approx(0.25, abs=0.003)
    wider = PARAMS.steering.max_road_wheel_rad + 0.1
    with pytest.raises(ConfigError, match=rf"faults.servo_lock_rad {wider:g}: expected at most the car's "
                                          rf"max_road_wheel_rad {PARAMS.steering.max_road_wheel_rad:g}"):
        EmulatedCar(PARAMS, EmulatorConfig(faults=CarFaults(servo_lock_rad=wider)), CODEC)


def test_a_sagging_battery_reads_low_under_load_and_flags_it():
    faults = CarFaults(battery_sag_full_throttle_V=1.0, battery_sag_full_brake_V=0.4)
    healthy = Rig().drive(0.5, throttle=1.0)
    sagging = Rig(faults).drive(0.5, throttle=1.0)
    assert healthy.last("CAR_STATUS", "battery_V") == pytest.approx(7.4, abs=0.05)
    assert healthy.last("CAR_STATUS", "fault_low_battery") == 0
    assert sagging.last("CAR_STATUS", "battery_V") == pytest.approx(6.4, abs=0.05)
    assert sagging.last("CAR_STATUS", "fault_low_battery") == 1       # below the firmware's 6.6 V
    # the ESC pushes less on the lower voltage
    assert sagging.car.outputs.speed_mps - 2.0 < 0.9 * (healthy.car.outputs.speed_mps - 2.0)
    braking = Rig(faults).drive(0.3, brake=0.5)
    assert braking.last("CAR_STATUS", "battery_V") == pytest.approx(7.2, abs=0.05)
    coasting = Rig(faults).drive(0.3)
    assert coasting.last("CAR_STATUS", "battery_V") == pytest.approx(7.4, abs=0.05)


def test_an_edge_counting_encoder_is_quantised_at_low_speed():
    """20 edges a turn over 20 ms: steps of 2 pi / (20 x 0.02 s) = 15.7 rad/s. Rolling at 0.2 m/s (6 rad/s)
    it reads 0 or one step, averaging to the truth; the healthy sensor reads the speed itself."""
    faults = CarFaults(encoder_counts_per_rev=20, encoder_window_s=0.02)
    step = 2 * math.pi / (20 * 0.02)
    slow = Rig(faults, speed_mps=0.2).drive(1.0, throttle=0.05)
    readings = np.array([f["wheel_speed_fl_radps"] for f in slow.frames["WHEEL_SPEED"][-100:]])
    truth = slow.car.outputs.wheel_speed_radps[0]
    assert 0 < truth < step
    assert set(np.round(readings / step).astype(int)) <= {0, 1} and (readings == 0).any() and (readings > 0).any()
    np.testing.assert_allclose(readings / step, np.round(readings / step), atol=0.02)
    assert readings.mean() == pytest.approx(truth, rel=0.2)
    healthy = Rig(speed_mps=0.2).drive(1.0, throttle=0.05)
    assert len({f["wheel_speed_fl_radps"] for f in healthy.frames["WHEEL_SPEED"][-100:]}) > 5


BAD = [
    ({"imu_yaw_rad": 4.0}, r"faults.imu_yaw_rad must be a finite number in \[-3.14159, 3.14159\] rad"),
    ({"imu_offset_m": (0.1, 0.0)}, r"faults.imu_offset_m: expected \[\] or three finite offsets"),
    ({"imu_offset_m": (2.0, 0.0, 0.0)}, r"faults.imu_offset_m: expected \[\] or three finite offsets within \+-1 m"),
    ({"wheel_speed_swap": ("fl", "xx")}, r"faults.wheel_speed_swap: expected \[\] or two different wheels of fl, fr"),
    ({"wheel_speed_swap": ("fl", "fl")}, r"faults.wheel_speed_swap: expected \[\] or two different wheels"),
    ({"steering_sign": 0}, r"faults.steering_sign: expected 1 or -1, got 0"),
    ({"servo_lock_rad": -0.1}, r"faults.servo_lock_rad must be a finite number in \[0, 1.5708\] rad"),
    ({"battery_sag_full_throttle_V": -1.0}, r"faults.battery_sag_full_throttle_V must be a finite number in \[0, 10\]"),
    ({"encoder_counts_per_rev": -3}, r"faults.encoder_counts_per_rev must be a finite number in \[0, 100000\]"),
]


@pytest.mark.parametrize("kwargs,message", BAD)
def test_a_bad_fault_setting_is_one_line(kwargs, message):
    with pytest.raises(ConfigError, match=message) as err:
        CarFaults(**kwargs)
    assert "\n" not in str(err.value)


def test_faults_load_from_the_settings_file(tmp_path):
    path = tmp_path / "car.toml"
    path.write_text("[faults]\nimu_yaw_rad = 3.14159\nwheel_speed_swap = [\"rl\", \"rr\"]\nsteering_sign = -1\n")
    cfg = EmulatorConfig.load(path)
    assert cfg.faults == CarFaults(imu_yaw_rad=3.14159, wheel_speed_swap=("rl", "rr"), steering_sign=-1)
    path.write_text("[faults]\nsteering_sign = 2\n")
    with pytest.raises(ConfigError, match=r"car.toml.*steering_sign: expected 1 or -1, got 2"):
        EmulatorConfig.load(path)
    assert EmulatorConfig().faults.healthy
