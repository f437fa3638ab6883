"""Arming a real car: the check record `rig check` writes and `rig run` / `rig campaign` require, the operator's
confirmation, the low-battery rule of a campaign run, the bus-capacity warning and the human-driver refusal."""
import dataclasses
import os
import time
import types
from pathlib import Path

import pytest

import sim
from rig.hil.busconfig import BusConfig
from rig.cli import main
from rig.hil import bus_capacity
from rig.hil.check_record import (CheckItem, CheckRecord, CheckRefused, car_sha256, record_path, require_check,
                                  utc_now, write_record)

CAR_TOML = Path(sim.__file__).parent / "presets" / "scale10.toml"


def _record(car, source, ok=True, epoch=None, items=None):
    when, now = utc_now()
    items = items if items is not None else (CheckItem("frame IMU_GYRO", True, "1000 Hz"),
                                             CheckItem("tilt_right", ok, "reads +14 deg" if ok else "reversed"))
    return CheckRecord(car_name=car.name, car_source=source, car_sha256=car_sha256(car), checked_utc=when,
                       checked_epoch_s=now if epoch is None else epoch, bus="socketcan:can0", emulated=False,
                       firmware_version="0.1.0", firmware_sha256="x", battery_V=7.4, items=items)


@pytest.fixture
def car_file(tmp_path):
    path = tmp_path / "my_car.toml"
    path.write_text(CAR_TOML.read_text())
    return path


def test_a_passed_record_newer_than_the_car_file_arms(tmp_path, car_file):
    car = sim.load_car(str(car_file))
    write_record(_record(car, str(car_file)), tmp_path / "checks", car)
    assert "pass" in require_check(car, str(car_file), tmp_path / "checks")


@pytest.mark.parametrize("fault, says", [
    ("missing", "no check record for car 'scale10'"),
    ("failed", "the car's last check failed"),
    ("other_params", "is for other parameters"),
    ("older", "is older than the car file"),
    ("empty", "the car's last check failed"),
])
def test_a_car_without_a_good_record_is_refused(tmp_path, car_file, fault, says):
    car = sim.load_car(str(car_file))
    checks = tmp_path / "checks"
    if fault == "failed":
        write_record(_record(car, str(car_file), ok=False), checks, car)
    elif fault == "other_params":
        other = dataclasses.replace(car, mass=dataclasses.replace(car.mass, total_kg=2.6, sprung_kg=2.32566))
        write_record(dataclasses.replace(_record(car, str(car_file)), car_sha256=car_sha256(other)), checks, car)
    elif fault == "older":
        write_record(_record(car, str(car_file), epoch=time.time() - 3600), checks, car)
        os.utime(car_file)  # edited after the check
    elif fault == "empty":
        write_record(_record(car, str(car_file), items=()), checks, car)
    with pytest.raises(CheckRefused, match=says) as err:
        require_check(car, str(car_file), checks)
    assert "\n" not in str(err.value) and "rig check" in str(err.value)


def test_a_record_with_another_schema_is_named(tmp_path, car_file):
    car = sim.load_car(str(car_file))
    path = record_path(tmp_path, car)
    path.write_text('{"schema": "rig-run/3"}')
    with pytest.raises(CheckRefused, match="expected a check record of schema rig-check/1, got 'rig-run/3'"):
        require_check(car, str(car_file), tmp_path)


def test_rig_run_on_a_real_bus_refuses_without_a_record_or_a_terminal(tmp_path, car_file, capsys, monkeypatch):
    monkeypatch.setattr("sys.stdin", open(os.devnull))
    base = ["run", "--car", str(car_file), "--bus", "socketcan:rigtest0", "--runs-dir", str(tmp_path / "runs"),
            "--checks-dir", str(tmp_path / "checks")]
    assert main(base) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no check record" in err[0]
    car = sim.load_car(str(car_file))
    write_record(_record(car, str(car_file)), tmp_path / "checks", car)
    assert main(base) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not arming" in err[0] and "stdin is not" in err[0] and "--yes" in err[0]
    assert main([*base, "--yes"]) == 2  # past the gate: the bus itself does not exist here
    assert "cannot open CAN bus" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_the_operator_must_answer_y(tmp_path, car_file, capsys, monkeypatch):
    car = sim.load_car(str(car_file))
    write_record(_record(car, str(car_file)), tmp_path / "checks", car)
    monkeypatch.setattr("sys.stdin", types.SimpleNamespace(isatty=lambda: True))
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    argv = ["run", "--car", str(car_file), "--bus", "socketcan:rigtest0", "--checks-dir", str(tmp_path / "checks")]
    assert main(argv) == 2
    assert "the operator answered 'n'" in capsys.readouterr().err
    monkeypatch.setattr("builtins.input", lambda prompt: "y")
    assert main(argv) == 2 and "cannot open CAN bus" in capsys.readouterr().err  # armed would follow


def test_emulated_runs_need_no_record_or_confirmation():
    from rig.cli import build_parser, run_cmd
    args = build_parser().parse_args(["run", "--emulate"])
    spec = run_cmd.build_spec(args)
    assert not run_cmd.real_car(spec, emulate=True)
    assert not run_cmd.real_car(spec, emulate=False)  # virtual: this process's own bus, no real car on it
    real = dataclasses.replace(spec, bus=BusConfig.parse("socketcan:can0"))
    assert run_cmd.real_car(real, emulate=False) and not run_cmd.real_car(real, emulate=True)


def test_human_maneuver_says_what_it_needs(capsys):
    assert main(["run", "--maneuver", "human"]) == 2
    err = capsys.readouterr().err
    assert "DRIVE_CMD" in err and "radio" in err and len(err.strip().splitlines()) == 1


def test_slcan_cannot_keep_the_rate_and_socketcan_can():
    cap = bus_capacity.assess(BusConfig.parse("slcan:/dev/ttyUSB0@115200"))
    assert not cap.ok and cap.car_frames_per_s == 2511
    assert cap.uart_fraction_rx == pytest.approx(11520 / 51442) and "22%" in cap.message
    assert "gs_usb/candleLight" in cap.message and "190 us" in cap.message
    assert bus_capacity.assess(BusConfig.parse("socketcan:can0")).ok
    # slcan's ASCII frame: t + 3 ID digits + DLC + 2 per byte + CR
    assert bus_capacity.slcan_chars(8) == 22 and bus_capacity.slcan_chars(0) == 6


def test_a_campaign_run_that_starts_below_the_plans_battery_is_not_done(tmp_path, monkeypatch):
    from rig.campaign import campaign as camp
    from rig.cli import campaign_cmd
    plan_path = tmp_path / "plan.toml"
    plan_path.write_text('name = "b"\ncar = "scale10"\nmaneuvers = ["jturn"]\nspeeds_kph = [40.0]\n'
                         'controllers = ["none"]\nrepeats = 1\nseed = 1\nemulate_car = "scale10"\nmin_battery_V = 7.0\n')
    loaded = camp.load_plan(plan_path)
    result = types.SimpleNamespace(ok=True, status="complete", timing={"budget": {"within_budget": True}})

    def fake_run(battery):
        return lambda **kw: types.SimpleNamespace(result=result, run_dir=tmp_path / "r", emulator_error=None,
                                                   metadata={"battery_V_at_arm": battery})
    entry = camp.Entry("jturn-40kph-none-r1", "jturn", 40.0, "none", 1)
    execute = campaign_cmd.make_execute(loaded.plan, loaded, tmp_path)
    monkeypatch.setattr(campaign_cmd.harness, "run_with_car", fake_run(6.8))
    report = execute(entry)
    assert not report.done and "below the plan's min_battery_V 7 V" in report.status
    monkeypatch.setattr(campaign_cmd.harness, "run_with_car", fake_run(7.4))
    assert execute(entry).done
    # and the plan's minimum reaches the run's session, which refuses to arm below it
    assert camp.run_spec(loaded, entry, tmp_path).session.min_battery_V == 7.0


def test_a_real_campaign_is_refused_without_a_record_or_a_terminal(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("sys.stdin", open(os.devnull))
    plan_path = tmp_path / "plan.toml"
    plan_path.write_text('name = "r"\ncar = "scale10"\nmaneuvers = ["jturn"]\nspeeds_kph = [40.0]\n'
                         'controllers = ["none"]\nrepeats = 1\nseed = 1\nbus = "socketcan:rigtest0"\n')
    argv = ["campaign", str(plan_path), "--out", str(tmp_path / "c"), "--checks-dir", str(tmp_path / "checks"),
            "--no-report"]
    assert main(argv) == 2
    assert "no check record" in capsys.readouterr().err
    assert main([*argv, "--skip-check"]) == 2
    err = capsys.readouterr().err
    assert "not arming" in err and "--yes" in err


def test_plan_battery_limits_cover_1s_to_4s():
    from rig.campaign import campaign as camp
    from rollover.settings import ConfigError
    base = dict(name="b", car="scale10", maneuvers=("jturn",), speeds_kph=(40.0,), controllers=("none",), repeats=1,
                seed=1)
    assert camp.CampaignPlan(**base, min_battery_V=3.3).min_battery_V == 3.3  # 1S
    assert camp.CampaignPlan(**base, min_battery_V=14.0).min_battery_V == 14.0  # 4S
    with pytest.raises(ConfigError, match=r"min_battery_V: expected a number in \[3, 20\] V"):
        camp.CampaignPlan(**base, min_battery_V=2.0)
