"""`rig check` on the emulated car moved by the emulated hand: every frame against the DBC, the IMU at rest, the
guided signs; and the broken variants it must catch (a mounting the car file does not describe, a car moved
during the calibration, a wrong sign), each named in its item."""
import dataclasses
import math

import pytest

import sim
from rig.hil import harness
from rig.hil.busconfig import BusConfig
from rig.hil import check as chk
from rig.hil.check_emulated import EmulatedHand

# the emulated car shares this interpreter with the check; on a loaded 2-core machine it falls behind its rate,
# which the check would rightly fail: these tests judge the signs, at a generous rate tolerance
SETTINGS = chk.CheckSettings(rate_scale=0.25, rate_tolerance=0.9, step_timeout_s=4.0, listen_s=0.5, still_s=0.3)


def _check(model_car, driven=None, hand_options=None, settings=SETTINGS, steps=None):
    bus_config = BusConfig.parse(f"virtual:check-{id(model_car)}")
    with harness.emulated_car(driven or model_car, bus_config, settings.rate_scale) as worker:
        bus = bus_config.open()
        hand = EmulatedHand(worker.car, **(hand_options or {}))
        try:
            return chk.run_check(chk.Monitor(bus, model_car, rate_scale=settings.rate_scale), hand, settings,
                                 steps=steps)
        finally:
            hand.close()
            bus.shutdown()


def _items(outcome):
    return {i.name: i for i in outcome.items}


@pytest.fixture(scope="module")
def car():
    return sim.load_preset("scale10")


@pytest.mark.hil
def test_the_emulated_car_passes_every_check(car):
    outcome = _check(car)
    items = _items(outcome)
    assert outcome.passed, [f"{i.name}: {i.detail}" for i in outcome.items if not i.ok]
    assert outcome.firmware_version is not None and outcome.battery_V == pytest.approx(7.4, abs=0.05)
    for name in ("tilt_right", "tilt_right_gyro", "turn_left", "roll_forward", "steer_left", "spin_fl", "spin_rr"):
        assert items[name].ok and items[name].measured > 0, name
    assert {f"frame {n}" for n in ("IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED", "STEER_MEAS", "CAR_STATUS", "CAR_DIAG")} \
        <= set(items)
    assert any(line.startswith("IMU_GYRO") for line in outcome.frames)


@pytest.mark.hil
def test_an_imu_turned_otherwise_than_the_car_file_says_reverses_the_signs(car):
    """The car file says the board faces backwards (yaw pi); the emulated IMU is upright and forward: gravity
    still reads along z (the calibration cannot see a yaw), but tilting right reads left: the check names it."""
    backwards = dataclasses.replace(car, imu=dataclasses.replace(car.imu, mount_yaw_rad=math.pi))
    steps = tuple(s for s in chk.guided_steps(SETTINGS) if s.stimulus == "tilt_right")
    items = _items(_check(backwards, driven=car, steps=steps))
    assert items["imu_still"].ok
    assert not items["tilt_right"].ok and "sign is reversed" in items["tilt_right"].detail
    assert not items["tilt_right_gyro"].ok and "sign is reversed" in items["tilt_right_gyro"].detail


@pytest.mark.hil
def test_an_upside_down_mounting_fails_the_calibration(car):
    flipped = dataclasses.replace(car, imu=dataclasses.replace(car.imu, mount_roll_rad=math.pi))
    items = _items(_check(flipped, driven=car, steps=()))
    assert not items["imu_still"].ok and "180.0 deg" in items["imu_still"].detail


@pytest.mark.hil
def test_a_car_moved_during_the_calibration_is_refused(car):
    items = _items(_check(car, hand_options={"shake_still": True}, steps=()))
    assert not items["imu_still"].ok and "the car is moving" in items["imu_still"].detail


@pytest.mark.hil
def test_a_skipped_step_and_no_operator_fail_the_check(car):
    steps = tuple(s for s in chk.guided_steps(SETTINGS) if s.name == "steer_left")
    outcome = _check(car, hand_options={"skip": frozenset({"steer_left"})}, steps=steps)
    assert not outcome.passed and "skipped" in _items(outcome)["steer_left"].detail


def test_judge_names_a_reversed_sign_and_no_motion():
    step = next(s for s in chk.guided_steps() if s.name == "steer_left")
    sample = lambda steer: chk.Sample(0.0, None, steer)  # noqa: E731 - the measure reads steer_rad only
    assert chk.judge(step, [sample(0.3)]).ok
    reversed_ = chk.judge(step, [sample(-0.3)])
    assert not reversed_.ok and "sign is reversed" in reversed_.detail
    still = chk.judge(step, [sample(0.01)])
    assert not still.ok and "no motion" in still.detail


@pytest.mark.hil
def test_rig_check_cli_writes_a_record_rig_run_accepts(tmp_path, capsys):
    from rig.cli import main
    from rig.hil.check_record import read_record, record_path, require_check
    code = main(["check", "--emulate", "--checks-dir", str(tmp_path), "--step-timeout-s", "4", "--watch-s", "1"])
    out = capsys.readouterr().out
    live = out[out.index("--- "):out.index("still:")]  # the live table came first: every frame, its DBC rate
    assert all(f"{name} " in live for name in ("IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED", "CAR_STATUS", "CAR_DIAG"))
    assert "(DBC 250)" in live  # IMU at 1 kHz x rate scale 0.25
    record = read_record(record_path(tmp_path, sim.load_preset("scale10")))
    assert "verdict:" in out and "check record:" in out
    assert record.emulated and record.firmware_version and record.car_sha256
    # the verdict follows the record (the frame rates may fail on a loaded machine; the signs must pass)
    assert code == (0 if record.passed else 1)
    assert all(i.ok for i in record.items if not i.name.startswith("frame "))
    if record.passed:
        assert "pass" in require_check(sim.load_preset("scale10"), "scale10", tmp_path)


def test_rig_check_refuses_a_person_less_console(tmp_path, capsys, monkeypatch):
    import os
    from rig.cli import main
    monkeypatch.setattr("sys.stdin", open(os.devnull))
    assert main(["check", "--bus", "socketcan:rigtest0", "--checks-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "stdin is not a terminal" in err and "--yes" in err and len(err.strip().splitlines()) == 1
