"""The emulated car beside the rig's loop: started with a run, watched while it runs, stopped after it.

    with emulated_car(params, BusConfig.parse("virtual:rig"), rate_scale, speed_mps) as car:
        outcome = session.run(spec, bus=bus)      # car.error: what stopped the car, if anything
    outcome = run_with_car(spec, stop, emulate=True, car_speed_mps=speed)   # the same, bus opened here

`EmulatedCarThread` runs firmware_proto.emulator in a thread of this interpreter on its own connection
to the bus (python-can `virtual` does not cross processes).
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading

import sim
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run as run_emulator
from rig import session as session_mod
from rig.busconfig import BusConfig
from rig.loop import StopFlag
from rig.scheduler import RealtimeRequest, apply_realtime

log = logging.getLogger(__name__)


class EmulatedCarThread:
    """The emulated car running in a thread on its own connection to a bus; `error` if it died."""

    def __init__(self, car: EmulatedCar, bus, stop: threading.Event, realtime: RealtimeRequest = RealtimeRequest()):
        self.car, self.bus, self.stop, self.realtime = car, bus, stop, realtime
        self.error: BaseException | None = None
        self.stats = None
        self.thread = threading.Thread(target=self._run, name="emulated-car", daemon=True)

    def _run(self) -> None:
        self.realtime_report = apply_realtime(self.realtime)
        try:
            self.stats = run_emulator(self.bus, self.car, self.stop)
        except BaseException as exc:  # noqa: BLE001 - reported by the caller (e.g. the plant diverged)
            self.error = exc


@contextlib.contextmanager
def emulated_car(params: sim.VehicleParams, bus_config: BusConfig, rate_scale: float = 1.0,
                 speed_mps: float | None = None, realtime: RealtimeRequest = RealtimeRequest(), **config):
    """Run the emulated car (firmware_proto.emulator) in a thread on the bus for the duration of the block."""
    emu_config = EmulatorConfig(rate_scale=rate_scale, initial_speed_mps=speed_mps or 0.0, **config)
    car = EmulatedCar(params, emu_config)
    car.model.step(car.state, car.inputs, car.dt_s)  # compile/load the plant kernel before the clock starts
    bus = bus_config.open()
    stop = threading.Event()
    worker = EmulatedCarThread(car, bus, stop, realtime)
    worker.thread.start()
    try:
        yield worker
    finally:
        stop.set()
        worker.thread.join(timeout=5.0)
        bus.shutdown()


def run_with_car(spec: session_mod.RunSpec, stop: StopFlag | None = None, emulate: bool = False,
                 car_speed_mps: float | None = None, signals=contextlib.nullcontext,
                 firmware_core: str = "python") -> session_mod.Outcome:
    """One run of `spec` on its bus, with the emulated car beside it if asked (`signals`: a context
    manager that routes the process's signals to `stop` for the run). Raises BusOpenError."""
    stop = stop or StopFlag()
    if emulate:  # the emulated car drives its own parameter set (spec.driven_car), the model's by default
        spec = dataclasses.replace(spec, driven_car=spec.driven_car or spec.car, emulated=True,
                                   driven_car_source=spec.driven_car_source or spec.car_source)
    bus = spec.bus.open()
    try:
        car_rt = dataclasses.replace(spec.loop.realtime, cpu=None)
        car_ctx = emulated_car(spec.driven_car, spec.bus, spec.loop.rate_scale, car_speed_mps, realtime=car_rt,
                               firmware_core=firmware_core) \
            if emulate else contextlib.nullcontext()
        with car_ctx as car, signals():
            outcome = session_mod.run(spec, bus=bus, stop=stop)
        if car is not None and car.error is not None:
            outcome.emulator_error = car.error
            log.error("the emulated car stopped: %s: %s", type(car.error).__name__, car.error)
        return outcome
    finally:
        bus.shutdown()
