"""The rig's fixed-rate CAN loop: car frames in, rollover controller, brake/drive/heartbeat frames out.

    loop = RigLoop(bus, params, controller, LoopConfig(rate_hz=1000), recorder=rec)
    result = loop.run(program)          # program.plan(view) -> TickPlan, once per tick (rig.session)

Between ticks the loop waits in the bus's receive until just before the deadline (rig.scheduler), so
every frame is stamped with the monotonic clock as it arrives, checked (ID, length, CRC, range, counter:
firmware_proto.rx_check) and logged. Each tick: drain what is left, build the sensor frame from the
newest accepted IMU and wheel frames, step the controller (estimator, law, allocation) on every new IMU
sample, ask the program for the maneuver's steering, throttle and phase, send BRAKE_CMD first, then
DRIVE_CMD, RIG_HEARTBEAT and any RIG_COMMAND at their DBC rates, record the tick, and spend the slack
on deferred work (handing trace batches to the record writer process, flushing frames.log).

Safety: sensor data stale or invalid for more than `stale_ticks` sensor periods releases the brakes
(zero duty) and records an event; no valid frame from the car for `car_lost_s` ends the run. Ctrl-C
(KeyboardInterrupt or StopFlag), an E-stop request, a bus error or an exception all end in the same
shutdown: zero brakes, DISARM (or ESTOP), wait briefly for the car to confirm, close the record.
"""
from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Protocol

import can
import numpy as np

import sim
from firmware_proto.codec import CarState, Codec, Fault, RigCommand, RigState, Transmitter
from firmware_proto.rx_check import RxChecker, RxCounts
from rig import scheduler
from rig.control.controller import RolloverController, Tick
from rig.estimation import SensorFrame
from rig.record import RunRecorder
from rig.trace_schema import DICTIONARIES, TraceBuffer
from rig.scheduler import Deadlines, PhaseLock, RealtimeRequest, SlackJobs, now_ns
from rig.timing import TimingBudget, summarize

IMU_FRAMES = ("IMU_ACCEL", "IMU_GYRO")
SENSOR_FRAMES = ("IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED")
TIMING_COLUMNS = ("tick", "t_mono_s", "wake_lateness_s", "compute_s", "overrun", "skipped_deadlines",
                  "sensor_age_s", "sensor_to_brake_s")
_PHASE_CODE = {name: {v: i for i, v in enumerate(values)} for name, values in DICTIONARIES.items()}
_NO_DUTY = np.zeros(4)


class SessionAbort(RuntimeError):
    """The program ends the run early for a reason the run record should carry (car refused ARM, ...)."""


@dataclass(frozen=True)
class LoopConfig:
    """Rate, waiting, phase lock, safety limits and batching of the loop (SI units)."""

    rate_hz: float = 1000.0
    rate_scale: float = 1.0  # the car's rate scale: frame rates x scale, timeouts / scale
    spin_s: float = 250e-6
    phase_lock: bool = True
    phase_guard_s: float = 150e-6
    phase_quantile: float = 0.99  # the tick comes phase_guard_s after this quantile of the IMU arrivals
    stale_ticks: int = 5
    car_lost_s: float = 0.25  # at rate scale 1 (stretched by 1 / rate_scale, like every timeout)
    batch_s: float = 0.1
    max_rx_per_tick: int = 64
    shutdown_s: float = 0.1
    realtime: RealtimeRequest = RealtimeRequest()
    budget: TimingBudget = TimingBudget()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"loop rate_hz must be > 0, got {self.rate_hz!r}")
        if not 0 < self.rate_scale <= 1:
            raise ValueError(f"loop rate_scale must be in (0, 1], got {self.rate_scale!r}")
        if not 0 <= self.spin_s <= 0.5 / self.rate_hz:
            raise ValueError(f"loop spin_s must be in [0, half a period = {0.5 / self.rate_hz:g} s], got "
                             f"{self.spin_s!r} (a spin of the whole period starves the CPU, and SCHED_FIFO throttles it)")
        if not 0 <= self.phase_guard_s < 1.0 / self.rate_hz:
            raise ValueError(f"loop phase_guard_s must be in [0, one period), got {self.phase_guard_s!r}")
        if not 0 < self.phase_quantile < 1:
            raise ValueError(f"loop phase_quantile must be in (0, 1), got {self.phase_quantile!r}")
        if self.stale_ticks < 1 or self.max_rx_per_tick < 1:
            raise ValueError("loop stale_ticks and max_rx_per_tick must be >= 1")
        for name in ("car_lost_s", "batch_s", "shutdown_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"loop {name} must be > 0 s, got {getattr(self, name)!r}")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TickView:
    """What the program sees at one tick."""

    tick: int
    deadline_ns: int
    t_mono_s: float  # deadline since the run's time origin
    period_s: float
    car_state: CarState | None  # from the latest accepted CAR_STATUS
    car_status: Mapping[str, float] | None
    sensors_valid: bool
    fresh: bool  # a new IMU sample this tick
    frame: SensorFrame | None
    estimate: object | None  # rig.estimation.Estimate of the latest controller step
    speed_mps: float  # estimated speed (nan before the first step)


@dataclass(frozen=True)
class TickPlan:
    """What the program asks for at one tick."""

    phase: str
    steer_rad: float = 0.0
    throttle: float = 0.0
    controller_active: bool = False
    rig_state: int = RigState.IDLE
    command: int | None = None  # a RigCommand to send (as soon as its minimum interval allows)
    maneuver_phase: str = "none"
    speed_target_mps: float = math.nan
    start_maneuver: bool = False  # this tick's deadline is the maneuver's t = 0
    send_drive: bool = True  # False: a human drives, the rig sends no DRIVE_CMD
    done: bool = False


class Program(Protocol):
    def plan(self, view: TickView) -> TickPlan: ...


class StopFlag:
    """A thread-safe request to stop the loop (Ctrl-C handler, operator, tests), with its reason."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""
        self.estop = False

    def set(self, reason: str, estop: bool = False) -> None:
        """Ask the loop to stop (the first reason wins; an E-stop request always sticks)."""
        if not self._event.is_set():
            self.reason = reason
        self.estop = self.estop or estop
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()


class Disarm:
    """The shutdown program: zero brakes and steering, DISARM (or ESTOP) until the car confirms."""

    def __init__(self, estop: bool):
        self.estop = estop
        self.sent = False

    def plan(self, view: TickView) -> TickPlan:
        target = (CarState.ESTOP,) if self.estop else (CarState.DISARMED, CarState.ESTOP, CarState.BOOT)
        confirmed = self.sent and view.car_state in target
        command = None
        if not self.sent or (view.tick % 25 == 0 and not confirmed):
            command = RigCommand.ESTOP if self.estop else RigCommand.DISARM
            self.sent = True
        return TickPlan(phase="stop", rig_state=RigState.FAULT if self.estop else RigState.IDLE,
                        command=command, done=confirmed)


@dataclass
class LoopResult:
    """How a run ended and what it measured."""

    status: str  # "complete" or "aborted: <reason>"
    ticks: int
    timing: dict
    frames: dict
    safety: list
    car_state: str | None
    t0_mono_ns: int | None
    realtime: dict
    phase_lock: dict
    error: BaseException | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return self.status == "complete"


class _Arrivals:
    """Newest accepted frames the controller uses, with their monotonic arrival times."""

    def __init__(self):
        self.values: dict[str, Mapping[str, float]] = {}
        self.counter: dict[str, int] = {}
        self.arrival_ns: dict[str, int] = {}
        self.new = {name: False for name in IMU_FRAMES}  # a frame since the last controller step
        self.newest_imu_ns = 0


class RigLoop:
    """One run of the fixed-rate loop on one bus."""

    def __init__(self, bus: can.BusABC, params: sim.VehicleParams, controller: RolloverController,
                 config: LoopConfig = LoopConfig(), *, recorder: RunRecorder | None = None,
                 codec: Codec | None = None, stop: StopFlag | None = None,
                 clock0_ns: int | None = None):
        self.bus = bus
        self.params = params
        self.controller = controller
        self.config = config
        self.recorder = recorder
        self.codec = codec if codec is not None else Codec()
        self.stop = stop if stop is not None else StopFlag()
        self.clock0_ns = clock0_ns if clock0_ns is not None else (recorder.clock0.mono_ns if recorder else now_ns())
        self.rx = RxChecker(self.codec, receiver="RIG", rate_scale=config.rate_scale)
        self.tx = Transmitter(self.codec)
        self.period_ns = config.period_ns
        self.period_s = self.period_ns * 1e-9
        self.imu_period_s = self.codec.spec("IMU_GYRO").period_s / config.rate_scale
        self.every = {name: self._every(name) for name in ("DRIVE_CMD", "RIG_HEARTBEAT")}
        self.command_interval_ns = round(self.codec.spec("RIG_COMMAND").min_interval_s / config.rate_scale * 1e9)
        self.stale_limit_ns = round(config.stale_ticks * max(self.period_s, self.imu_period_s) * 1e9)
        self.car_lost_ns = round(config.car_lost_s / config.rate_scale * 1e9)
        lock_ok = config.phase_lock and abs(self.imu_period_s * config.rate_hz - 1.0) < 0.01
        self.phase_lock = PhaseLock(self.period_ns, round(config.phase_guard_s * 1e9),
                                    quantile=config.phase_quantile) if lock_ok else None
        self.batch_rows = max(1, round(config.batch_s * config.rate_hz))
        self.jobs = SlackJobs(max_defer_ns=round(0.5 * config.batch_s * 1e9))
        self.tx_counts: dict[str, int] = {}
        self.safety: list[dict] = []
        self.car_state: CarState | None = None
        self.car_status: Mapping[str, float] | None = None
        self.t0_ns: int | None = None
        self._reset_run_state()

    def _every(self, name: str) -> int:
        """A frame's DBC period (scaled) in whole ticks, at least 1."""
        return max(1, round(self.codec.spec(name).period_s / self.config.rate_scale * self.config.rate_hz))

    def _reset_run_state(self) -> None:
        self.arrivals = _Arrivals()
        self.buffer = TraceBuffer(self.batch_rows)
        self.timing_batches: list[dict[str, np.ndarray]] = []
        self.tick = 0
        self.last_step: Tick | None = None
        self.last_step_imu_ns = 0
        self.last_frame: SensorFrame | None = None
        self.steps_this_tick = 0
        self.step_age_s = math.nan
        self.last_gyro_counter: int | None = None
        self.last_gyro_ns = 0
        self.stale_since_ns: int | None = None
        self.safety_released = False
        self.last_car_frame_ns: int | None = None
        self._skipped_now = 0
        self.pending_command: int | None = None
        self.last_command_ns = -(1 << 62)
        self.rx_this_tick = 0
        self.rejected_this_tick = 0

    # ---- frames in -------------------------------------------------------------------------------

    def _on_frame(self, msg: can.Message, t_ns: int) -> None:
        """Stamp, log and check one received frame; keep it if accepted."""
        if self.recorder is not None:
            self.recorder.log_frame(msg, t_ns, is_rx=True)
        self.rx_this_tick += 1
        result = self.rx.check(msg, (t_ns - self.clock0_ns) * 1e-9)
        if not result.ok:
            self.rejected_this_tick += result.fault is not Fault.NOT_VALID  # intact, supervision not VALID yet
            return
        name = result.name
        a = self.arrivals
        a.values[name] = result.decoded.values
        a.counter[name] = result.decoded.counter
        a.arrival_ns[name] = t_ns
        self.last_car_frame_ns = t_ns
        if name in IMU_FRAMES:
            a.new[name] = True
            a.newest_imu_ns = max(a.newest_imu_ns, t_ns)
            if a.new["IMU_GYRO"] and a.new["IMU_ACCEL"]:
                self._step(t_ns)  # the sample is complete: compute now, while waiting for the deadline
        elif name == "CAR_STATUS":
            self.car_status = result.decoded.values
            self.car_state = CarState(int(result.decoded.values["state"]))

    def _drain(self) -> None:
        """Receive whatever is queued (bounded per tick, so a flood cannot stall the loop)."""
        for _ in range(self.config.max_rx_per_tick):
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return
            self._on_frame(msg, now_ns())

    def _sensor_frame(self) -> SensorFrame | None:
        """The controller's input from the newest accepted IMU and wheel-speed frames."""
        v = self.arrivals.values
        if not all(name in v for name in SENSOR_FRAMES):
            return None
        acc, gyr, whl = v["IMU_ACCEL"], v["IMU_GYRO"], v["WHEEL_SPEED"]
        return SensorFrame(
            gyro_radps=np.array([gyr["gyro_x_radps"], gyr["gyro_y_radps"], gyr["gyro_z_radps"]]),
            accel_mps2=np.array([acc["accel_x_mps2"], acc["accel_y_mps2"], acc["accel_z_mps2"]]),
            wheel_speed_radps=np.array([whl[f"wheel_speed_{w}_radps"] for w in sim.WHEELS]))

    def _step(self, t_ns: int) -> None:
        """One controller step on the newest IMU sample (estimator, law, allocation), if the data is valid."""
        a = self.arrivals
        t_s = (t_ns - self.clock0_ns) * 1e-9
        if not all(self.rx.valid(n, t_s) for n in SENSOR_FRAMES):
            return
        frame = self._sensor_frame()
        if frame is None:
            return
        start = now_ns()
        self.last_step = self.controller.step(frame, self._sample_dt_s(a.arrival_ns["IMU_GYRO"]))
        self.last_step_imu_ns = a.newest_imu_ns
        self.last_frame = frame
        self.step_age_s = (start - a.newest_imu_ns) * 1e-9
        self.steps_this_tick += 1
        a.new = dict.fromkeys(a.new, False)

    def _sample_dt_s(self, t_ns: int) -> float:
        """Time since the previous IMU sample the controller used: counter steps x the sample period."""
        counter = self.arrivals.counter["IMU_GYRO"]
        gap_s = (t_ns - self.last_gyro_ns) * 1e-9
        if self.last_gyro_counter is None or gap_s > 8 * self.imu_period_s:
            steps = 1 if self.last_gyro_counter is None else max(1, round(gap_s / self.imu_period_s))
        else:
            steps = (counter - self.last_gyro_counter) % 16 or 16
        self.last_gyro_counter, self.last_gyro_ns = counter, t_ns
        return steps * self.imu_period_s

    # ---- frames out ------------------------------------------------------------------------------

    def _send(self, name: str, values: Mapping[str, float]) -> int:
        """Encode, send and log one frame; returns the monotonic time it was handed to the bus."""
        msg = self.tx.message(name, values)
        self.bus.send(msg)
        t = now_ns()
        self.tx_counts[name] = self.tx_counts.get(name, 0) + 1
        if self.recorder is not None:
            self.recorder.log_frame(msg, t, is_rx=False)
        return t

    def _send_brakes(self, duty: np.ndarray) -> int:
        d = np.clip(duty, 0.0, 1.0)
        return self._send("BRAKE_CMD", {"brake_duty_fl": d[0], "brake_duty_fr": d[1],
                                        "brake_duty_rl": d[2], "brake_duty_rr": d[3]})

    # ---- the tick --------------------------------------------------------------------------------

    def _safety(self, t_ns: int, valid: bool, fresh: bool) -> bool:
        """Track stale/invalid sensor data; True while the brakes must be released."""
        if valid and fresh:
            self.stale_since_ns = None
            if self.safety_released:
                self.safety_released = False
                self._event(t_ns, "sensors_recovered", "fresh valid IMU and wheel-speed frames again")
            return False
        if self.stale_since_ns is None:
            self.stale_since_ns = t_ns
        if not self.safety_released and t_ns - self.stale_since_ns > self.stale_limit_ns and self.last_step:
            self.safety_released = True
            why = [n for n in SENSOR_FRAMES if not self.rx.valid(n, (t_ns - self.clock0_ns) * 1e-9)]
            self._event(t_ns, "brakes_released_stale_sensors",
                        f"no fresh valid sensor data for {(t_ns - self.stale_since_ns) * 1e-6:.1f} ms"
                        + (f" (invalid: {', '.join(why)})" if why else " (no new IMU sample)"))
        return self.safety_released

    def _event(self, t_ns: int, event: str, detail: str) -> None:
        self.safety.append({"t_mono_s": (t_ns - self.clock0_ns) * 1e-9,
                            "t_s": None if self.t0_ns is None else (t_ns - self.t0_ns) * 1e-9,
                            "tick": self.tick, "event": event, "detail": detail})

    def _tick(self, program: Program, deadlines: Deadlines) -> TickPlan:
        """One tick at deadlines.deadline_ns; returns the program's plan."""
        deadline = deadlines.deadline_ns
        wake = now_ns()
        self._drain()
        a = self.arrivals
        t_rel_s = (deadline - self.clock0_ns) * 1e-9
        valid = all(self.rx.valid(n, (wake - self.clock0_ns) * 1e-9) for n in SENSOR_FRAMES)
        if a.new["IMU_GYRO"]:
            self._step(wake)  # an IMU_GYRO without its IMU_ACCEL: step on the newest accelerometer frame
        fresh = self.steps_this_tick > 0
        frame = self.last_frame if fresh else None
        age = self.step_age_s if fresh else math.nan
        self.steps_this_tick = 0
        released = self._safety(wake, valid, fresh)
        est = self.last_step.estimate if self.last_step is not None else None
        view = TickView(self.tick, deadline, t_rel_s, self.period_s, self.car_state, self.car_status, valid,
                        fresh, frame, est, est.speed_mps if est is not None else math.nan)
        plan = program.plan(view)
        if plan.start_maneuver and self.t0_ns is None:
            self.t0_ns = deadline
        active = plan.controller_active and not released and self.last_step is not None
        duty = self.last_step.command.duty if active else _NO_DUTY
        t_brake = self._send_brakes(duty)
        if plan.command is not None:
            self.pending_command = int(plan.command)
        if plan.send_drive and self.tick % self.every["DRIVE_CMD"] == 0:
            self._send("DRIVE_CMD", {"steer_cmd_rad": plan.steer_rad, "throttle": plan.throttle})
        if self.pending_command is not None and wake - self.last_command_ns >= self.command_interval_ns:
            token = self.car_status["session_token"] if self.car_status is not None else 0  # echoed: see firmware
            self.last_command_ns = self._send("RIG_COMMAND", {"command": self.pending_command, "session_token": token})
            self.pending_command = None
        if self.tick % self.every["RIG_HEARTBEAT"] == 0:
            self._send("RIG_HEARTBEAT", {"rig_state": int(plan.rig_state), "estop": float(self.stop.estop)})
        end = now_ns()
        self._record(deadline, wake, end, t_brake, age, plan, valid, fresh, active, released, duty)
        if self.last_car_frame_ns is not None and wake - self.last_car_frame_ns > self.car_lost_ns:
            raise SessionAbort(f"lost the car: no valid frame for {(wake - self.last_car_frame_ns) * 1e-9:.3f} s")
        return plan

    def _record(self, deadline, wake, end, t_brake, age, plan, valid, fresh, active, released, duty) -> None:
        """One trace row; a full batch goes to the slack jobs."""
        b = self.buffer
        i, c = b.n, b.columns
        step = self.last_step
        est = step.estimate if step is not None else None
        c["tick"][i] = self.tick
        c["t_mono_s"][i] = (deadline - self.clock0_ns) * 1e-9
        c["t_s"][i] = math.nan if self.t0_ns is None else (deadline - self.t0_ns) * 1e-9
        c["wake_lateness_s"][i] = (wake - deadline) * 1e-9
        c["compute_s"][i] = (end - wake) * 1e-9
        c["overrun"][i] = end > deadline + self.period_ns
        c["skipped_deadlines"][i] = self._skipped_now
        c["sensor_age_s"][i] = age
        c["sensor_to_brake_s"][i] = (t_brake - self.last_step_imu_ns) * 1e-9 if step is not None else math.nan
        c["phase"][i] = _PHASE_CODE["phase"].get(plan.phase, 0)
        c["maneuver_phase"][i] = _PHASE_CODE["maneuver_phase"].get(plan.maneuver_phase, 0)
        c["car_state"][i] = -1 if self.car_state is None else int(self.car_state)
        c["sensors_valid"][i] = valid
        c["sensors_fresh"][i] = fresh
        c["controller_active"][i] = active
        c["brakes_released_by_safety"][i] = released
        c["rx_frames"][i] = min(self.rx_this_tick, 32767)
        c["rx_rejected"][i] = min(self.rejected_this_tick, 32767)
        self.rx_this_tick = self.rejected_this_tick = 0
        v = self.arrivals.values
        for frame_name, signals in _MEASURED.items():
            values = v.get(frame_name)
            for s in signals:
                c[_COLUMN_OF.get(s, s)][i] = values[s] if values is not None else math.nan
        if est is not None:
            c["roll_est_rad"][i] = est.roll_rad
            c["roll_rate_est_radps"][i] = est.roll_rate_radps
            c["yaw_rate_est_radps"][i] = est.yaw_rate_radps
            c["ay_est_mps2"][i] = est.ay_mps2
            c["speed_est_mps"][i] = est.speed_mps
            c["ltr_est"][i] = est.ltr
            req = step.request
            c["brake_request_Nm"][i] = req.torque_Nm * req.side if active else 0.0
            torque = step.command.torque_Nm if active else _NO_DUTY
        else:
            for name in _ESTIMATE_COLUMNS:
                c[name][i] = math.nan
            c["brake_request_Nm"][i] = 0.0
            torque = _NO_DUTY
        for k, w in enumerate(sim.WHEELS):
            c[f"brake_torque_cmd_{w}_Nm"][i] = torque[k]
            c[f"brake_duty_{w}"][i] = duty[k]
        c["steer_cmd_rad"][i] = plan.steer_rad
        c["throttle_cmd"][i] = plan.throttle
        c["speed_target_mps"][i] = plan.speed_target_mps
        b.n += 1
        if b.full:
            self._queue_batch()

    def _queue_batch(self) -> None:
        """Hand a full trace batch to the slack jobs: trace.arrow, frames.log flush, Rerun."""
        batch = self.buffer.take()
        self.timing_batches.append({k: batch[k] for k in TIMING_COLUMNS})
        if self.recorder is not None:
            self.jobs.add("trace batch", lambda: self.recorder.write_trace(batch))
            self.jobs.add("log flush", self.recorder.flush_frames)

    # ---- the run ---------------------------------------------------------------------------------

    def _run_program(self, program: Program, deadlines: Deadlines, max_ticks: int | None = None) -> None:
        """Tick the program on the deadline grid until it is done, stopped, or max_ticks pass."""
        spin = round(self.config.spin_s * 1e9)
        slack_end = max(spin, self.phase_lock.guard_ns if self.phase_lock else 0) + 100_000
        n = 0
        while max_ticks is None or n < max_ticks:
            scheduler.wait_until(deadlines.deadline_ns, self.bus, self._on_frame, spin)
            plan = self._tick(program, deadlines)
            newest = self.arrivals.newest_imu_ns
            self.tick += 1
            n += 1
            if plan.done or (self.stop.is_set() and not isinstance(program, Disarm)):
                return
            self.jobs.run(deadlines.deadline_ns + self.period_ns - slack_end)
            if self.phase_lock is not None and newest and newest > deadlines.deadline_ns - self.period_ns:
                deadlines.shift(self.phase_lock.observe(newest, deadlines.deadline_ns))
            self._skipped_now = deadlines.advance(now_ns())

    def _discard_backlog(self) -> int:
        """Drop frames queued before the run started (they belong to no tick of it); returns how many."""
        n = 0
        while self.bus.recv(timeout=0.0) is not None:
            n += 1
        return n

    def run(self, program: Program) -> LoopResult:
        """Run the program to its end (or until stopped), then shut down safely and close the record."""
        self.discarded_before_start = self._discard_backlog()
        realtime = scheduler.apply_realtime(self.config.realtime)
        scheduler.freeze_heap()
        deadlines = self.deadlines = Deadlines(self.period_ns, now_ns() + self.period_ns)
        status, error, bus_ok = "complete", None, True
        try:
            self._run_program(program, deadlines)
            if self.stop.is_set():
                status = f"aborted: {'E-stop' if self.stop.estop else 'stopped'}: {self.stop.reason}"
        except SessionAbort as exc:
            status = f"aborted: {exc}"
        except KeyboardInterrupt:
            self.stop.set("interrupted (Ctrl-C)")
            status = "aborted: interrupted (Ctrl-C)"
        except (can.CanError, OSError) as exc:
            status, bus_ok = f"aborted: bus error: {type(exc).__name__}: {exc}", False
        except Exception as exc:  # noqa: BLE001 - every failure must still disarm the car and close the record
            status, error = f"aborted: exception: {type(exc).__name__}: {exc}", exc
        if bus_ok:
            status = self._shutdown(deadlines, status)
        scheduler.restore_scheduling()
        return self._result(status, error, realtime)

    def _shutdown(self, deadlines: Deadlines, status: str) -> str:
        """Zero brakes and DISARM (ESTOP if requested) for up to shutdown_s, until the car confirms."""
        program = Disarm(estop=self.stop.estop)
        try:
            deadlines.advance(now_ns())
            ticks = round(self.config.shutdown_s / self.config.rate_scale * self.config.rate_hz)
            self._run_program(program, deadlines, max_ticks=max(2, ticks))
        except KeyboardInterrupt:
            pass
        except (can.CanError, OSError) as exc:
            return f"{status}; bus error while disarming: {exc}" if status == "complete" else status
        except SessionAbort:
            pass  # the car is gone: nothing left to disarm
        if self.car_state is not None and self.car_state not in (CarState.DISARMED, CarState.ESTOP, CarState.BOOT,
                                                                 CarState.FAILSAFE):
            self._event(now_ns(), "disarm_unconfirmed", f"car state after shutdown: {self.car_state.name}")
        return status

    def _result(self, status: str, error: BaseException | None, realtime: dict) -> LoopResult:
        """Flush the last batch, finish the deferred writes and summarise."""
        if self.buffer.n:
            self._queue_batch()
        try:
            self.jobs.run_all()
        except (OSError, ValueError) as exc:
            self._event(now_ns(), "record_error", str(exc))
        timing_cols = {k: np.concatenate([b[k] for b in self.timing_batches]) if self.timing_batches
                       else np.zeros(0) for k in TIMING_COLUMNS}
        timing = summarize(timing_cols, self.period_s, self.config.budget)
        timing["slack_jobs"] = {"ran": self.jobs.ran, "forced": self.jobs.forced,
                                "cost_us": {k: v / 1e3 for k, v in self.jobs.cost_ns.items()}}
        totals = self.rx.totals()
        frames = {
            "rx": {n: self.rx.status(n, 0.0).counts.accepted for n in self.rx.frames},
            "tx": dict(self.tx_counts),
            "rejected": {k: getattr(totals, k) for k in RxCounts.REJECTIONS},
            "not_valid": totals.not_valid, "gaps": totals.gaps,
            "lost": totals.lost, "timeouts": totals.timeouts,
            "discarded_before_start": self.discarded_before_start,
        }
        lock = {"enabled": self.phase_lock is not None, "shifted_us": self.deadlines.shifted_ns * 1e-3,
                "acquisitions": self.phase_lock.acquisitions if self.phase_lock else 0,
                "guard_us": self.config.phase_guard_s * 1e6}
        return LoopResult(status=status, ticks=self.tick, timing=timing, frames=frames, safety=list(self.safety),
                          car_state=self.car_state.name if self.car_state is not None else None,
                          t0_mono_ns=self.t0_ns, realtime=realtime, phase_lock=lock, error=error)


_MEASURED = {
    "IMU_GYRO": ("gyro_x_radps", "gyro_y_radps", "gyro_z_radps"),
    "IMU_ACCEL": ("accel_x_mps2", "accel_y_mps2", "accel_z_mps2"),
    "WHEEL_SPEED": tuple(f"wheel_speed_{w}_radps" for w in sim.WHEELS),
    "STEER_MEAS": ("steer_angle_rad",),
}
_COLUMN_OF = {"steer_angle_rad": "steer_meas_rad"}
_ESTIMATE_COLUMNS = ("roll_est_rad", "roll_rate_est_radps", "yaw_rate_est_radps", "ay_est_mps2", "speed_est_mps",
                     "ltr_est")
