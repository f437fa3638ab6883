"""A deterministic closed loop for the rig's RigLoop: the emulated car (clock-free EmulatedCar) and the
loop on one simulated monotonic clock, no threads, no real time.

The clock moves only when the loop waits on the bus: `recv(timeout)` delivers the next car frame once
the clock reaches its arrival (car tick time + `latency_ns`), or moves the clock by the timeout (a poll,
timeout 0, costs `poll_ns`). Reading the clock inside a tick does not move it, so the same loop logic
gives the same frames, the same trace and the same timing columns however many times it reads the
clock: a refactor of the hot path that keeps the rules keeps every byte (tests/rig/hil/test_loop_golden.py).
"""
from __future__ import annotations

import functools
import hashlib
from collections import deque

import can
import numpy as np

import sim
from firmware_proto.emulator import EmulatedCar, EmulatorConfig

CAR_PERIOD_NS = 1_000_000


class World:
    """The simulated clock, the car and the rig's end of the bus."""

    def __init__(self, params: sim.VehicleParams, speed_mps: float, latency_ns: int = 180_000,
                 poll_ns: int = 2_000, t0_ns: int = 10_000_000_000, drop_imu_every: int | None = None):
        self.now = t0_ns
        self.t0 = t0_ns
        # its session tokens and challenges from a fixed seed (the firmware draws them from the OS's source)
        self.car = EmulatedCar(params, EmulatorConfig(initial_speed_mps=speed_mps), token_seed=17)
        self.latency_ns = latency_ns
        self.drop_imu_every = drop_imu_every  # a car that misses a sample (both IMU frames) every N ticks
        self.dropped = 0
        self.poll_ns = poll_ns
        self.next_car_ns = t0_ns + CAR_PERIOD_NS
        self.queue: deque[tuple[int, can.Message]] = deque()
        self.sent: list[tuple[int, int, bytes]] = []  # (t, id, data) the rig sent
        self.received: list[tuple[int, int, bytes]] = []

    def clock(self) -> int:
        return self.now

    def _advance_car(self, until_ns: int) -> None:
        while self.next_car_ns <= until_ns:
            drop = self.drop_imu_every and self.car.ticks % self.drop_imu_every == self.drop_imu_every - 1
            for msg in self.car.tick():
                if drop and msg.arbitration_id in (0x100, 0x101):
                    self.dropped += 1
                    continue
                self.queue.append((self.next_car_ns + self.latency_ns, msg))
            self.next_car_ns += CAR_PERIOD_NS

    def recv(self, timeout_s: float | None = 0.0) -> can.Message | None:
        wait = round((timeout_s or 0.0) * 1e9)
        target = self.now + (wait if wait > 0 else self.poll_ns)
        self._advance_car(target)
        if self.queue and self.queue[0][0] <= target:
            arrival, msg = self.queue.popleft()
            self.now = max(self.now, arrival)
            self.received.append((self.now, msg.arbitration_id, bytes(msg.data)))
            return msg
        self.now = target
        return None

    def send(self, msg: can.Message, timeout=None) -> None:
        self.sent.append((self.now, msg.arbitration_id, bytes(msg.data)))
        self.car.receive(msg, (self.now - self.t0) * 1e-9)


class WorldBus(can.BusABC):
    """The rig's end of the World's bus (no file descriptor: the Receiver calls recv(timeout))."""

    def __init__(self, world: World):
        self.world = world
        super().__init__(channel="world")

    def _recv_internal(self, timeout):
        return self.world.recv(timeout), False

    def recv(self, timeout=None):
        return self.world.recv(timeout)

    def send(self, msg, timeout=None):
        self.world.send(msg, timeout)

    def fileno(self):
        raise NotImplementedError


class TraceSink:
    """Stands in for RunRecorder: keeps the frames.log calls and trace batches in memory."""

    def __init__(self):
        self.frames: list[tuple[int, int, bytes, bool]] = []
        self.batches: list[dict[str, np.ndarray]] = []

    def log_frame(self, msg: can.Message, t_ns: int, is_rx: bool) -> None:
        self.frames.append((t_ns, msg.arbitration_id, bytes(msg.data), is_rx))

    def write_trace(self, columns) -> None:
        self.batches.append({k: np.array(v, copy=True) for k, v in columns.items()})

    def write_rows(self, rows) -> None:
        from runformat.trace_schema import columns_of
        self.batches.append(columns_of(rows))

    def flush_frames(self) -> None:
        pass

    def trace(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate([b[k] for b in self.batches]) for k in self.batches[0]}


def run_world(monkeypatch, seconds: float = 1.0, controller: str = "pid-ltr", freeze_ns: int = 0,
              session_config=None, model_car=None, **world_options):
    """One deterministic run (connect, calibrate, arm, approach, a fishhook for `seconds`) on the World;
    returns (world, sink, result). `model_car`: the rig's parameter set, if not the world car's."""
    from rig.hil import loop as loop_mod, scheduler, session
    from rig.control.config import load_config
    from rig.control.controller import RolloverController
    params = sim.load_preset("scale10")
    speed = sim.car_speed_mps(params, 50 / 3.6)
    world = World(params, speed, **world_options)
    for mod in ("rig.hil.loop", "rig.hil.loop_rx", "rig.hil.loop_control", "rig.hil.loop_tx", "rig.hil.scheduler",
                "runformat.trace_schema"):
        monkeypatch.setattr(f"{mod}.now_ns", world.clock, raising=False)
    monkeypatch.setattr(scheduler, "wait_until", functools.partial(scheduler.wait_until, clock=world.clock))
    monkeypatch.setattr(scheduler, "apply_realtime", lambda request: {})
    def freeze_heap():  # the heap freeze's full collection takes `freeze_ns` of the clock
        world.now += freeze_ns
    monkeypatch.setattr(scheduler, "freeze_heap", freeze_heap)
    original_jobs = scheduler.SlackJobs.__init__
    monkeypatch.setattr(scheduler.SlackJobs, "__init__",
                        lambda self, max_defer_ns, clock=None: original_jobs(self, max_defer_ns, world.clock))
    params = model_car if model_car is not None else params
    config = load_config().for_car(params)
    ctrl = RolloverController(params, controller, config)
    sink = TraceSink()
    maneuver = sim.fishhook(params, speed, duration_s=seconds) if hasattr(sim, "fishhook") else \
        sim.steady_turn(params, speed, steer_rad=0.03, duration_s=seconds)
    rig_loop = loop_mod.RigLoop(WorldBus(world), params, ctrl, loop_mod.LoopConfig(), recorder=sink,
                                clock0_ns=world.t0)
    if session_config is None:  # the golden was recorded before the braked stop
        session_config = session.SessionConfig(braked_stop=session.BrakedStopConfig(enabled=False))
    program = session.Session(params, ctrl, maneuver, session_config, None, 1.0)
    bus = rig_loop.bus
    try:
        result = rig_loop.run(program)
    finally:
        bus.shutdown()
    world.loop = rig_loop
    return world, sink, result


def digest(world: World, sink: TraceSink) -> dict[str, str]:
    """SHA-256 per trace column, of the sent and received frame streams and of the frames.log calls."""
    out = {}
    for name, col in sink.trace().items():
        out[f"trace.{name}"] = hashlib.sha256(np.ascontiguousarray(col).tobytes()).hexdigest()
    for label, rows in (("sent", world.sent), ("received", world.received), ("log", sink.frames)):
        h = hashlib.sha256()
        for row in rows:
            h.update(repr(row).encode())
        out[f"frames.{label}"] = h.hexdigest()
    return out
