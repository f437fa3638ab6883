"""One rig run end to end: connect to the car, calibrate the IMU, arm, reach the entry speed, drive the
maneuver with the controller closed, disarm, and leave a complete run directory.

    spec = RunSpec(bus=BusConfig.parse("virtual:rig"), car=sim.load_preset("scale10"),
                   maneuver=sim.fishhook(car, speed_mps), controller="pid-ltr")
    outcome = run(spec)                 # -> Outcome(run_dir, result: LoopResult, metadata: run.json)

`Session` is the per-tick program of the loop (rig.hil.loop.Program): phases connect -> calibrate -> arm ->
approach -> maneuver -> brake -> stop. The calibration refuses a moving car or an IMU mounted otherwise than
the car file says (rig.control.estimation.check_still); arming refuses a low battery; after a scripted
maneuver the car is braked to a stop on a straight line (BrakedStopConfig) before it is disarmed. The
maneuver's steering comes from sim.ManeuverDriver, fed with the
estimated roll rate (the fishhook countersteers on it); the throttle holds the entry speed with a PI law
on the estimated speed while the maneuver says so. `maneuver=None` follows a human driver: the rig sends
no DRIVE_CMD and only brakes (the car's firmware must then take steering and throttle from its radio).
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

import firmware_proto
import sim
from firmware_proto.codec import CarState, RigCommand, RigState
from rollover.settings import bounded, check_fields
from rig.hil.busconfig import BusConfig
from rig.control.config import ControllerConfig, load_config
from rig.control.controller import RolloverController
from rig.control.estimation import SensorFrame, calibrate, check_still
from rig.control.loading import rollover_controller
from rig.hil.loop import LoopConfig, LoopResult, RigLoop, SessionAbort, StopFlag, TickPlan, TickView
from rig.hil.record import Clock0, RunRecorder, create_run_dir
from rig.hil.scheduler import now_ns
from runformat.run import CarRecord, ManeuverRecord, RunMetadata, RunRecord
from runformat.trace_schema import SessionPhase as Phase

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BrakedStopConfig:
    """The braked stop after a scripted maneuver: wheels straight, throttle off, all four brakes ramped to `duty`
    until the car is slower than stopped_speed_mps, then DISARM. Without it the car coasted on after DISARM
    (its firmware releases every brake outside ARMED) for as long as the track allowed.

    At duty 0.25 the scale10 car's brake map gives 21 % of each wheel's torque: about 3.9 m/s^2, under the
    tyres' grip at every wheel (no wheel locks, so the wheel-speed estimate of the speed holds)."""

    enabled: bool = True
    duty: float = field(default=0.25, metadata=bounded(
        0.05, 1.0, "", "a brake PWM duty: under 0.05 is inside every car's deadband"))
    ramp_full_scale_s: float = field(default=0.5, metadata=bounded(  # x sqrt(lambda_L) on the car
        0.0, 5.0, "s", "from released to `duty`: a step at once pitches the car; over 5 s it coasts"))
    stopped_speed_mps: float = field(default=0.05, metadata=bounded(
        0.001, 2.0, "m/s", "the car's own speed below which it counts as stopped"))
    timeout_full_scale_s: float = field(default=10.0, metadata=bounded(  # x sqrt(lambda_L) x 1 / rate_scale
        0.1, 120.0, "s", "a car that is not stopped by then is disarmed anyway (its brakes released)"))

    def __post_init__(self) -> None:
        check_fields(self, "session.braked_stop")


@dataclass(frozen=True)
class SessionConfig:
    """Phase timeouts and the speed-hold law; times at full scale are Froude-scaled to the car."""

    connect_timeout_s: float = field(default=2.0, metadata=bounded(  # these four x 1 / rate_scale
        0.1, 30.0, "s", "CAR_STATUS comes every 10 ms, a booting car needs a few; a car not heard within 30 s "
        "is not there"))
    calibration_full_scale_s: float = field(default=1.0, metadata=bounded(  # x sqrt(lambda_L) on the car
        0.1, 10.0, "s", "level, straight IMU calibration: under 0.1 s the bias is noise, over 10 s the car drifts"))
    arm_timeout_s: float = field(default=0.5, metadata=bounded(
        0.05, 5.0, "s", "ARM is re-sent every 50 ms, so at least one try; a car that will not arm in 5 s will not"))
    approach_timeout_s: float = field(default=15.0, metadata=bounded(
        0.5, 300.0, "s", "reaching the entry speed at the ESC's ~3 m/s^2 takes seconds; an armed car driving for "
        "more than 5 minutes has lost the test"))
    speed_tolerance: float = field(default=0.02, metadata=bounded(  # fraction of the entry speed
        0.001, 0.2, "of the entry speed", "tighter than 0.1 % is under the wheel-speed resolution, looser than "
        "20 % is a different test"))
    settle_full_scale_s: float = field(default=0.3, metadata=bounded(  # within tolerance this long before t = 0
        0.01, 5.0, "s", "the roll and yaw transients of the approach must settle; longer only wastes track"))
    speed_gain_full_scale_per_s: float = field(default=2.0, metadata=bounded(  # speed error -> acceleration
        0.01, 100.0, "1/s", "the speed-hold bandwidth: under 0.01 /s it never arrives, over 100 /s it saturates"))
    speed_integral_full_scale_s: float = field(default=1.0, metadata=bounded(
        0.01, 100.0, "s", "the speed-hold integral time"))
    throttle_per_mps2: float = field(default=1.0 / 3.0, metadata=bounded(  # ESC: throttle per m/s^2
        0.01, 10.0, "per m/s^2", "the ESC's drive strength: full throttle between 0.1 and 100 m/s^2"))
    stop_timeout_s: float = field(default=0.3, metadata=bounded(
        0.02, 5.0, "s", "waiting for DISARM to be confirmed: two 10 ms CAR_STATUS periods at least"))
    min_battery_V: float | None = field(default=None, metadata=bounded(
        3.0, 20.0, "V", "a 1S pack's 3.0 V floor to a 4S pack's 16.8 V full; the DBC reads up to 20.46 V"))
    braked_stop: BrakedStopConfig = BrakedStopConfig()

    def __post_init__(self) -> None:
        check_fields(self, "session")


class SpeedHold:
    """PI throttle on the estimated speed, clamped to -1..1 with a conditional-integration anti-windup.

    Negative throttle is the ESC's drag brake: a car entering faster than the target (or still rolling
    fast from the last run) slows to it instead of coasting past the approach timeout.
    """

    def __init__(self, gain_per_s: float, integral_s: float, throttle_per_mps2: float):
        self.kp = gain_per_s * throttle_per_mps2
        self.ki = self.kp / integral_s
        self.integral = 0.0

    def update(self, target_mps: float, speed_mps: float, dt_s: float) -> float:
        error = target_mps - speed_mps
        if not math.isfinite(error):
            return 0.0
        raw = self.kp * error + self.integral
        if -1.0 < raw < 1.0 or (raw >= 1.0 and error < 0) or (raw <= -1.0 and error > 0):
            self.integral += self.ki * error * dt_s
        return min(max(raw, -1.0), 1.0)


class Session:
    """The loop's program for one run (see the module docstring)."""

    def __init__(self, params: sim.VehicleParams, controller: RolloverController, maneuver: sim.Maneuver | None,
                 config: SessionConfig = SessionConfig(), duration_s: float | None = None, rate_scale: float = 1.0):
        """`rate_scale` is the contract's (rig.hil.loop.LoopConfig): the phase timeouts stretch by its inverse."""
        self.params = params
        self.stretch = 1.0 / rate_scale
        self.controller = controller
        self.maneuver = maneuver
        self.config = config
        self.duration_s = duration_s if duration_s is not None else (maneuver.duration_s if maneuver else math.inf)
        ts = params.scale.time_ratio
        self.calibration_s = config.calibration_full_scale_s * ts
        # the speed hold acts through DRIVE_CMD at its (scaled) rate: at a lower rate it settles slower
        self.settle_s = config.settle_full_scale_s * ts * self.stretch
        self.hold = SpeedHold(config.speed_gain_full_scale_per_s / ts, config.speed_integral_full_scale_s * ts,
                              config.throttle_per_mps2)
        self.driver = maneuver.driver() if maneuver is not None else None
        self.phase: Phase = Phase.CONNECT
        self.phase_start_ns: int | None = None
        self.calibration: list = []
        self.arm_sent_ns: int | None = None
        self.arm_refusals = 0
        self.settled_since_ns: int | None = None
        self.t0_ns: int | None = None
        self.bias = None
        self.still = None  # rig.control.estimation.StillCheck of the calibration
        self.battery_at_arm_V: float | None = None
        self.stop_note: str | None = None  # how the braked stop ended
        stop = config.braked_stop
        self.brake_ramp_s = stop.ramp_full_scale_s * ts
        self.brake_timeout_s = stop.timeout_full_scale_s * ts * self.stretch
        self._phase_plans = {p: getattr(self, f"_{p.value}") for p in (Phase.CONNECT, Phase.CALIBRATE, Phase.ARM,
                                                                       Phase.APPROACH, Phase.MANEUVER, Phase.BRAKE,
                                                                       Phase.STOP)}

    def warm_up(self) -> None:
        """Compile or load every kernel a tick will call (the first maneuver step cost 0.27 s here) on
        throw-away copies, so no tick pays for it."""
        if self.maneuver is not None:
            self.maneuver.driver().update(0.0, 0.0, 1e-3)
        if self.controller.law is not None:  # a plain-Python controller warmed its kernels when it was built
            spare = RolloverController(self.params, self.controller.law.name, self.controller.config)
            spare.step(SensorFrame(np.zeros(3), np.array([0.0, 0.0, 9.81]), np.zeros(4)), 1e-3)

    @property
    def target_mps(self) -> float:
        return self.maneuver.speed_mps if self.maneuver is not None else math.nan

    def _enter(self, phase: Phase, view: TickView) -> None:
        self.phase, self.phase_start_ns = phase, view.deadline_ns

    def _in_phase_s(self, view: TickView) -> float:
        return (view.deadline_ns - self.phase_start_ns) * 1e-9

    def plan(self, view: TickView) -> TickPlan:
        if self.phase_start_ns is None:
            self.phase_start_ns = view.deadline_ns
        return self._phase_plans[self.phase](view)

    def _connect(self, view: TickView) -> TickPlan:
        state = view.car_state
        if state == CarState.ESTOP:
            raise SessionAbort("the car is in E-stop: clear it with `rig car clear-estop` (a confirmed CLEAR) before a run")
        if state == CarState.DISARMED and view.sensors_valid:
            self._enter(Phase.CALIBRATE, view)
        elif self._in_phase_s(view) > self.config.connect_timeout_s * self.stretch:
            raise SessionAbort(f"no car on the bus: no valid CAR_STATUS (state DISARMED) and sensor frames within "
                               f"{self.config.connect_timeout_s * self.stretch:g} s (car state: "
                               f"{state.name if state is not None else 'never heard'}, sensors valid: "
                               f"{view.sensors_valid})")
        command = {CarState.FAILSAFE: RigCommand.CLEAR, CarState.ARMED: RigCommand.DISARM}.get(state)
        return TickPlan(phase=Phase.CONNECT, command=command, send_drive=self.driver is not None)

    def _calibrate(self, view: TickView) -> TickPlan:
        if view.fresh and view.frame is not None and view.sensors_valid:
            self.calibration.append(view.frame)
        if self._in_phase_s(view) >= self.calibration_s and self.calibration:
            self.still = check_still(self.calibration)
            if not self.still.ok:
                raise SessionAbort(f"IMU calibration refused: {'; '.join(self.still.problems)}")
            self.bias = calibrate(self.calibration)
            self.controller.reset(self.bias)
            self._enter(Phase.ARM, view)
        return TickPlan(phase=Phase.CALIBRATE, send_drive=self.driver is not None)

    def _arm(self, view: TickView) -> TickPlan:
        if view.car_state == CarState.ARMED:
            self._enter(Phase.APPROACH if self.driver is not None else Phase.MANEUVER, view)
            if self.driver is None:
                self.t0_ns = view.deadline_ns
                return TickPlan(phase=Phase.MANEUVER, rig_state=RigState.RUNNING, controller_active=True,
                                start_maneuver=True, send_drive=False)
            return self._approach(view)
        status = view.car_status or {}
        command = None
        if self.arm_sent_ns is None:
            self._check_battery(status)
        if self.arm_sent_ns is None or view.deadline_ns - self.arm_sent_ns > 0.05e9 * self.stretch:
            if self.arm_sent_ns is not None and status.get("fault_arm_refused"):
                self.arm_refusals += 1
            if self.arm_refusals >= 3 or self._in_phase_s(view) > self.config.arm_timeout_s * self.stretch:
                flags = sorted(k for k, v in status.items() if k.startswith("fault_") and v)
                hint = (" (the reference firmware needs DRIVE_CMD to arm: a human-driver run needs a car that takes "
                        "steering and throttle from its radio)" if self.driver is None else "")
                raise SessionAbort(f"the car did not arm within {self.config.arm_timeout_s * self.stretch:g} s: state "
                                   f"{view.car_state.name if view.car_state is not None else 'unknown'}, "
                                   f"faults {flags or 'none'}{hint}")
            command, self.arm_sent_ns = RigCommand.ARM, view.deadline_ns
        return TickPlan(phase=Phase.ARM, rig_state=RigState.READY, command=command, send_drive=self.driver is not None)

    def _check_battery(self, status) -> None:
        """Refuse to arm on a low battery: the car's own flag, or below the session's min_battery_V."""
        battery = status.get("battery_V")
        self.battery_at_arm_V = float(battery) if battery is not None else None
        if status.get("fault_low_battery"):
            raise SessionAbort(f"not armed: the car reports a low battery ({battery:.2f} V): charge or change it")
        low = self.config.min_battery_V
        if low is not None and (battery is None or battery < low):
            shown = f"{battery:.2f} V" if battery is not None else "unknown"
            raise SessionAbort(f"not armed: battery {shown}, below min_battery_V {low:g} V: charge or change it")

    def _check_armed(self, view: TickView) -> None:
        if view.car_state != CarState.ARMED:
            status = view.car_status or {}
            flags = sorted(k for k, v in status.items() if k.startswith("fault_") and v)
            raise SessionAbort(f"the car left ARMED during the {self.phase}: state "
                               f"{view.car_state.name if view.car_state is not None else 'unknown'}, "
                               f"faults {flags or 'none'}")

    def _approach(self, view: TickView) -> TickPlan:
        self._check_armed(view)
        target = self.target_mps
        throttle = self.hold.update(target, view.speed_mps, view.period_s)
        if abs(view.speed_mps - target) <= self.config.speed_tolerance * target:
            if self.settled_since_ns is None:
                self.settled_since_ns = view.deadline_ns
            if (view.deadline_ns - self.settled_since_ns) * 1e-9 >= self.settle_s:
                self.t0_ns = view.deadline_ns
                self._enter(Phase.MANEUVER, view)
                plan = self._maneuver(view)
                return plan._replace(start_maneuver=True)
        else:
            self.settled_since_ns = None
        # stretched as the settle window is: the speed hold acts through DRIVE_CMD at its scaled rate, so at rate
        # scale 0.04 (a loaded guest) it settles 25x slower and 15 s ran out at the target speed (CI, one core busy)
        if self._in_phase_s(view) > self.config.approach_timeout_s * self.stretch:
            raise SessionAbort(f"did not reach the entry speed {target * 3.6:.2f} km/h within "
                               f"{self.config.approach_timeout_s * self.stretch:g} s (at {view.speed_mps * 3.6:.2f} km/h)")
        return TickPlan(phase=Phase.APPROACH, throttle=throttle, rig_state=RigState.READY, controller_active=True,
                        speed_target_mps=target)

    def _maneuver(self, view: TickView) -> TickPlan:
        self._check_armed(view)
        t = (view.deadline_ns - self.t0_ns) * 1e-9
        if t >= self.duration_s:
            if self.driver is not None and self.config.braked_stop.enabled:
                self._enter(Phase.BRAKE, view)
                return self._brake(view)
            self._enter(Phase.STOP, view)
            return self._stop(view)
        if self.driver is None:
            return TickPlan(phase=Phase.MANEUVER, rig_state=RigState.RUNNING, controller_active=True, send_drive=False)
        roll_rate = view.estimate.roll_rate_radps if view.estimate is not None else 0.0
        steer, hold = self.driver.update(t, roll_rate, view.period_s)
        throttle = self.hold.update(self.target_mps, view.speed_mps, view.period_s) if hold else 0.0
        duty = self.maneuver.brake_duty(t) if self.maneuver.brake_program else 0.0  # its brake program, open loop
        return TickPlan(phase=Phase.MANEUVER, steer_rad=steer, throttle=throttle, controller_active=True,
                        rig_state=RigState.RUNNING, maneuver_phase=self.driver.phase,
                        speed_target_mps=self.target_mps if hold else math.nan,
                        brake_floor=(duty, duty, duty, duty) if duty > 0.0 else None)

    def _brake(self, view: TickView) -> TickPlan:
        """The braked stop on a straight line (BrakedStopConfig), then DISARM."""
        self._check_armed(view)
        stop = self.config.braked_stop
        t = self._in_phase_s(view)
        if view.speed_mps <= stop.stopped_speed_mps or t > self.brake_timeout_s:
            self.stop_note = (f"stopped in {t:.2f} s" if view.speed_mps <= stop.stopped_speed_mps else
                              f"not stopped within {self.brake_timeout_s:g} s (at {view.speed_mps:.2f} m/s): disarmed")
            if t > self.brake_timeout_s:
                log.warning("braked stop: %s", self.stop_note)
            self._enter(Phase.STOP, view)
            return self._stop(view)
        duty = stop.duty * (min(1.0, t / self.brake_ramp_s) if self.brake_ramp_s > 0 else 1.0)
        return TickPlan(phase=Phase.BRAKE, steer_rad=0.0, throttle=0.0, controller_active=True,
                        rig_state=RigState.RUNNING, brake_floor=(duty, duty, duty, duty))

    def _stop(self, view: TickView) -> TickPlan:
        done = view.car_state in (CarState.DISARMED, CarState.BOOT)
        if self._in_phase_s(view) > self.config.stop_timeout_s * self.stretch:
            raise SessionAbort(f"the car did not confirm DISARM within {self.config.stop_timeout_s * self.stretch:g} s "
                               f"(state {view.car_state.name if view.car_state is not None else 'unknown'})")
        command = RigCommand.DISARM if view.car_state == CarState.ARMED else None
        return TickPlan(phase=Phase.STOP if not done else Phase.DONE, command=command, rig_state=RigState.IDLE,
                        done=done, send_drive=self.driver is not None)


# ---- a whole run ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    """Everything a run needs; `controller_config` None loads the shipped settings scaled to the car."""

    bus: BusConfig
    car: sim.VehicleParams
    maneuver: sim.Maneuver | None
    # a built-in law's name, or a plain-Python controller (rig.control.loading: a spec or LoadedController)
    controller: object = "pid-ltr"
    controller_config: ControllerConfig | None = None
    loop: LoopConfig = LoopConfig()
    session: SessionConfig = SessionConfig()
    runs_dir: Path = Path("runs")
    speed_note: str = ""
    duration_s: float | None = None
    rerun_connect: str | None = None
    rerun_serve_port: int | None = None
    twin: bool = True  # the model's twin in run.rrd (rig.hil.twin), run in the record writer process
    log_formats: tuple[str, ...] = ("blf",)  # frames.log converted when the run closes (rig.hil.record.LOG_FORMATS)
    extra: dict = field(default_factory=dict)
    car_source: str | None = None  # the preset name or file `car` came from (run.json)
    # the car that is driven, when the rig knows it: an emulated car's own parameter set (None: a real car)
    driven_car: sim.VehicleParams | None = None
    driven_car_source: str | None = None
    emulated: bool = False
    run_metadata: RunMetadata = RunMetadata()  # the operator's: run.json's "metadata" ([metadata], --note)


@dataclass
class Outcome:
    """Where a run went and how it ended."""

    run_dir: Path
    result: LoopResult
    metadata: dict
    emulator_error: BaseException | None = None  # set by callers that ran an emulated car alongside


def controller_name(controller) -> str:
    """What run.json and the run directory call the controller."""
    return controller if isinstance(controller, str) else getattr(controller, "name", type(controller).__name__)


def _source(controller) -> dict:
    """run.json's settings.controller_source of a plain-Python controller (rig.control.loading.ControllerSource)."""
    source = getattr(controller, "source", None)
    return {} if source is None or source.kind == "builtin" else {"controller_source": source.as_dict()}


def metadata(spec: RunSpec, controller_config: ControllerConfig, started: dt.datetime) -> RunRecord:
    """run.json as known at the start of a run (runformat.run; the recorder adds the DBC and the files)."""
    man = spec.maneuver
    driven = spec.driven_car
    return RunRecord(
        status="running",
        car=CarRecord.of(sim.params_to_dict(spec.car), spec.car_source),
        driven_car=CarRecord.of(sim.params_to_dict(driven), spec.driven_car_source) if driven is not None else None,
        emulated=spec.emulated,
        maneuver=ManeuverRecord.of(man) if man is not None else None,
        driver="scripted" if man is not None else "human",
        controller=controller_name(spec.controller), controller_settings=dataclasses.asdict(controller_config),
        speed_note=spec.speed_note,
        started_utc=started.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
        settings={"bus": spec.bus.to_dict(), "rate_hz": spec.loop.rate_hz, "loop": spec.loop.to_dict(),
                  "session": dataclasses.asdict(spec.session), **_source(spec.controller), **spec.extra},
        metadata=spec.run_metadata)  # the provenance is the recorder's (rig.hil.record_meta.started)


def run(spec: RunSpec, bus: can.BusABC | None = None, stop: StopFlag | None = None) -> Outcome:
    """One run on `bus` (opened from spec.bus and shut down here when None); returns where it was recorded."""
    config = (spec.controller_config or load_config()).for_car(spec.car)
    controller = rollover_controller(spec.car, spec.controller, config)
    started = dt.datetime.now(dt.timezone.utc)
    maneuver_name = spec.maneuver.name if spec.maneuver is not None else "human"
    run_dir = create_run_dir(spec.runs_dir, started, spec.car.name, maneuver_name, controller.name)
    own_bus = bus is None
    bus = spec.bus.open() if own_bus else bus
    try:
        clock0 = Clock0(now_ns(), dt.datetime.now(dt.timezone.utc).timestamp())
        telemetry = {"recording_id": run_dir.name, "connect": spec.rerun_connect, "serve_port": spec.rerun_serve_port,
                     "static_text": {"config/car": "```toml\n" + sim.params_to_toml(spec.car) + "\n```"}}
        recorder = RunRecorder(run_dir, spec.bus.channel, clock0, metadata(spec, config, started), telemetry,
                               dbc_text=firmware_proto.dbc_text(), twin=spec.twin, log_formats=spec.log_formats)
        if recorder.writer.serve_uri:
            log.info("rerun: connect a viewer to %s", recorder.writer.serve_uri)
        loop = RigLoop(bus, spec.car, controller, spec.loop, recorder=recorder, stop=stop)
        session = Session(spec.car, controller, spec.maneuver, spec.session, spec.duration_s, spec.loop.rate_scale)
        session.warm_up()
        log.debug("run %s: loop at %g Hz on %s", run_dir, spec.loop.rate_hz, spec.bus.name)
        result = loop.run(session)
        final = {
            "ended_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "t0_epoch_s": clock0.epoch(result.t0_mono_ns) if result.t0_mono_ns is not None else None,
            "t0_mono_s": (result.t0_mono_ns - clock0.mono_ns) * 1e-9 if result.t0_mono_ns is not None else None,
            "timing": result.timing,
            "safety": result.safety,
            "safety_ok": not any(e["event"] != "sensors_recovered" for e in result.safety),
            "frames": result.frames,
            "car_state_at_end": result.car_state,
            "realtime": result.realtime,
            "phase_lock": result.phase_lock,
            "ticks": result.ticks,
            "imu_bias": _bias_dict(session.bias),
            "software": {"car_firmware": result.car_firmware},
            "imu_still": dataclasses.asdict(session.still) if session.still is not None else None,
            "battery_V_at_arm": session.battery_at_arm_V,
            "braked_stop": session.stop_note,
        }
        meta = recorder.close(result.status, final)
    finally:
        if own_bus:
            bus.shutdown()
    if result.error is not None:
        raise result.error
    return Outcome(run_dir, result, meta)


def _bias_dict(bias) -> dict | None:
    if bias is None:
        return None
    return {"gyro_radps": [float(v) for v in bias.gyro_radps], "accel_mps2": [float(v) for v in bias.accel_mps2]}


# ---- leaving E-stop ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClearOutcome:
    """What `clear_estop` saw: the car's state after the CLEAR, and the CAR_STATUS refusal flag."""

    state: CarState
    refused: bool


def clear_estop(bus: can.BusABC, *, timeout_s: float = 1.0, rate_scale: float = 1.0) -> ClearOutcome:
    """Ask a car in E-stop (or FAILSAFE) to go DISARMED: RIG_COMMAND CLEAR with its current session token.

    For a car left alone by the loop (the CLI's `clear`): for 50 ms (scaled) it sends what the car needs to see
    before it takes a CLEAR out of E-stop, a heartbeat without the E-stop bit, BRAKE_CMD released (echoing the
    newest IMU_ACCEL challenge) and DRIVE_CMD at zero throttle, one round per ms; then a NONE and a CLEAR (so one
    of the two is new whatever counter the car last saw), and waits for CAR_STATUS to leave E-stop. The car
    itself refuses unless its wheels stand (firmware_proto.firmware: CLEAR). Returns the state seen last;
    SessionAbort (one line) when no car answers within `timeout_s` (scaled)."""
    from firmware_proto.busio import Receiver
    from firmware_proto.codec import Codec, Transmitter
    from firmware_proto.e2e import CHALLENGE_NONE, CHALLENGE_SIGNAL
    from firmware_proto.rx_check import RxChecker

    codec = Codec()
    tx, rx, receiver = Transmitter(codec), RxChecker(codec, receiver="RIG", rate_scale=rate_scale), Receiver(bus)
    period_s, deadline = 1e-3 / rate_scale, now_ns() + int(timeout_s / rate_scale * 1e9)
    status, challenge, sent_clear, rounds = None, CHALLENGE_NONE, 0, 0
    released = dict.fromkeys(("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr"), 0.0)
    while now_ns() < deadline:
        wake = now_ns() + int(period_s * 1e9)
        while (msg := receiver.recv(max(0.0, (wake - now_ns()) * 1e-9))) is not None:
            result = rx.check(msg, now_ns() * 1e-9)
            if result.ok and result.name == "IMU_ACCEL":
                challenge = int(result.decoded.values[CHALLENGE_SIGNAL])
            elif result.ok and result.name == "CAR_STATUS":
                status = result.decoded.values
        if sent_clear and now_ns() - sent_clear > 0.02e9 / rate_scale:  # two CAR_STATUS periods: its answer
            break
        if rounds % 10 == 0:
            tx.send(bus, "RIG_HEARTBEAT", {"rig_state": int(RigState.IDLE), "estop": 0})
        tx.send(bus, "BRAKE_CMD", {**released, CHALLENGE_SIGNAL: challenge})
        if rounds % 5 == 0:
            tx.send(bus, "DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0})
        rounds += 1
        if rounds * period_s >= 0.05 / rate_scale and status is not None and not sent_clear:
            for command in (RigCommand.NONE, RigCommand.CLEAR):
                tx.send(bus, "RIG_COMMAND", {"command": int(command), "session_token": int(status["session_token"])})
            sent_clear = now_ns()
    if status is None:
        raise SessionAbort(f"no valid CAR_STATUS within {timeout_s / rate_scale:g} s: no car on the bus to clear")
    return ClearOutcome(CarState(int(status["state"])), bool(status["fault_clear_refused"]) and sent_clear > 0)
