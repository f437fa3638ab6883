"""rig.hil.session.clear_estop against the emulated car on the virtual bus: a car at rest leaves E-stop for DISARMED,
a rolling one refuses (fault_clear_refused) and stays in E-stop; both firmware cores. `rig car clear-estop`, the
operator's command for it, on the same car."""
from __future__ import annotations

import contextlib
import io
import threading
import uuid

import can
import pytest

import sim
from firmware_proto.codec import CarState, Codec, RigCommand, Transmitter
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run
from firmware_proto.sensors import SensorConfig
from rig.cli import main
from rig.hil.session import clear_estop

pytestmark = pytest.mark.hil  # the emulated car in real time on the virtual bus

PARAMS = sim.load_preset("scale10")


def _estopped_car_cleared(core: str, speed_mps: float):
    channel = f"clear-{uuid.uuid4().hex[:8]}"
    config = EmulatorConfig(initial_speed_mps=speed_mps, sensors=SensorConfig.ideal(), firmware_core=core)
    car = EmulatedCar(PARAMS, config, Codec())
    with can.Bus(interface="virtual", channel=channel) as car_bus, \
            can.Bus(interface="virtual", channel=channel) as rig_bus:
        stop = threading.Event()
        thread = threading.Thread(target=run, args=(car_bus, car, stop), daemon=True)
        thread.start()
        try:
            Transmitter(Codec()).send(rig_bus, "RIG_COMMAND", {"command": int(RigCommand.ESTOP), "session_token": 0})
            for _ in range(200):  # E-stop acts on any intact frame; wait for it in the car's state
                if car.firmware.state == CarState.ESTOP:
                    break
                stop.wait(0.01)
            assert car.firmware.state == CarState.ESTOP
            outcome = clear_estop(rig_bus, timeout_s=5.0)
        finally:
            stop.set()
            thread.join(timeout=10)
    return outcome, car


@pytest.mark.parametrize("core", ["python", "c"])
def test_clear_estop_disarms_a_car_at_rest(core):
    outcome, car = _estopped_car_cleared(core, 0.0)
    assert outcome.state == CarState.DISARMED and not outcome.refused
    assert car.firmware.state == CarState.DISARMED


@pytest.mark.parametrize("core", ["python", "c"])
def test_clear_estop_is_refused_while_the_car_rolls(core):
    outcome, car = _estopped_car_cleared(core, 3.0)
    assert outcome.state == CarState.ESTOP and outcome.refused
    assert car.firmware.state == CarState.ESTOP and car.firmware.clear_refused == "wheels turning"


@contextlib.contextmanager
def _estopped_car(speed_mps: float):
    """An emulated car (Python core) in E-stop on its own virtual channel: (channel, car)."""
    channel = f"clear-cli-{uuid.uuid4().hex[:8]}"
    config = EmulatorConfig(initial_speed_mps=speed_mps, sensors=SensorConfig.ideal())
    car = EmulatedCar(PARAMS, config, Codec())
    with can.Bus(interface="virtual", channel=channel) as car_bus, \
            can.Bus(interface="virtual", channel=channel) as rig_bus:
        stop = threading.Event()
        thread = threading.Thread(target=run, args=(car_bus, car, stop), daemon=True)
        thread.start()
        try:
            Transmitter(Codec()).send(rig_bus, "RIG_COMMAND", {"command": int(RigCommand.ESTOP), "session_token": 0})
            for _ in range(200):
                if car.firmware.state == CarState.ESTOP:
                    break
                stop.wait(0.01)
            assert car.firmware.state == CarState.ESTOP
            yield channel, car
        finally:
            stop.set()
            thread.join(timeout=10)


def _cli(channel: str, *extra: str) -> list[str]:
    return ["car", "clear-estop", "--bus", f"virtual:{channel}", "--timeout-s", "5", *extra]


def test_rig_car_clear_estop_disarms_a_car_at_rest_and_prints_its_state(capsys):
    with _estopped_car(0.0) as (channel, car):
        code = main(_cli(channel, "--yes"))
        state = car.firmware.state
    out = capsys.readouterr().out
    assert code == 0 and state == CarState.DISARMED
    assert "car state: DISARMED" in out and "refused" not in out


def test_rig_car_clear_estop_prints_the_refusal_of_a_rolling_car(capsys):
    with _estopped_car(3.0) as (channel, car):
        code = main(_cli(channel, "--yes"))
        state = car.firmware.state
    out = capsys.readouterr().out
    assert code == 1 and state == CarState.ESTOP
    assert "car state: ESTOP" in out and "refused the CLEAR" in out and "every wheel under 1 rad/s" in out


def test_rig_car_clear_estop_asks_first_and_sends_nothing_without_a_yes(capsys, monkeypatch):
    """No terminal and no --yes: one line, exit 2, the car still in E-stop; an operator's n is a refusal too."""
    with _estopped_car(0.0) as (channel, car):
        monkeypatch.setattr("sys.stdin", io.StringIO(""))
        assert main(_cli(channel)) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "not clearing" in err and "--yes" in err
        monkeypatch.setattr("sys.stdin", _Tty("n\n"))
        assert main(_cli(channel)) == 2
        assert "the operator answered 'n'" in capsys.readouterr().err
        assert car.firmware.state == CarState.ESTOP
        monkeypatch.setattr("sys.stdin", _Tty("y\n"))
        assert main(_cli(channel)) == 0
        assert car.firmware.state == CarState.DISARMED


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True
