"""rig.hil.session.clear_estop against the emulated car on the virtual bus: a car at rest leaves E-stop for DISARMED,
a rolling one refuses (fault_clear_refused) and stays in E-stop; both firmware cores."""
from __future__ import annotations

import threading
import uuid

import can
import pytest

import sim
from firmware_proto.codec import CarState, Codec, RigCommand, Transmitter
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run
from firmware_proto.sensors import SensorConfig
from rig.hil.session import clear_estop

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
