"""The rig's fixed-rate CAN loop: car frames in, rollover controller, brake/drive/heartbeat frames out.

    loop = RigLoop(bus, params, controller, LoopConfig(rate_hz=1000), recorder=rec)
    result = loop.run(program)          # program.plan(view) -> TickPlan, once per tick (rig.hil.session)

Its parts: timing and deadlines (rig.hil.scheduler: Deadlines, PhaseLock, wait_until, SlackJobs), the
receive side (rig.hil.loop_rx), the controller side (rig.hil.loop_control), the transmit side (rig.hil.loop_tx) and
the trace row (runformat.trace_schema.TraceRowSlots, filled by column name); RigLoop ties them into ticks, the
run and its shutdown.

Between ticks the loop waits in the bus's receive until just before the deadline (rig.hil.scheduler), so
every frame is stamped with the monotonic clock as it arrives, checked (ID, length, CRC, range, counter:
firmware_proto.rx_check) and logged. Each tick: drain what is left, build the sensor frame from the
newest accepted IMU and wheel frames, step the controller (estimator, law, allocation) on every new IMU
sample, ask the program for the maneuver's steering, throttle and phase, send BRAKE_CMD first, then
DRIVE_CMD, RIG_HEARTBEAT and any RIG_COMMAND at their DBC rates, record the tick, and spend the slack
on deferred work (converting and handing trace batches to the record writer process, flushing
frames.log, the paced garbage collection: rig.hil.scheduler.GcPacer).

The hot path (bench/bench_tick.py by stage, bench/bench_loop.py against cyclictest): compute
per tick (wake to the last command frame) with the firmware car was p50 60-67 us / p99 161-246 us on a
quiet machine. The cuts: frames written into reused messages, packed again only when their values
change (firmware_proto.codec.FrameWriter: ~3 us a frame, was ~8-14); pyserial's per-call select() off
the pty link's writes and reads (rig.hil.transport.lean_serial: a BRAKE_CMD send 11 us at the median, was
32-44 us at load 2-4); the trace row filled by column name into a slotted row whose values come out in
the schema's order by one compiled tuple display (bench/bench_trace_row.py, the old positional tuple as
the baseline in the same run: by name / positional 0.91 per row, 0.96-0.97 per tick, at load 9-20),
assigned into the batch's structured array after the tick's commands (~1.6 us), the full batch handed to
the record writer as the array's bytes, its columns split in the writer's process (the slack job ~90 us
at the median at load 2.5-3, was 0.7 ms: converting and pickling 47 columns there was forced past its
deadline in 40 % of batches and made the next wake late: p99 wake lateness 620-630 us against 16-130 us
after, 140-146 overruns in 20 s against 33-54, alternated at load 2.4-7); the session's phase plans bound
once; garbage collection in the slack.
Measured at load 2-5 (another session's QEMU guest and a busy loop on the 2 cores): compute p50
32-41 us (main, same conditions: 57-85 us). tests/rig/hil/test_loop_golden.py holds the frames and the trace
bit for bit to main's for the same inputs.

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
from typing import NamedTuple, Protocol

import can
import numpy as np

import sim
from rollover.settings import ConfigError, bounded, check_fields
from firmware_proto.codec import CarState, Codec, RigCommand, RigState
from rig.hil import scheduler
from rig.control.controller import RolloverController
from rig.control.guard import ControllerGuard
from rig.control.estimation import SensorFrame
from rig.hil.loop_control import ControlSide, ControllerAbort, Freshness, StaleGuard
from rig.hil.loop_rx import IMU_FRAMES, SENSOR_FRAMES, ReceiveSide  # noqa: F401 (re-exported)
from rig.hil.loop_tx import Sent, TransmitSide
from rig.hil.record import RunRecorder
from rig.hil.scheduler import Deadlines, PhaseLock, RealtimeRequest, SlackJobs, now_ns
from rig.hil.timing import TimingBudget, distribution, summarize
from runformat.run import RunState, RunStatus
from runformat.trace_schema import PHASE_CODES, SessionPhase, TraceBuffer, TraceRowSlots

TIMING_COLUMNS = ("tick", "t_mono_s", "wake_lateness_s", "compute_s", "overrun", "skipped_deadlines",
                  "sensor_age_s", "sensor_to_brake_s")
_ZERO4 = (0.0,) * 4
# the frames whose signals are trace columns of the same names, and their values before the first frame
_TRACE_SIGNALS = {"IMU_GYRO": ("gyro_x_radps", "gyro_y_radps", "gyro_z_radps"),
                  "IMU_ACCEL": ("accel_x_mps2", "accel_y_mps2", "accel_z_mps2"),
                  "WHEEL_SPEED": tuple(f"wheel_speed_{w}_radps" for w in sim.WHEELS)}
_NAN_SIGNALS = {frame: dict.fromkeys(signals, math.nan) for frame, signals in _TRACE_SIGNALS.items()}
_PHASE = PHASE_CODES["phase"]
_MANEUVER_PHASE = PHASE_CODES["maneuver_phase"]


class SessionAbort(sim.RunFailed, RuntimeError):
    """The program ends the run early for a reason the run record should carry (car refused ARM, ...)."""


@dataclass(frozen=True)
class LoopConfig:
    """Rate, waiting, phase lock, safety limits and batching of the loop (SI units)."""

    rate_hz: float = field(default=1000.0, metadata=bounded(
        5.0, 5000.0, "Hz", "a Python tick takes 0.1-0.3 ms, so above 5 kHz no slack is left; and at "
        "least 250 x rate_scale"))
    rate_scale: float = field(default=1.0, metadata=bounded(  # frame rates x scale, timeouts / scale
        0.02, 1.0, "", "1 is the real car's contract; below 0.02 its 20 ms brake watchdog stretches past 1 s"))
    spin_s: float = field(default=250e-6, metadata=bounded(0.0, 1e-3, "s", "and at most half a period"))
    phase_lock: bool = True
    phase_guard_s: float = field(default=150e-6, metadata=bounded(0.0, 5e-3, "s", "and less than one period"))
    phase_quantile: float = field(default=0.99, metadata=bounded(  # the tick comes phase_guard_s after it
        0.0, 1.0, "", "a quantile of the IMU arrivals", lo_open=True, hi_open=True))
    stale_ticks: int = field(default=5, metadata=bounded(
        1, 50, "sensor periods", "stale sensor data releases the brakes after this; 50 ms at 1 kHz is under half "
        "the 1/10 car's 0.12 s roll period"))
    car_lost_s: float = field(default=0.25, metadata=bounded(  # at rate scale 1 (stretched by 1 / rate_scale)
        0.02, 1.0, "s", "CAR_STATUS comes every 10 ms, so one late frame must not lose the car; a car unheard "
        "for over 1 s has had 8 roll periods unsupervised"))
    batch_s: float = field(default=0.1, metadata=bounded(
        0.01, 1.0, "s", "trace rows per hand-off to the writer: below 10 ms the hand-off cost eats the slack, "
        "above 1 s a crash loses that much trace"))
    max_rx_per_tick: int = field(default=64, metadata=bounded(
        8, 4096, "frames", "the car sends up to 5 frames per 1 ms tick; thousands at a few us each overrun a tick"))
    shutdown_s: float = field(default=0.1, metadata=bounded(  # at rate scale 1 (stretched by 1 / rate_scale)
        0.02, 2.0, "s", "waiting for the car to confirm DISARM: two 10 ms CAR_STATUS periods at least; its own "
        "20 ms brake watchdog has released it long before 2 s"))
    realtime: RealtimeRequest = RealtimeRequest()
    budget: TimingBudget = TimingBudget()
    pace_gc: bool = True  # garbage collection in the slack, not at any point of a tick (rig.hil.scheduler.GcPacer)

    def __post_init__(self) -> None:
        check_fields(self, "loop")
        if self.rate_hz < 250.0 * self.rate_scale:
            raise ConfigError(f"loop.rate_hz must be at least 250 x rate_scale = {250.0 * self.rate_scale:g} Hz "
                              f"(BRAKE_CMD goes once a tick at most, and the car's 20 ms brake watchdog, / rate_scale, "
                              f"must see 5 of them), got {self.rate_hz!r}")
        if not self.spin_s <= 0.5 / self.rate_hz:
            raise ConfigError(f"loop.spin_s must be in [0, half a period = {0.5 / self.rate_hz:g} s], got "
                              f"{self.spin_s!r} (a spin of the whole period starves the CPU, and SCHED_FIFO throttles it)")
        if not self.phase_guard_s < 1.0 / self.rate_hz:
            raise ConfigError(f"loop.phase_guard_s must be in [0, one period = {1.0 / self.rate_hz:g} s), "
                              f"got {self.phase_guard_s!r}")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    def to_dict(self) -> dict:
        return asdict(self)


class TickView(NamedTuple):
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
    estimate: object | None  # rig.control.estimation.Estimate of the latest controller step
    speed_mps: float  # estimated speed (nan before the first step)


class TickPlan(NamedTuple):
    """What the program asks for at one tick (a NamedTuple: built every tick, ~1 us against ~5 us for a
    frozen dataclass; `plan._replace(...)` for a changed copy)."""

    phase: SessionPhase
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
    brake_floor: tuple[float, float, float, float] | None = None  # duties the brakes get at least (a braked stop)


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
        return TickPlan(phase=SessionPhase.STOP, rig_state=RigState.FAULT if self.estop else RigState.IDLE,
                        command=command, done=confirmed)


@dataclass
class LoopResult:
    """How a run ended and what it measured."""

    status: str  # run.json's status: "complete" or "aborted: <reason>" (`outcome` is it typed)
    ticks: int
    timing: dict
    frames: dict
    safety: list
    car_state: str | None
    t0_mono_ns: int | None
    realtime: dict
    phase_lock: dict
    car_firmware: str = ""  # the car's FW_IDENT (version and source hash), run.json's software.car_firmware
    error: BaseException | None = field(default=None, repr=False)

    @property
    def outcome(self) -> RunStatus:
        return RunStatus.parse(self.status)

    @property
    def ok(self) -> bool:
        return self.status == RunState.COMPLETE


class TickOutcome(NamedTuple):
    """What one tick did, for its trace row."""

    deadline_ns: int
    wake_ns: int
    end_ns: int  # the last command frame handed to the bus
    plan: TickPlan
    valid: bool  # every sensor frame fresh and accepted at the wake
    freshness: Freshness
    active: bool  # the controller's brake command was sent
    released: bool  # the stale-sensor guard held the brakes released
    sent: Sent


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
        self.period_ns = config.period_ns
        self.period_s = self.period_ns * 1e-9
        self.imu_period_s = self.codec.spec("IMU_GYRO").period_s / config.rate_scale
        self.stale_limit_ns = round(config.stale_ticks * max(self.period_s, self.imu_period_s) * 1e9)
        self.car_lost_ns = round(config.car_lost_s / config.rate_scale * 1e9)
        lock_ok = config.phase_lock and abs(self.imu_period_s * config.rate_hz - 1.0) < 0.01
        self.phase_lock = PhaseLock(self.period_ns, round(config.phase_guard_s * 1e9),
                                    quantile=config.phase_quantile) if lock_ok else None
        self.batch_rows = max(1, round(config.batch_s * config.rate_hz))
        self.jobs = SlackJobs(max_defer_ns=round(0.5 * config.batch_s * 1e9))
        self.gc = scheduler.GcPacer() if config.pace_gc else None
        self.tx = TransmitSide(bus, self.codec, config.rate_hz, config.rate_scale, recorder)
        for name, signals in _TRACE_SIGNALS.items():  # the trace row takes these frames' values by signal name
            missing = [s for s in signals if s not in self.codec.spec(name).signals]
            if missing:
                raise ValueError(f"frame {name}: the DBC has no signal {missing[0]!r}, a trace column of that name "
                                 f"(its signals: {', '.join(self.codec.spec(name).signals)})")
        self.safety: list[dict] = []
        self.t0_ns: int | None = None
        self._reset_run_state()

    def _reset_run_state(self) -> None:
        self.rx = ReceiveSide(self.bus, self.codec, self.config.rate_scale, self.clock0_ns, self.recorder)
        if not self.params.imu.aligned:
            self.rx.body_from_sensor = self.params.imu.body_from_sensor
        self.control = ControlSide(self.controller, self.rx, self.imu_period_s, self._controller_guard(),
                                   on_event=self._event)
        self.rx.on_sample = self.control.step
        self.guard = StaleGuard(self.stale_limit_ns)
        self.buffer = TraceBuffer(self.batch_rows)
        self.timing_batches: list[dict[str, np.ndarray]] = []
        self.tick = 0
        self._skipped_now = 0

    def _controller_guard(self) -> ControllerGuard | None:
        """The watch on a plain-Python controller (None for a built-in law: its compiled step is the loop's own)."""
        if getattr(self.controller, "user", None) is None:
            return None
        limits = self.config.budget.resolved(self.period_s)
        return ControllerGuard(self.controller.name, limits["max_controller_compute_s"],
                               limits["max_consecutive_controller_overruns"], self.params.brake.torque_max_Nm)

    @property
    def car_state(self) -> CarState | None:
        return self.rx.car_state

    # ---- the tick --------------------------------------------------------------------------------

    def _event(self, t_ns: int, event: str, detail: str) -> None:
        self.safety.append({"t_mono_s": (t_ns - self.clock0_ns) * 1e-9,
                            "t_s": None if self.t0_ns is None else (t_ns - self.t0_ns) * 1e-9,
                            "tick": self.tick, "event": event, "detail": detail})

    def _safety(self, t_ns: int, valid: bool, fresh: bool) -> bool:
        """Track stale/invalid sensor data; True while the brakes must be released."""
        change = self.guard.update(t_ns, valid, fresh, self.control.last_step is not None)
        if change == "recovered":
            self._event(t_ns, "sensors_recovered", "fresh valid IMU and wheel-speed frames again")
        elif change == "released":
            why = self.rx.invalid_sensor_frames(t_ns)
            self._event(t_ns, "brakes_released_stale_sensors",
                        f"no fresh valid sensor data for {(t_ns - self.guard.since_ns) * 1e-6:.1f} ms"
                        + (f" (invalid: {', '.join(why)})" if why else " (no new IMU sample)"))
        return self.guard.released

    def _tick(self, program: Program, deadlines: Deadlines) -> TickPlan:
        """One tick at deadlines.deadline_ns; returns the program's plan."""
        deadline = deadlines.deadline_ns
        wake = now_ns()
        rx, control = self.rx, self.control
        rx.drain(self.config.max_rx_per_tick, now_ns)
        valid = rx.sensors_valid(wake)
        fresh = control.take_tick(wake)
        released = self._safety(wake, valid, fresh.fresh)
        step = control.last_step
        est = step.estimate if step is not None else None
        view = TickView(self.tick, deadline, (deadline - self.clock0_ns) * 1e-9, self.period_s, rx.car_state,
                        rx.car_status, valid, fresh.fresh, fresh.frame, est,
                        est.speed_mps if est is not None else math.nan)
        plan = program.plan(view)
        if plan.start_maneuver and self.t0_ns is None:
            self.t0_ns = deadline
        active = plan.controller_active and not released and step is not None
        status = rx.car_status
        duty = step.command.duty.tolist() if active else _ZERO4
        if plan.brake_floor is not None and not released:  # the braked stop: the controller may ask for more
            duty = [max(a, b) for a, b in zip(duty, plan.brake_floor)]
        sent = self.tx.tick(self.tick, wake, duty, plan.command,
                            plan.send_drive, plan.steer_rad, plan.throttle, plan.rig_state, self.stop.estop,
                            session_token=int(status["session_token"]) if status is not None else 0,
                            challenge=rx.challenge)
        end = now_ns()
        self.tx.log_sent()
        self._record(TickOutcome(deadline_ns=deadline, wake_ns=wake, end_ns=end, plan=plan, valid=valid, freshness=fresh,
                                 active=active, released=released, sent=sent))
        if rx.last_car_frame_ns is not None and wake - rx.last_car_frame_ns > self.car_lost_ns:
            raise SessionAbort(f"lost the car: no valid frame for {(wake - rx.last_car_frame_ns) * 1e-9:.3f} s")
        return plan

    def _record(self, t: TickOutcome) -> None:
        """The tick's trace row, filled by column name (runformat.trace_schema.TraceRowSlots: a fresh row, every
        column set by its name, its values taken in the schema's order) from the newest frames' values (the
        DBC's signal names are the columns'), the estimate and the commands; a full batch goes to the slack
        jobs. tests/rig/hil/test_loop_golden.py holds every column to the recorded values;
        bench/bench_trace_row.py measures the per-tick cost against the positional tuple this replaced."""
        deadline, wake, end, plan, active = t.deadline_ns, t.wake_ns, t.end_ns, t.plan, t.active
        step = self.control.last_step
        rx = self.rx
        fresh = t.freshness
        car_state = rx.car_state
        frames, rejected = rx.take_counts()
        v = rx.values
        gyr = v.get("IMU_GYRO") or _NAN_SIGNALS["IMU_GYRO"]
        acc = v.get("IMU_ACCEL") or _NAN_SIGNALS["IMU_ACCEL"]
        whl = v.get("WHEEL_SPEED") or _NAN_SIGNALS["WHEEL_SPEED"]
        steer = v.get("STEER_MEAS")
        row = TraceRowSlots()
        row.tick = self.tick
        row.t_s = math.nan if self.t0_ns is None else (deadline - self.t0_ns) * 1e-9
        row.t_mono_s = (deadline - self.clock0_ns) * 1e-9
        row.wake_lateness_s = (wake - deadline) * 1e-9
        row.compute_s = (end - wake) * 1e-9
        row.overrun = end > deadline + self.period_ns
        row.skipped_deadlines = self._skipped_now
        row.sensor_age_s = fresh.age_s
        row.phase = _PHASE[plan.phase]
        row.maneuver_phase = _MANEUVER_PHASE.get(plan.maneuver_phase, 0)
        row.car_state = -1 if car_state is None else int(car_state)
        row.sensors_valid = t.valid
        row.sensors_fresh = fresh.fresh
        row.controller_active = active
        row.brakes_released_by_safety = t.released
        row.rx_frames = min(frames, 32767)
        row.rx_rejected = min(rejected, 32767)
        row.gyro_x_radps = gyr["gyro_x_radps"]
        row.gyro_y_radps = gyr["gyro_y_radps"]
        row.gyro_z_radps = gyr["gyro_z_radps"]
        row.accel_x_mps2 = acc["accel_x_mps2"]
        row.accel_y_mps2 = acc["accel_y_mps2"]
        row.accel_z_mps2 = acc["accel_z_mps2"]
        row.wheel_speed_fl_radps = whl["wheel_speed_fl_radps"]
        row.wheel_speed_fr_radps = whl["wheel_speed_fr_radps"]
        row.wheel_speed_rl_radps = whl["wheel_speed_rl_radps"]
        row.wheel_speed_rr_radps = whl["wheel_speed_rr_radps"]
        row.steer_meas_rad = steer["steer_angle_rad"] if steer is not None else math.nan
        if step is not None:
            est = step.estimate
            row.roll_est_rad = est.roll_rad
            row.roll_rate_est_radps = est.roll_rate_radps
            row.yaw_rate_est_radps = est.yaw_rate_radps
            row.ay_est_mps2 = est.ay_mps2
            row.speed_est_mps = est.speed_mps
            row.ltr_est = est.ltr
            # the latency of a brake frame that carries a new decision: on a tick without a fresh sample (the
            # car sent none in time) the frame repeats the last one, and its age is the car's lateness, which
            # sensors_fresh and sensor_age_s record (rig.hil.timing: samples_missed)
            row.sensor_to_brake_s = ((t.sent.brake_ns - self.control.last_step_imu_ns) * 1e-9 if fresh.fresh
                                     else math.nan)
        else:
            row.roll_est_rad = row.roll_rate_est_radps = row.yaw_rate_est_radps = math.nan
            row.ay_est_mps2 = row.speed_est_mps = row.ltr_est = row.sensor_to_brake_s = math.nan
        if step is not None and active:
            req = step.request
            row.brake_request_Nm = req.torque_Nm * req.side
            (row.brake_torque_cmd_fl_Nm, row.brake_torque_cmd_fr_Nm, row.brake_torque_cmd_rl_Nm,
             row.brake_torque_cmd_rr_Nm) = step.command.torque_Nm.tolist()
        else:
            row.brake_request_Nm = 0.0
            row.brake_torque_cmd_fl_Nm = row.brake_torque_cmd_fr_Nm = 0.0
            row.brake_torque_cmd_rl_Nm = row.brake_torque_cmd_rr_Nm = 0.0
        row.brake_duty_fl, row.brake_duty_fr, row.brake_duty_rl, row.brake_duty_rr = t.sent.duty
        row.steer_cmd_rad = plan.steer_rad
        row.throttle_cmd = plan.throttle
        row.speed_target_mps = plan.speed_target_mps
        self.buffer.append(row.values())
        if self.buffer.full:
            self._queue_batch()

    def _queue_batch(self) -> None:
        """Hand a full trace batch to the slack jobs: its conversion to columns (the timing summary's and
        trace.arrow's), the frames.log flush, Rerun."""
        buffer, self.buffer = self.buffer, TraceBuffer(self.batch_rows)
        self.jobs.add("trace batch", lambda: self._write_batch(buffer.rows()))
        if self.recorder is not None:
            self.jobs.add("log flush", self.recorder.flush_frames)
        if self.gc is not None:
            self.jobs.add("gc", self.gc.collect)

    def _write_batch(self, rows: np.ndarray) -> None:
        """The timing summary's columns kept, the rows' bytes to the record writer (~10 us; the columns are
        split in the writer's process)."""
        self.timing_batches.append({k: np.ascontiguousarray(rows[k]) for k in TIMING_COLUMNS})
        if self.recorder is not None:
            self.recorder.write_rows(rows)

    # ---- the run ---------------------------------------------------------------------------------

    def _run_program(self, program: Program, deadlines: Deadlines, max_ticks: int | None = None) -> None:
        """Tick the program on the deadline grid until it is done, stopped, or max_ticks pass."""
        spin = round(self.config.spin_s * 1e9)
        slack_end = max(spin, self.phase_lock.guard_ns if self.phase_lock else 0) + 100_000
        n = 0
        while max_ticks is None or n < max_ticks:
            scheduler.wait_until(deadlines.deadline_ns, self.rx.receiver, self.rx.on_frame, spin)
            plan = self._tick(program, deadlines)
            newest = self.rx.newest_imu_ns
            self.tick += 1
            n += 1
            if plan.done or (self.stop.is_set() and not isinstance(program, Disarm)):
                return
            self.jobs.run(deadlines.deadline_ns + self.period_ns - slack_end)
            if self.phase_lock is not None and newest and newest > deadlines.deadline_ns - self.period_ns:
                deadlines.shift(self.phase_lock.observe(newest, deadlines.deadline_ns))
            self._skipped_now = deadlines.advance(now_ns())

    def run(self, program: Program) -> LoopResult:
        """Run the program to its end (or until stopped), then shut down safely and close the record."""
        realtime = scheduler.apply_realtime(self.config.realtime)
        scheduler.freeze_heap()
        # after the freeze (its full collection takes 30-60 ms): the car's frames of that time are no tick's,
        # and drained by the first ticks, 64 a tick, they overran the run's first 3-10 ticks (a demo run broke
        # its budget on "10 consecutive overruns" at connect)
        self.rx.discard_backlog()
        if self.gc is not None:
            self.gc.start()
        try:
            return self._run(program, realtime)
        finally:
            if self.gc is not None:
                self.gc.stop()

    def _run(self, program: Program, realtime: dict) -> LoopResult:
        deadlines = self.deadlines = Deadlines(self.period_ns, now_ns() + self.period_ns)
        status, error, bus_ok = RunStatus(RunState.COMPLETE), None, True
        try:
            self._run_program(program, deadlines)
            if self.stop.is_set():
                status = RunStatus.aborted(f"{'E-stop' if self.stop.estop else 'stopped'}: {self.stop.reason}")
        except (SessionAbort, ControllerAbort) as exc:
            status = RunStatus.aborted(str(exc))
        except KeyboardInterrupt:
            self.stop.set("interrupted (Ctrl-C)")
            status = RunStatus.aborted("interrupted (Ctrl-C)")
        except (can.CanError, OSError) as exc:
            status, bus_ok = RunStatus.aborted(f"bus error: {type(exc).__name__}: {exc}"), False
        except Exception as exc:  # noqa: BLE001 - every failure must still disarm the car and close the record
            status, error = RunStatus.aborted(f"exception: {type(exc).__name__}: {exc}"), exc
        if bus_ok:
            status = self._shutdown(deadlines, status)
        scheduler.restore_scheduling()
        return self._result(status, error, realtime)

    def _shutdown(self, deadlines: Deadlines, status: RunStatus) -> RunStatus:
        """Zero brakes and DISARM (ESTOP if requested) for up to shutdown_s, until the car confirms."""
        program = Disarm(estop=self.stop.estop)
        if self.control.guard is not None:  # a plain-Python controller is not called while the car is disarmed
            self.control.halted = True
        try:
            deadlines.advance(now_ns())
            ticks = round(self.config.shutdown_s / self.config.rate_scale * self.config.rate_hz)
            self._run_program(program, deadlines, max_ticks=max(2, ticks))
        except KeyboardInterrupt:
            pass
        except (can.CanError, OSError) as exc:
            # a run that had completed did not end well: its car's disarm is unconfirmed
            return RunStatus.aborted(f"bus error while disarming: {exc}") if status.ok else status
        except SessionAbort:
            pass  # the car is gone: nothing left to disarm
        if self.car_state is not None and self.car_state not in (CarState.DISARMED, CarState.ESTOP, CarState.BOOT,
                                                                 CarState.FAILSAFE):
            self._event(now_ns(), "disarm_unconfirmed", f"car state after shutdown: {self.car_state.name}")
        return status

    def _result(self, status: RunStatus, error: BaseException | None, realtime: dict) -> LoopResult:
        """Flush the last batch, finish the deferred writes and summarise."""
        self.tx.log_sent()
        if self.buffer.n:
            self._queue_batch()
        try:
            self.jobs.run_all()
        except (OSError, ValueError) as exc:
            self._event(now_ns(), "record_error", str(exc))
        timing_cols = {k: np.concatenate([b[k] for b in self.timing_batches]) if self.timing_batches
                       else np.zeros(0) for k in TIMING_COLUMNS}
        guard = self.control.guard
        controller = None if guard is None else {**guard.summary(), "compute_s": distribution(guard.times_s)}
        timing = summarize(timing_cols, self.period_s, self.config.budget, controller=controller)
        timing["slack_jobs"] = {"ran": self.jobs.ran, "forced": self.jobs.forced,
                                "cost_us": {k: v / 1e3 for k, v in self.jobs.cost_ns.items()}}
        timing["gc"] = {"paced": self.gc is not None, "collections": self.gc.collections if self.gc else None}
        frames = self.rx.summary()
        frames = {"rx": frames.pop("rx"), "tx": dict(self.tx.counts), **frames}
        lock = {"enabled": self.phase_lock is not None, "shifted_us": self.deadlines.shifted_ns * 1e-3,
                "acquisitions": self.phase_lock.acquisitions if self.phase_lock else 0,
                "guard_us": self.config.phase_guard_s * 1e6}
        return LoopResult(status=str(status), ticks=self.tick, timing=timing, frames=frames, safety=list(self.safety),
                          car_state=self.car_state.name if self.car_state is not None else None,
                          t0_mono_ns=self.t0_ns, realtime=realtime, phase_lock=lock,
                          car_firmware=self.rx.car_firmware(), error=error)
