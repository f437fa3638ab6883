"""The emulated car beside the rig's loop: started with a run, watched while it runs, stopped after it.

    with process_car(params, rate_scale, speed_mps, on_exit=stop.set) as link:   # the default
        outcome = session.run(spec, bus=link.bus)    # link.car.pid, link.transport
    with emulated_car(params, BusConfig.parse("virtual:rig"), rate_scale, speed_mps) as car:   # explicit
        outcome = session.run(spec, bus=bus)         # car.error: what stopped the car, if anything
    outcome = run_with_car(spec, stop, emulate=True, car_speed_mps=speed)   # either, bus opened here

The car is another process by default, as a real car is another device (rig.hil.car_process): it cannot
take the loop's interpreter lock (in a thread it cost the loop its budget: p99 wake lateness 560-890 us,
overruns ~10x cyclictest's late wake-ups). The link is python-can `serial` over a pty pair of its own
(rig.hil.transport) unless the run's bus is `socketcan` (vcan in the guest), where the car joins that
channel. `EmulatedCarThread` (car_mode "thread") runs the car in a thread of this interpreter on a
python-can `virtual` bus, for tests that look inside the car (its firmware state, its brake torque).
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

import can

import sim
from firmware_proto.busio import Receiver
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run as run_emulator
from firmware_proto.firmware import FirmwareConfig
from rig.hil import session as session_mod
from rig.hil.busconfig import BusConfig
from rig.hil.car_process import CarProcess, CarProcessError
from rig.hil.loop import StopFlag
from rig.hil.scheduler import RealtimeRequest, apply_realtime
from rig.hil.transport import open_pty_bus

CAR_MODES = ("process", "thread")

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


@dataclass
class CarLink:
    """A car process and the rig's end of the link to it."""

    car: CarProcess
    bus: object  # can.BusABC: the rig's end
    bus_config: BusConfig  # what run.json records for the rig's bus
    transport: str  # e.g. "python-can serial over pty /dev/pts/3"


@contextlib.contextmanager
def process_car(params: sim.VehicleParams, rate_scale: float = 1.0, speed_mps: float | None = None,
                realtime: RealtimeRequest | None = None, on_exit: Callable[[str], None] | None = None,
                bus_config: BusConfig | None = None, start_timeout_s: float = 120.0, **config):
    """The emulated car in a child process for the duration of the block, on a fresh pty link (python-can
    `serial`), or on `bus_config` if it is a bus that crosses processes (socketcan). `on_exit(reason)` is
    called if the car exits on its own (crash) while the block runs."""
    emu_config = EmulatorConfig(rate_scale=rate_scale, initial_speed_mps=speed_mps or 0.0, **config)
    hold = None
    if bus_config is not None and bus_config.interface == "socketcan":
        bus = bus_config.open()
        car_bus, rig_cfg, transport = bus_config, bus_config, f"python-can socketcan on {bus_config.channel}"
    else:
        bus, channel = open_pty_bus("serial")
        # the rig keeps the car's end open too: a car that dies is reported by its exit (on_exit, with its
        # status and stderr), not as a read error on the rig's end of the pty
        hold = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        car_bus = BusConfig(interface="serial", channel=channel)
        rig_cfg, transport = BusConfig(interface="serial", channel="/dev/ptmx"), f"python-can serial over pty {channel}"
    car = CarProcess(params, emu_config, car_bus, realtime, start_timeout_s=start_timeout_s)
    receiver = Receiver(bus)

    def drain() -> None:
        with contextlib.suppress(can.CanError, OSError, ValueError):
            receiver.recv(0.01)

    try:
        car.start(on_exit)
        yield CarLink(car, bus, rig_cfg, transport)
    finally:
        car.stop(while_waiting=drain)
        bus.shutdown()
        if hold is not None:
            os.close(hold)


def run_with_car(spec: session_mod.RunSpec, stop: StopFlag | None = None, emulate: bool = False,
                 car_speed_mps: float | None = None, signals=contextlib.nullcontext, car_mode: str = "process",
                 announce: Callable[[str], None] | None = None, firmware_core: str = "python",
                 firmware: FirmwareConfig | None = None) -> session_mod.Outcome:
    """One run of `spec`, with the emulated car beside it if asked: in another process (car_mode
    "process": on the run's bus if it is socketcan, else on a pty link of its own) or in a thread on the
    run's bus ("thread", a `virtual` bus), running the firmware reference (`firmware_core` "python") or
    the C core ("c"), with `firmware` settings (None: the car's defaults). `signals`: a context manager
    that routes the process's signals to `stop` for the run; `announce(text)` hears which car and transport
    the run uses.
    Raises BusOpenError, CarProcessError (the car did not start)."""
    if car_mode not in CAR_MODES:
        raise ValueError(f"car_mode must be one of {CAR_MODES}, got {car_mode!r}")
    stop = stop or StopFlag()
    car_rt = dataclasses.replace(spec.loop.realtime, cpu=None)
    car_config = {"firmware": firmware} if firmware is not None else {}
    if emulate:  # the emulated car drives its own parameter set (spec.driven_car), the model's by default
        spec = dataclasses.replace(spec, driven_car=spec.driven_car or spec.car, emulated=True,
                                   driven_car_source=spec.driven_car_source or spec.car_source)
    if emulate and car_mode == "process":
        with process_car(spec.driven_car, spec.loop.rate_scale, car_speed_mps, realtime=car_rt, on_exit=stop.set,
                         bus_config=spec.bus, firmware_core=firmware_core, **car_config) as link:
            if announce is not None:
                announce(f"emulated car: process {link.car.pid} (on the bus after {link.car.startup_s:.1f} s), "
                         f"{link.transport}")
            extra = {**spec.extra, "emulated_car": {"mode": "process", "pid": link.car.pid,
                                                    "transport": link.transport, "firmware": firmware_core}}
            run_spec = dataclasses.replace(spec, bus=link.bus_config, extra=extra)
            with signals():
                outcome = session_mod.run(run_spec, bus=link.bus, stop=stop)
            car = link.car
        if car.exit_status not in (0, None) and not outcome.result.ok:
            outcome.emulator_error = CarProcessError(car.describe_exit())
        return outcome
    bus = spec.bus.open()
    try:
        car_ctx = emulated_car(spec.driven_car, spec.bus, spec.loop.rate_scale, car_speed_mps, realtime=car_rt,
                               firmware_core=firmware_core, **car_config) \
            if emulate else contextlib.nullcontext()
        with car_ctx as car, signals():
            if car is not None and announce is not None:
                announce(f"emulated car: a thread of this process, python-can virtual on {spec.bus.channel}")
            outcome = session_mod.run(spec, bus=bus, stop=stop)
        if car is not None and car.error is not None:
            outcome.emulator_error = car.error
            log.error("the emulated car stopped: %s: %s", type(car.error).__name__, car.error)
        return outcome
    finally:
        bus.shutdown()
