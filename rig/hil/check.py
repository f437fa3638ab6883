"""`rig check`'s work: listen to a car, hold every frame to the DBC, walk a person through guided checks, and
say whether the car may be armed.

    monitor = Monitor(bus, car)                           # every frame through the contract's receive checks
    result = run_check(monitor, car, operator, settings)  # -> CheckOutcome(items, frames, record fields)

What is checked, in order:
  frames   every frame the car sends (DBC sender CAR) arrives at its DBC rate (x rate scale, within
           rate_tolerance), none is rejected (CRC, length, range, counter), no value sits at its DBC range's
           end (a saturated or unscaled signal), and no CAN error frame or bus-off state is seen;
  car      CAR_STATUS says DISARMED (or BOOT) with no fault but a timeout (the rig sends nothing yet), and
           CAR_DIAG names the firmware's version;
  battery  above the car firmware's low-battery flag and `min_battery_V`;
  still    the IMU calibration's samples (rig.control.estimation.check_still): the car at rest, gravity where the
           car file's [imu] mounting puts it;
  guided   the steps a person follows, each with the sign it expects in body axes (x forward, y left, z up,
           the car file's mounting applied): tilt right -> accelerometer roll atan2(a_y, a_z) > 0 and the roll
           gyro's integral > 0; turn left on the spot -> the yaw gyro's integral > 0; roll forward -> every
           wheel speed > 0; front wheels left -> STEER_MEAS > 0; each wheel spun alone -> its own channel
           fastest, forward. A wrong sign says so ("reads -0.21 rad: the sign is reversed"); no motion says
           that instead, so a swapped channel, an inverted servo or a board turned on its mount is named.

The person is an `Operator`: at a console (rig.cli.check_cmd: Enter to go, s to skip a step), or, for the
emulated car, rig.hil.check_emulated.EmulatedHand, which moves the emulated car itself.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import can
import numpy as np

import sim
from firmware_proto.codec import CarState, Codec, Fault
from firmware_proto.rx_check import RxChecker
from rig.control.estimation import SensorFrame, StillLimits, check_still
from rig.hil.check_record import CheckItem
from rollover.settings import bounded, check_fields

log = logging.getLogger(__name__)

WHEEL_NAMES = {"fl": "front left", "fr": "front right", "rl": "rear left", "rr": "rear right"}
# faults a disarmed car reports while no rig talks to it: not a problem of the car
IDLE_FAULTS = {"fault_brake_cmd_timeout", "fault_drive_cmd_timeout", "fault_rig_heartbeat_timeout"}


@dataclass(frozen=True)
class CheckSettings:
    """How long to listen, what counts as a motion, how close a rate must be to the DBC's."""

    listen_s: float = field(default=1.0, metadata=bounded(
        0.2, 30.0, "s", "at least 2 CAR_DIAG periods (100 ms); longer only waits"))
    rate_tolerance: float = field(default=0.2, metadata=bounded(
        0.01, 0.9, "of the DBC rate", "a frame 20 % slow or fast is a firmware or bus problem"))
    still_s: float = field(default=0.5, metadata=bounded(
        0.1, 10.0, "s", "the IMU calibration's samples: 500 at 1 kHz"))
    step_timeout_s: float = field(default=10.0, metadata=bounded(
        0.5, 120.0, "s", "a person needs a few seconds to do what a step asks"))
    hold_s: float = field(default=0.3, metadata=bounded(
        0.0, 5.0, "s", "a step passes once its sign has held this long"))
    tilt_min_rad: float = field(default=math.radians(5.0), metadata=bounded(
        0.01, 1.0, "rad", "a hand's tilt of 10-20 deg is well over 5 deg; under 0.6 deg is the floor's slope"))
    yaw_min_rad: float = field(default=math.radians(30.0), metadata=bounded(
        0.05, 3.0, "rad", "the yaw gyro integrated over a quarter turn by hand"))
    wheel_min_radps: float = field(default=3.0, metadata=bounded(
        0.5, 100.0, "rad/s", "rolling at 0.1 m/s on a 34 mm wheel; a still wheel's encoder noise is 0.2 rad/s"))
    steer_min_rad: float = field(default=0.1, metadata=bounded(
        0.01, 1.0, "rad", "6 deg of road-wheel angle; STEER_MEAS resolves 0.0001 rad"))
    min_battery_V: float | None = field(default=None, metadata=bounded(
        3.0, 20.0, "V", "a 1S pack's 3.0 V floor to a 4S pack's 16.8 V full; the DBC reads up to 20.46 V"))
    rate_scale: float = field(default=1.0, metadata=bounded(0.02, 1.0, "", "as the loop's rate scale"))

    def __post_init__(self) -> None:
        check_fields(self, "check")


@dataclass
class FrameStats:
    """One DBC frame as heard: how many, how often, the newest values, what was wrong."""

    name: str
    expected_hz: float | None
    accepted: int = 0
    rejected: int = 0
    first_s: float | None = None
    last_s: float | None = None
    values: dict[str, float] = field(default_factory=dict)
    at_limit: set[str] = field(default_factory=set)

    @property
    def rate_hz(self) -> float:
        if self.accepted < 2 or self.first_s is None or self.last_s is None or self.last_s <= self.first_s:
            return 0.0
        return (self.accepted - 1) / (self.last_s - self.first_s)


@dataclass(frozen=True)
class Sample:
    """One IMU sample in body axes with the newest wheel speeds and steering angle."""

    t_s: float
    frame: SensorFrame
    steer_rad: float


class Monitor:
    """The car's frames through the rig's receive checks (firmware_proto.rx_check), kept per frame."""

    def __init__(self, bus: can.BusABC, car: sim.VehicleParams, codec: Codec | None = None, rate_scale: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.bus = bus
        self.codec = codec or Codec()
        self.rx = RxChecker(self.codec, receiver="RIG", rate_scale=rate_scale)
        self.clock = clock
        self.rotation = None if car.imu.aligned else car.imu.body_from_sensor
        self.stats = {s.name: FrameStats(s.name, None if s.period_s is None else rate_scale / s.period_s)
                      for s in self.codec.sent_by("CAR")}
        self.limits = {s.name: {sig: self.codec.limits(s.name, sig) for sig in s.signals}
                       for s in self.codec.sent_by("CAR")}
        self.error_frames = 0
        self.unknown = 0
        self.latest: dict[str, dict[str, float]] = {}
        self.on_sample: Callable[[Sample], None] | None = None

    def reset_rates(self) -> None:
        for s in self.stats.values():
            s.accepted = s.rejected = 0
            s.first_s = s.last_s = None
            s.at_limit.clear()
        self.error_frames = self.unknown = 0

    def listen(self, seconds: float, until: Callable[[], bool] | None = None) -> None:
        """Receive for `seconds` (or until `until()` is true), handling every frame."""
        end = self.clock() + seconds
        while (left := end - self.clock()) > 0:
            msg = self.bus.recv(timeout=min(left, 0.02))
            if msg is not None:
                self._frame(msg)
            if until is not None and until():
                return

    def _frame(self, msg: can.Message) -> None:
        t = self.clock()
        if msg.is_error_frame:
            self.error_frames += 1
            return
        result = self.rx.check(msg, t)
        if result.name is None or result.name not in self.stats:
            if result.name is None:
                self.unknown += 1
            return
        st = self.stats[result.name]
        if not result.ok:
            # not yet VALID (the E2E supervision's start-up, frames after a gap) is not a broken frame
            if result.fault is not Fault.NOT_VALID:
                st.rejected += 1
            return
        values = dict(result.decoded.values)
        st.accepted += 1
        st.first_s = t if st.first_s is None else st.first_s
        st.last_s = t
        st.values = values
        for sig, value in values.items():
            lo, hi = self.limits[result.name][sig]
            if sig.startswith("fault_") or sig == "challenge" or result.name in ("CAR_STATUS", "CAR_DIAG", "FW_IDENT"):
                continue  # flags, counters and enumerations live at their range's ends by design
            if value <= lo or value >= hi:
                st.at_limit.add(sig)
        self.latest[result.name] = values
        if result.name == "IMU_GYRO" and self.on_sample is not None:
            sample = self.sample(t)
            if sample is not None:
                self.on_sample(sample)

    def sample(self, t_s: float) -> Sample | None:
        v = self.latest
        acc, gyr, whl = v.get("IMU_ACCEL"), v.get("IMU_GYRO"), v.get("WHEEL_SPEED")
        if acc is None or gyr is None or whl is None:
            return None
        gyro = np.array([gyr["gyro_x_radps"], gyr["gyro_y_radps"], gyr["gyro_z_radps"]])
        accel = np.array([acc["accel_x_mps2"], acc["accel_y_mps2"], acc["accel_z_mps2"]])
        if self.rotation is not None:
            gyro, accel = self.rotation @ gyro, self.rotation @ accel
        wheels = np.array([whl[f"wheel_speed_{w}_radps"] for w in sim.WHEELS])
        steer = v.get("STEER_MEAS", {}).get("steer_angle_rad", math.nan)
        return Sample(t_s, SensorFrame(gyro, accel, wheels), steer)

    @property
    def car_status(self) -> dict[str, float] | None:
        return self.latest.get("CAR_STATUS")

    def table(self) -> list[str]:
        """Rate and newest values of every frame against the DBC, one line each."""
        lines = []
        for st in self.stats.values():
            expected = f"{st.expected_hz:g}" if st.expected_hz else "event"
            vals = ", ".join(f"{k} {v:.4g}" for k, v in st.values.items() if not k.startswith("fault_") or v)
            flags = (f"; at the DBC range's end: {', '.join(sorted(st.at_limit))}" if st.at_limit else "")
            rej = f", {st.rejected} rejected" if st.rejected else ""
            lines.append(f"{st.name:<12} {st.rate_hz:8.1f} Hz (DBC {expected}){rej}: {vals or 'not heard'}{flags}")
        return lines


# ---- the guided steps --------------------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """A check a person does: the instruction, what is measured (signed, in SI units) and the sign expected."""

    name: str
    instruction: str
    expect: str  # e.g. "accelerometer roll > +5 deg"
    unit: str
    threshold: float  # pass when the measure reaches +threshold; -threshold or below: the sign is reversed
    measure: Callable[[list[Sample]], float]
    stimulus: str  # what an emulated hand does (rig.hil.check_emulated)
    detail: Callable[[list[Sample]], str] | None = None


def _accel_roll(samples: list[Sample]) -> np.ndarray:
    return np.array([math.atan2(s.frame.accel_mps2[1], s.frame.accel_mps2[2]) for s in samples])


def _integral(samples: list[Sample], axis: int) -> float:
    if len(samples) < 2:
        return 0.0
    t = np.array([s.t_s for s in samples])
    w = np.array([s.frame.gyro_radps[axis] for s in samples])
    return float(np.sum(0.5 * (w[1:] + w[:-1]) * np.diff(t)))


def _signed_peak(values: np.ndarray) -> float:
    """The value farthest from zero, with its sign."""
    if values.size == 0:
        return 0.0
    i = int(np.argmax(np.abs(values)))
    return float(values[i])


def _wheel_spin(index: int) -> Callable[[list[Sample]], float]:
    """The spun wheel's forward speed peak, counted only while it is the fastest channel (else 0)."""
    def measure(samples: list[Sample]) -> float:
        best = 0.0
        for s in samples:
            w = s.frame.wheel_speed_radps
            if int(np.argmax(np.abs(w))) == index and abs(w[index]) > abs(best):
                best = float(w[index])
        return best
    return measure


def _wheel_detail(index: int) -> Callable[[list[Sample]], str]:
    def detail(samples: list[Sample]) -> str:
        if not samples:
            return "no samples"
        peaks = np.array([_signed_peak(np.array([s.frame.wheel_speed_radps[i] for s in samples])) for i in range(4)])
        fastest = int(np.argmax(np.abs(peaks)))
        where = ", ".join(f"{w} {p:+.1f}" for w, p in zip(sim.WHEELS, peaks))
        swapped = (f"; the fastest channel is {sim.WHEELS[fastest]}: wheel channels swapped?"
                   if fastest != index and abs(peaks[fastest]) > 0 else "")
        return f"peaks {where} rad/s{swapped}"
    return detail


def _forward(samples: list[Sample]) -> float:
    """The slowest wheel's forward peak: every wheel must turn forward."""
    if not samples:
        return 0.0
    speeds = np.array([s.frame.wheel_speed_radps for s in samples])
    peaks = [_signed_peak(speeds[:, i]) for i in range(4)]
    return float(min(peaks, key=lambda p: p if p > 0 else -math.inf if p < 0 else 0.0))


def _forward_detail(samples: list[Sample]) -> str:
    if not samples:
        return "no samples"
    speeds = np.array([s.frame.wheel_speed_radps for s in samples])
    return "peaks " + ", ".join(f"{w} {_signed_peak(speeds[:, i]):+.1f}" for i, w in enumerate(sim.WHEELS)) + " rad/s"


def guided_steps(settings: CheckSettings = CheckSettings()) -> tuple[Step, ...]:
    """The guided checks in the order a person does them."""
    s = settings
    steps = [
        Step("tilt_right", "Tilt the car to its RIGHT (right wheels stay down, lift the left ones) by 10-20 deg "
             "and hold it there", f"accelerometer roll > +{math.degrees(s.tilt_min_rad):g} deg (right side down)",
             "rad", s.tilt_min_rad, lambda xs: _signed_peak(_accel_roll(xs)), "tilt_right"),
        Step("tilt_right_gyro", "(the same tilt: the roll gyro is read during it)",
             f"roll gyro integral > +{math.degrees(s.tilt_min_rad) / 2:g} deg", "rad", s.tilt_min_rad / 2,
             lambda xs: _integral(xs, 0), "tilt_right"),
        Step("turn_left", "Put the car down and turn it to its LEFT on the spot (counter-clockwise seen from "
             "above) by a quarter turn", f"yaw gyro integral > +{math.degrees(s.yaw_min_rad):g} deg", "rad",
             s.yaw_min_rad, lambda xs: _integral(xs, 2), "turn_left"),
        Step("roll_forward", "Roll the car FORWARD by hand, half a metre or more",
             f"every wheel speed > +{s.wheel_min_radps:g} rad/s", "rad/s", s.wheel_min_radps, _forward,
             "roll_forward", _forward_detail),
        Step("steer_left", "Turn the front wheels to the LEFT by hand, gently (the disarmed servo centres them: "
             "push until they move)", f"STEER_MEAS > +{s.steer_min_rad:g} rad", "rad", s.steer_min_rad,
             lambda xs: _signed_peak(np.array([x.steer_rad for x in xs if math.isfinite(x.steer_rad)])),
             "steer_left"),
    ]
    for i, w in enumerate(sim.WHEELS):
        steps.append(Step(f"spin_{w}", f"Lift the car and spin the {WHEEL_NAMES[w].upper()} wheel FORWARD by hand "
                          f"(the others still)", f"wheel_speed_{w} fastest and > +{s.wheel_min_radps:g} rad/s",
                          "rad/s", s.wheel_min_radps, _wheel_spin(i), f"spin_{w}", _wheel_detail(i)))
    # the gyro reading of the tilt is judged on the tilt's own samples (one motion, two signs)
    return tuple(steps)


class Operator(Protocol):
    """The person (or the emulated hand) doing the guided steps."""

    def begin(self, step: Step) -> bool:
        """Ask for the step; False skips it (its item fails as not done)."""

    def end(self, step: Step) -> None:
        """The step is over (put the car back down, level, still)."""


def judge(step: Step, samples: list[Sample]) -> CheckItem:
    """A step's item from its samples: the sign expected, reversed, or no motion seen."""
    value = step.measure(samples)
    extra = f" ({step.detail(samples)})" if step.detail is not None else ""
    shown = f"{math.degrees(value):+.1f} deg" if step.unit == "rad" else f"{value:+.2f} {step.unit}"
    if value >= step.threshold:
        return CheckItem(step.name, True, f"reads {shown}{extra}", step.expect, value)
    if value <= -step.threshold:
        return CheckItem(step.name, False, f"reads {shown}: the sign is reversed{extra}", step.expect, value)
    return CheckItem(step.name, False, f"reads {shown}: no motion of the expected size seen within the step{extra}",
                     step.expect, value)


def run_step(monitor: Monitor, step: Step, settings: CheckSettings) -> tuple[CheckItem, list[Sample]]:
    """Collect samples until the step's sign has held for hold_s, or the step's timeout."""
    samples: list[Sample] = []
    held_since: list[float | None] = [None]
    judged_at = [-math.inf]
    monitor.on_sample = samples.append

    def passed() -> bool:  # judged every 50 ms: a measure runs over all samples so far
        if not samples or samples[-1].t_s - judged_at[0] < 0.05:
            return False
        now = judged_at[0] = samples[-1].t_s
        if step.measure(samples) < step.threshold:
            held_since[0] = None
            return False
        held_since[0] = now if held_since[0] is None else held_since[0]
        return now - held_since[0] >= settings.hold_s

    try:
        monitor.listen(settings.step_timeout_s, until=passed)
    finally:
        monitor.on_sample = None
    return judge(step, samples), samples


# ---- the whole check ---------------------------------------------------------------------------


@dataclass
class CheckOutcome:
    """Everything one check found (rig.hil.check_record.CheckRecord is its written form)."""

    items: list[CheckItem]
    frames: list[str]
    firmware_version: str | None
    battery_V: float | None
    car_state: str | None

    @property
    def passed(self) -> bool:
        return bool(self.items) and all(i.ok for i in self.items)


def frame_items(monitor: Monitor, settings: CheckSettings) -> list[CheckItem]:
    """Rates, rejections and saturated values of every frame, and the bus's health."""
    items = []
    for st in monitor.stats.values():
        if st.expected_hz is None:
            continue
        rate = st.rate_hz
        lo, hi = st.expected_hz * (1 - settings.rate_tolerance), st.expected_hz * (1 + settings.rate_tolerance)
        problems = []
        if not lo <= rate <= hi:
            problems.append(f"{rate:.1f} Hz, expected {st.expected_hz:g} Hz +-{settings.rate_tolerance:.0%}"
                            + (" (not heard)" if st.accepted == 0 else ""))
        if st.rejected:
            problems.append(f"{st.rejected} frames rejected (CRC, length, range or counter)")
        if st.at_limit:
            problems.append(f"at the DBC range's end: {', '.join(sorted(st.at_limit))}")
        items.append(CheckItem(f"frame {st.name}", not problems, "; ".join(problems) or f"{rate:.1f} Hz",
                               f"{st.expected_hz:g} Hz", rate))
    state = getattr(getattr(monitor.bus, "state", None), "name", "ACTIVE") or "ACTIVE"
    problems = []
    if monitor.error_frames:
        problems.append(f"{monitor.error_frames} CAN error frames")
    if state != "ACTIVE":
        problems.append(f"bus state {state}")
    if monitor.unknown:
        problems.append(f"{monitor.unknown} frames with IDs the DBC does not know")
    items.append(CheckItem("bus", not problems, "; ".join(problems) or f"state {state}, no error frames",
                           "ACTIVE, no error frames"))
    return items


def car_items(monitor: Monitor, settings: CheckSettings) -> tuple[list[CheckItem], str | None, float | None, str | None]:
    """The car's state, faults, battery and firmware version from CAR_STATUS and CAR_DIAG."""
    items = []
    status = monitor.car_status
    diag = monitor.latest.get("CAR_DIAG")
    version = (f"{int(diag['fw_major'])}.{int(diag['fw_minor'])}.{int(diag['fw_patch'])}" if diag is not None
               else None)
    if status is None:
        items.append(CheckItem("car", False, "no valid CAR_STATUS heard", "DISARMED"))
        items.append(CheckItem("battery", False, "no CAR_STATUS: battery unknown", "above the low-battery limit"))
        return items, version, None, None
    state = CarState(int(status["state"])).name
    faults = sorted(k for k, v in status.items() if k.startswith("fault_") and v and k not in IDLE_FAULTS
                    and k != "fault_low_battery")
    problems = []
    if state not in ("DISARMED", "BOOT"):
        problems.append(f"state {state}, expected DISARMED (`rig car clear-estop` clears an E-stop or a fail-safe)")
    if faults:
        problems.append(f"faults {', '.join(faults)}")
    if version is None:
        problems.append("no CAR_DIAG: firmware version unknown")
    items.append(CheckItem("car", not problems, "; ".join(problems) or f"{state}, firmware {version}", "DISARMED"))
    battery = float(status["battery_V"])
    low = bool(status.get("fault_low_battery"))
    if low:
        items.append(CheckItem("battery", False, f"{battery:.2f} V: the car reports a low battery",
                               "above the car's low-battery limit", battery))
    elif settings.min_battery_V is not None and battery < settings.min_battery_V:
        items.append(CheckItem("battery", False, f"{battery:.2f} V, below min_battery_V {settings.min_battery_V:g} V",
                               f">= {settings.min_battery_V:g} V", battery))
    else:
        items.append(CheckItem("battery", True, f"{battery:.2f} V", "above the low-battery limits", battery))
    return items, version, battery, state


def run_check(monitor: Monitor, operator: Operator | None, settings: CheckSettings = CheckSettings(),
              progress: Callable[[str], None] = log.info, steps: tuple[Step, ...] | None = None) -> CheckOutcome:
    """Listen, judge the frames and the car, calibrate the IMU at rest, then the guided steps (None: skipped,
    which fails the check: a car is only passed with its signs seen)."""
    monitor.reset_rates()
    # five periods of the slowest cyclic frame at least (CAR_DIAG: 100 ms, 0.4 s at rate scale 0.25)
    slowest = max(s.period_s for s in monitor.codec.sent_by("CAR") if s.period_s) / settings.rate_scale
    monitor.listen(max(settings.listen_s, 5.0 * slowest))
    frames = monitor.table()
    for line in frames:
        progress("  " + line)
    items = frame_items(monitor, settings)
    more, version, battery, state = car_items(monitor, settings)
    items += more
    progress("still: keep the car level and still")
    samples: list[Sample] = []
    monitor.on_sample = samples.append
    try:
        monitor.listen(settings.still_s)
    finally:
        monitor.on_sample = None
    still = check_still([s.frame for s in samples], StillLimits())
    items.append(CheckItem("imu_still", still.ok, "; ".join(still.problems) or
                           f"gyro rms {still.gyro_rms_radps:.4f} rad/s, |a| - g {still.accel_norm_rms_error_mps2:.3f} "
                           f"m/s^2 rms, gravity {math.degrees(still.gravity_error_rad):.2f} deg off z "
                           f"({still.samples} samples)", "at rest, gravity along +z", still.gravity_error_rad))
    if operator is None:
        items.append(CheckItem("guided", False, "the guided checks were not done", "every guided step"))
    else:
        items += guided(monitor, operator, settings, progress, steps)
    for item in items:
        progress(f"  {'ok  ' if item.ok else 'FAIL'} {item.name}: {item.detail}")
    return CheckOutcome(items, frames, version, battery, state)


def guided(monitor: Monitor, operator: Operator, settings: CheckSettings, progress: Callable[[str], None],
           steps: tuple[Step, ...] | None = None) -> list[CheckItem]:
    """The guided steps; steps sharing a stimulus (the tilt's accelerometer and gyro) share one motion."""
    items = []
    steps = steps if steps is not None else guided_steps(settings)
    done: dict[str, list[Sample]] = {}
    for step in steps:
        if step.stimulus in done:
            items.append(judge(step, done[step.stimulus]))
            continue
        if not operator.begin(step):
            items.append(CheckItem(step.name, False, "skipped by the operator", step.expect))
            done[step.stimulus] = []
            continue
        try:
            item, samples = run_step(monitor, step, settings)
        finally:
            operator.end(step)
        done[step.stimulus] = samples
        items.append(item)
        progress(f"  {'ok  ' if item.ok else 'FAIL'} {step.name}: {item.detail}")
    return items
