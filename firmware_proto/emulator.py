"""The emulated car: firmware, actuators, 8-DOF plant and sensors on a CAN bus, in real time.

    car = EmulatedCar(sim.load_preset("scale10"), EmulatorConfig())
    stats = run(bus, car, stop_event)          # until stop_event is set (or duration_s)

`EmulatedCar` is clock-free and deterministic: `receive(msg, t_s)` hands a frame to the firmware,
`tick()` advances everything by one plant step and returns the frames due. Each tick: firmware
update (watchdogs, demand) -> brakes, servo, drive -> plant step -> sensors record -> due frames.
`run` locks the ticks to a monotonic clock (sim time = wall time since start), waiting for frames
on the bus between ticks; if it falls more than max_lag_s behind it re-anchors and counts an overrun.

`rate_scale` scales every rate of the contract (plant ticks, frame rates) and stretches every
timeout by its inverse, so the car can run slower inside an emulated guest; the rig on the other
end must use the same scale. Tick rate = plant_rate_hz * rate_scale; every frame period must be
a whole number of ticks.

`faults` (the [faults] table, sensors.CarFaults) gives the car a real car's faults: an IMU turned or off
the CG, swapped wheel-speed channels and edge-counting encoders (applied by Sensors), an inverted
steering, a servo with a smaller lock and a battery that sags under load (applied here: the servo's
command and lock, the reported voltage and the ESC's torque). The default is a healthy car.

`firmware_core` picks the firmware: "python" (firmware.Firmware, the reference) or "c" (the C core of
firmware_proto/c/car_fw.c through firmware_proto.cfirmware, built on first use): the same frames in, the
same decisions and frames out (tests/firmware_proto/test_c_firmware.py), so the car on the bus runs what is flashed.
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np

import sim
from firmware_proto.actuators import Brakes, Drive, SteeringServo
from firmware_proto.busio import Receiver
from firmware_proto.codec import CarState, Codec, Fault, FrameSpec, Transmitter
from firmware_proto.firmware import Firmware, FirmwareConfig
from firmware_proto.rx_check import RxResult
from firmware_proto.sensors import FRAME_SIGNALS, CarFaults, SensorConfig, Sensors
from rollover.settings import ConfigError, bounded, check_fields, load_toml, require


FIRMWARE_CORES = ("python", "c")


class PlantDiverged(sim.RunFailed, RuntimeError):
    """The plant state became non-finite (the car rolled over beyond the model's reach)."""


@dataclass(frozen=True)
class EmulatorConfig:
    """Rates, start speed, drive strength and lag tolerance of the emulated car; firmware and sensors."""

    plant_rate_hz: float = field(default=1000.0, metadata=bounded(
        100.0, 20_000.0, "Hz", "the plant's tick; the car's own stable step is checked too"))
    rate_scale: float = field(default=1.0, metadata=bounded(
        0.02, 1.0, "", "1 is the real car's contract; below 0.02 its 20 ms brake watchdog stretches past 1 s"))
    initial_speed_mps: float = field(default=0.0, metadata=bounded(0.0, 100.0, "m/s", "a car's speed"))
    drive_max_accel_mps2: float = field(default=3.0, metadata=bounded(0.0, 50.0, "m/s^2", "an ESC's drive, up to 5 g"))
    max_lag_s: float = field(default=0.05, metadata=bounded(
        1e-3, 1.0, "s", "how far the car may fall behind the clock before it counts an overrun"))
    firmware_core: str = "python"
    firmware: FirmwareConfig = FirmwareConfig()
    sensors: SensorConfig = SensorConfig()
    faults: CarFaults = CarFaults()   # a real car's faults to reproduce (sensors.CarFaults); none by default

    def __post_init__(self):
        check_fields(self)
        require(self.firmware_core in FIRMWARE_CORES, "firmware_core", " or ".join(FIRMWARE_CORES), self.firmware_core)

    @classmethod
    def load(cls, path: str | Path) -> EmulatorConfig:
        """From a TOML file with optional [firmware], [sensors] (and [sensors.accel], ...) and [faults] tables."""
        return load_toml(cls, path, what="emulator config file")


@dataclass(frozen=True)
class RunStats:
    """What a real-time run did."""

    ticks: int
    sim_time_s: float
    frames_sent: int
    frames_received: int
    frames_rejected: int
    send_errors: int
    overruns: int
    max_lag_s: float
    state: CarState
    plant_steps: int = 0  # calls of EmulatedCar.tick: a late car catches up several ticks in one step, and
    #                       sends each frame due in them once, so a frame due every tick is sent once a step
    given_up_s: float = 0.0  # real time the car gave up at its overruns: its clock ran that much behind the wall,
    #                          so each of its timeouts took up to that much longer in real time


class EmulatedCar:
    """Firmware + actuators + plant + sensors of one car, advanced one fixed tick at a time."""

    def __init__(self, params: sim.VehicleParams, config: EmulatorConfig = EmulatorConfig(),
                 codec: Codec | None = None, *, token_seed: int | None = None):
        """`token_seed` fixes the firmware's session tokens and challenges (deterministic tests only)."""
        self.params = params
        self.config = config
        self.codec = codec if codec is not None else Codec()
        self.tick_rate_hz = config.plant_rate_hz * config.rate_scale
        self.dt_s = 1.0 / self.tick_rate_hz
        self.c_core = config.firmware_core == "c"
        if self.c_core:
            from firmware_proto.cfirmware import CFirmware  # builds the host library on first use
            self.firmware = CFirmware(config.firmware, self.codec, start_s=0.0, rate_scale=config.rate_scale,
                                      token_seed=token_seed)
        else:
            self.firmware = Firmware(config.firmware, self.codec, start_s=0.0, rate_scale=config.rate_scale,
                                     token_seed=token_seed)
        faults = config.faults
        steering = params.steering
        if faults.servo_lock_rad > 0.0:
            if faults.servo_lock_rad > steering.max_road_wheel_rad:
                raise ConfigError(f"faults.servo_lock_rad {faults.servo_lock_rad:g}: expected at most the car's "
                                  f"max_road_wheel_rad {steering.max_road_wheel_rad:g} (a smaller lock)")
            steering = replace(steering, max_road_wheel_rad=faults.servo_lock_rad)
        self.faults = faults
        self.brakes = Brakes(params.brake, self.dt_s)
        self.servo = SteeringServo(steering, self.dt_s)
        self.drive = Drive(params, config.drive_max_accel_mps2)
        self.sensors = Sensors(config.sensors, faults=faults)
        self.model = sim.Model(params)
        self.tx = Transmitter(self.codec)
        self.schedule = [(spec, self._period_ticks(spec)) for spec in self.codec.sent_by("CAR")]
        self.ticks = 0
        self.t_s = 0.0
        self.state = self.model.initial_state(config.initial_speed_mps)
        self.inputs = sim.Inputs()
        self.outputs = self.model.outputs(self.state, self.inputs)
        self.sensors.record(0.0, self.outputs, self.servo.angle_rad)
        self._warm_up()

    def _warm_up(self) -> None:
        """Pay the one-off costs (numba kernels, cantools codecs) now rather than in the first ticks."""
        self.model.step(self.state, self.inputs, self.dt_s)
        self.brakes.step(np.zeros(4))  # a zero command leaves a released brake released
        for spec, _ in self.schedule:
            self.codec.decode(self.codec.encode(spec.name, dict.fromkeys(spec.signals, 0.0), 0))

    def _period_ticks(self, spec: FrameSpec) -> int:
        """A frame's period in ticks (scaled rates), which must be a whole number >= 1."""
        ticks = spec.period_s / self.config.rate_scale * self.tick_rate_hz
        if ticks < 1 - 1e-9 or abs(ticks - round(ticks)) > 1e-6:
            raise ConfigError(f"frame {spec.name}: period {spec.period_s / self.config.rate_scale:g} s is not a "
                              f"whole number of plant ticks at {self.tick_rate_hz:g} Hz; expected plant_rate_hz "
                              f"to be a multiple of every frame rate")
        return int(round(ticks))

    def receive(self, msg: can.Message, t_s: float) -> RxResult | Fault | None:
        """Hand a received frame to the firmware at car time t_s (the C core returns only the fault)."""
        return self.firmware.receive(msg, t_s)

    def tick(self, steps: int = 1) -> list[can.Message]:
        """Advance `steps` plant ticks under one firmware decision; returns the frames due at the new time.

        A car that fell behind real time catches up in one call (the plant in one integration, each frame
        due in the span sent once, at the new time): its dynamics keep to the clock, it never bursts frames.
        """
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        demand = self.firmware.update(self.t_s)
        faults = self.faults
        for _ in range(steps):
            torque = self.brakes.step(demand.brake_duty)
            steer = self.servo.step(faults.steering_sign * demand.steer_rad)
        sag_V = faults.battery_sag_V(demand.throttle, demand.brake_duty)
        drive = self.drive.torque_Nm(demand.throttle)
        if sag_V and self.config.sensors.battery_V > 0:  # the ESC's torque falls with the pack's voltage
            drive = drive * max(1.0 - sag_V / self.config.sensors.battery_V, 0.0)
        inputs = sim.Inputs(steer_rad=steer, brake_torque_Nm=torque, drive_torque_Nm=drive)
        state = self.model.step(self.state, inputs, steps * self.dt_s)
        if not np.all(np.isfinite(state)):
            raise PlantDiverged(f"plant state became non-finite at t = {self.t_s:.3f} s "
                                f"(roll {math.degrees(self.outputs.roll_rad):.1f} deg before)")
        before = self.ticks
        self.state, self.inputs = state, inputs
        self.ticks += steps
        self.t_s = self.ticks * self.dt_s
        self.outputs = self.model.outputs(state, inputs)
        self.sensors.record(self.t_s, self.outputs, steer, sag_V)
        return [self._frame(spec.name) for spec, period in self.schedule if self.ticks // period > before // period]

    def _frame(self, name: str) -> can.Message:
        """The next frame `name` with the current measured or status values."""
        if self.c_core:  # the C core packs its own frames, from the readings in raw units
            if name in FRAME_SIGNALS:
                return self.firmware.frame(name, self.t_s, self.sensors.values(name, self.t_s))
            if name == "CAR_STATUS":
                return self.firmware.frame(name, self.t_s, battery_V=self.sensors.battery_V(self.t_s))
            if name in ("CAR_DIAG", "FW_IDENT"):
                return self.firmware.frame(name, self.t_s)
            raise KeyError(f"the emulated car has no source for frame {name}")
        if name in FRAME_SIGNALS:
            values = self.firmware.sensor_values(name, self.sensors.values(name, self.t_s))
        elif name == "CAR_STATUS":
            values = self.firmware.status_values(self.t_s, self.sensors.battery_V(self.t_s))
        elif name == "CAR_DIAG":
            values = self.firmware.diag_values()
        elif name == "FW_IDENT":
            values = self.firmware.ident_values()
        else:
            raise KeyError(f"the emulated car has no source for frame {name}")
        return self.tx.message(name, values)


MAX_RX_PER_TICK = 256  # frames handled after a missed deadline, so a flood cannot stall the plant
MAX_CATCH_UP_TICKS = 16  # a later car gives up the lost time (an overrun) instead of one long step


def run(bus: can.BusABC, car: EmulatedCar, stop_event: threading.Event, *, duration_s: float | None = None,
        clock: Callable[[], float] = time.monotonic) -> RunStats:
    """Run `car` on `bus` in real time until stop_event is set or duration_s of car time has passed."""
    rx = Receiver(bus)
    t0 = clock()
    sent = received = send_errors = overruns = plant_steps = 0
    max_lag = given_up = 0.0
    while not stop_event.is_set() and (duration_s is None or car.t_s < duration_s - 1e-9):
        deadline = t0 + car.t_s + car.dt_s
        late_rx = 0
        while True:  # receive until the deadline; when late, still drain what has arrived (bounded)
            remaining = deadline - clock()
            if remaining <= 0:
                if late_rx >= MAX_RX_PER_TICK:
                    break
                late_rx += 1
            msg = rx.recv(max(remaining, 0.0))
            if msg is None:
                if clock() >= deadline:
                    break
                continue
            received += 1
            car.receive(msg, clock() - t0)
        due = int((clock() - t0 - car.t_s) / car.dt_s)  # whole ticks the clock has passed
        steps = min(max(due, 1), MAX_CATCH_UP_TICKS)
        if duration_s is not None:
            steps = max(1, min(steps, round((duration_s - car.t_s) / car.dt_s)))
        plant_steps += 1
        for msg in car.tick(steps):
            try:
                bus.send(msg)
                sent += 1
            except can.CanError:
                send_errors += 1
        lag = clock() - (t0 + car.t_s)
        max_lag = max(max_lag, lag)
        if lag > car.config.max_lag_s:
            t0 += lag
            given_up += lag
            overruns += 1
    return RunStats(car.ticks, car.t_s, sent, received, car.firmware.rx.totals().rejected, send_errors, overruns,
                    max_lag, car.firmware.state, plant_steps, given_up)
