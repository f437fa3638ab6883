"""Real time: a sender that repeats one BRAKE_CMD frame every period (an adapter's cyclic-send buffer, a hung
sender) never keeps the car braking; the car fails safe within its watchdog and stays safe. A sender that
replays a cycle of k recorded BRAKE_CMD in order (a multi-frame cyclic buffer; k = 5, 16, 17) fails safe on the
stale challenge within its bound in frames (2 challenge periods of frames, then the window's budget), on the
virtual bus.

Reproduces a found fault (the emulated car stayed ARMED at full brake torque for the whole 2.7 s run)
on python-can's virtual bus (the Python reference and the C core), and on SocketCAN vcan in the QEMU guest (the C
core, `make test-vcan`; every rate scaled to 5 %
there, as in tests/rig/hil/test_hil_vcan.py, because TCG runs the guest some 40 times slower).
"""
from __future__ import annotations

import threading
import uuid

import can
import numpy as np
import pytest

import sim
from firmware_proto.codec import CarState, Codec, RigCommand
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run
from firmware_proto.sensors import SensorConfig

from brake_sender import Sender  # the rig's side, shared with the vcan test


CODEC = Codec()
PARAMS = sim.load_preset("scale10")
DUTIES = ("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr")
REPEAT_S = 2.7  # as long as the run of the finding


def watch_new_brake_cmds(car: EmulatedCar, every: list[float] | None = None) -> list[float]:
    """The car-clock times of the new valid BRAKE_CMD frames the car's firmware accepts (either core); `every`
    collects the times of all BRAKE_CMD frames it receives."""
    brake_id, times, receive = CODEC.spec("BRAKE_CMD").frame_id, [], car.receive

    def watched(msg: can.Message, t_s: float):
        result = receive(msg, t_s)
        new = result.ok if hasattr(result, "ok") else result is None  # RxResult (reference) or Fault (C core)
        if new and msg.arbitration_id == brake_id:
            times.append(t_s)
        if every is not None and msg.arbitration_id == brake_id:
            every.append(t_s)
        return result
    car.receive = watched
    return times


class Disturbed(Exception):
    """The machine stalled a run (the sender, or the car's loop) long enough to starve the car's brake watchdog
    before the property under test began: the run says nothing about the firmware and is repeated."""


ATTEMPTS = 3


def undisturbed(make_run, what: str) -> dict:
    """make_run() -> measurements, repeated while a run reports itself Disturbed (ATTEMPTS at most)."""
    reasons = []
    for _ in range(ATTEMPTS):
        try:
            return make_run()
        except Disturbed as exc:
            reasons.append(str(exc))
    pytest.fail(f"{what}: no undisturbed run in {ATTEMPTS} attempts ({'; '.join(reasons)})")


def full_brake(rig: Sender, car: EmulatedCar, timeout_s: float, stop_car, ready=lambda: True) -> None:
    """Brake at full duty until the car's torque is up. If it is not in time, the run's own record decides:
    a sender gap or a car-loop lag at least as long as the car's watchdog less one BRAKE_CMD period (the
    shortest stall that can starve it) is a Disturbed run; anything else is a failure, as before."""
    rig.brake = 1.0
    rig.max_gap_s = 0.0
    try:
        rig.wait(lambda: ready() and car.brakes.torque_Nm.min() > 0.5 * PARAMS.brake.torque_max_rear_Nm, timeout_s,
                 "full brake torque")
    except AssertionError as exc:
        starve_s = car.firmware.brake_timeout_s - rig.periods["BRAKE_CMD"]
        car_lag_s = stop_car()
        stall_s = max(rig.max_gap_s, car_lag_s)
        if stall_s >= starve_s:
            raise Disturbed(f"a {stall_s * 1e3:.1f} ms stall (sender gap {rig.max_gap_s * 1e3:.1f} ms, car lag "
                            f"{car_lag_s * 1e3:.1f} ms) before full brake torque; {starve_s * 1e3:.1f} ms starve "
                            f"the watchdog") from None
        raise AssertionError(f"{exc}; longest sender gap {rig.max_gap_s * 1e3:.1f} ms, car lag "
                             f"{car_lag_s * 1e3:.1f} ms: not a machine stall") from None


def on_virtual_bus(prefix: str, measure, *args, **kwargs) -> dict:
    """measure(car_bus, rig_bus, ...) on a fresh virtual channel (a repeated attempt starts on an empty bus)."""
    channel = f"{prefix}-{uuid.uuid4().hex[:8]}"
    with can.Bus(interface="virtual", channel=channel) as car_bus, \
            can.Bus(interface="virtual", channel=channel) as rig_bus:
        return measure(car_bus, rig_bus, *args, **kwargs)


def _car_stopper(stop: threading.Event, thread: threading.Thread, out: dict):
    """stop_car() for full_brake: stop the car's loop and return its largest lag behind its clock (s)."""
    def stop_car() -> float:
        stop.set()
        thread.join(timeout=10)
        return out["stats"].max_lag_s if "stats" in out else 0.0
    return stop_car


def repeated_brake_cmd(car_bus: can.BusABC, rig_bus: can.BusABC, rate_scale: float,
                       firmware_core: str = "python") -> dict:
    """Arm, brake at full duty, then repeat the last BRAKE_CMD every period for REPEAT_S; measure the fail-safe."""
    config = EmulatorConfig(rate_scale=rate_scale, initial_speed_mps=4.0, sensors=SensorConfig.ideal(),
                            firmware_core=firmware_core)
    car = EmulatedCar(PARAMS, config, CODEC)
    new_brake_s = watch_new_brake_cmds(car)
    stop = threading.Event()
    out: dict = {}
    thread = threading.Thread(target=lambda: out.update(stats=run(car_bus, car, stop)), daemon=True)
    thread.start()
    slow = 1.0 / rate_scale
    try:
        rig = Sender(rig_bus, rate_scale)
        rig.wait(lambda: rig.status is not None and rig.status["state"] == CarState.DISARMED, 60.0, "car DISARMED")
        started = rig.now()
        rig.wait(lambda: rig.now() > started + 0.1 * slow, 1.0 * slow, "streams")  # valid heartbeat and commands
        for attempt in range(3):  # arming is not what this test checks: a machine stall longer than a watchdog
            rig.command(RigCommand.ARM)  # just before the ARM makes the car refuse it (with a new token)
            try:
                rig.wait(lambda: rig.status["state"] == CarState.ARMED, 1.0 * slow, "car ARMED")
                break
            except AssertionError as exc:
                if attempt == 2:
                    raise AssertionError(f"{exc}; the car's reason: {car.firmware.arm_refused!r}") from None
                seen = len(rig.states)
                rig.wait(lambda seen=seen: len(rig.states) > seen + 1, 1.0 * slow, "a CAR_STATUS with the new token")
        full_brake(rig, car, 2.0 * slow, _car_stopper(stop, thread, out))
        rig.frozen = rig.last_brake  # from now on the same frame, byte for byte, every BRAKE_CMD period
        t_freeze = rig.now()
        t_fail = rig.wait(lambda: rig.status["state"] == CarState.FAILSAFE, 1.0 * slow, "CAR_STATUS FAILSAFE")
        rig.wait(lambda: rig.now() > t_freeze + REPEAT_S, REPEAT_S + 1.0, "the repeats")
        fw = car.firmware
        failsafe = [tr for tr in fw.transitions if tr.new == CarState.FAILSAFE]
        out.update(
            seen_failsafe_s=t_fail - t_freeze, failsafe=failsafe,
            age_at_failsafe_s=failsafe[0].t_s - max(t for t in new_brake_s if t <= failsafe[0].t_s) if failsafe else None,
            armed_after=[s for t, s in rig.states if t > t_fail and s == CarState.ARMED],
            torque_end_Nm=float(car.brakes.torque_Nm.max()), watchdog_s=fw.brake_timeout_s, tick_s=car.dt_s,
            status_period_s=CODEC.spec("CAR_STATUS").period_s * slow, repeats=fw.rx.totals().counter_repeated + fw.rx.totals().stale_challenge,
            state_end=fw.state, brake_period_s=rig.periods["BRAKE_CMD"])
        print(f"repeated BRAKE_CMD: fail-safe at {out['age_at_failsafe_s'] * 1e3:.1f} ms after the last new frame "
              f"(car clock; watchdog {fw.brake_timeout_s * 1e3:g} ms), seen on the bus after "
              f"{out['seen_failsafe_s'] * 1e3:.1f} ms; {out['repeats']} repeats refused; {failsafe[0].reason}")
    finally:
        stop.set()
        thread.join(timeout=10)
    return out


def check(m: dict, slack_s: float) -> None:
    """The car failed safe within its watchdog (its own clock) and stayed released; seen on the bus in time."""
    assert m["failsafe"], "the car never failed safe"
    first = m["failsafe"][0]
    assert "BRAKE_CMD" in first.reason, first
    # in the car's own clock: at most the watchdog (+ one tick, + the catch-up ticks of a late car) after the
    # last new valid BRAKE_CMD; with repeats the error budget fires first (5 repeats: 5 periods)
    lag = m["stats"].max_lag_s
    assert m["age_at_failsafe_s"] <= m["watchdog_s"] + m["tick_s"] + lag + 1e-9, (m["age_at_failsafe_s"], lag)
    assert m["seen_failsafe_s"] <= m["watchdog_s"] + m["status_period_s"] + slack_s, m["seen_failsafe_s"]
    assert m["armed_after"] == [] and m["state_end"] == CarState.FAILSAFE
    assert m["torque_end_Nm"] < 0.01 * PARAMS.brake.torque_max_rear_Nm
    # the repeats reached the car and were refused (REPEATED, then stale once the challenge moved on), many times
    # the error budget (a loaded host, or TCG, sends
    # fewer than one per period: 1,048-1,289 of 2,700 on a loaded host, 77 of 135 in the guest)
    assert m["repeats"] >= 20


@pytest.mark.hil
@pytest.mark.parametrize("firmware_core", ["python", "c"])
def test_a_brake_cmd_repeated_every_1ms_fails_safe_within_the_watchdog_on_the_virtual_bus(firmware_core):
    m = undisturbed(lambda: on_virtual_bus("repeat", repeated_brake_cmd, rate_scale=1.0, firmware_core=firmware_core),
                    "repeated BRAKE_CMD")
    check(m, slack_s=0.25)  # the CAR_STATUS that shows it, on a loaded 2-core machine
    assert np.isfinite(m["age_at_failsafe_s"])


@pytest.mark.socketcan
def test_a_brake_cmd_repeated_every_period_fails_safe_within_the_watchdog_on_vcan(vcan_channel):
    """The C core only, the one the car runs. The rule itself is each core's, and both are held to it on the
    virtual bus above; the Python reference is tied to the C core by the differential tests
    (tests/firmware_proto/test_c_firmware.py) and runs on vcan in the guest's other tests (rig emulate's default
    core: test_emulator's process test, test_hil_vcan's loop and kill tests). What vcan adds is the SocketCAN
    path under the rule (kernel queues, timestamps, two sockets), which is the same for either core
    (tests/vcan/README.md, One firmware core per rule)."""
    firmware_core = "c"

    def attempt() -> dict:
        with can.Bus(interface="socketcan", channel=vcan_channel) as car_bus, \
                can.Bus(interface="socketcan", channel=vcan_channel) as rig_bus:
            return repeated_brake_cmd(car_bus, rig_bus, rate_scale=0.05, firmware_core=firmware_core)
    m = undisturbed(attempt, "repeated BRAKE_CMD")
    check(m, slack_s=1.0)  # TCG


def replayed_cycle(car_bus: can.BusABC, rig_bus: can.BusABC, cycle: int, firmware_core: str) -> dict:
    """Arm, brake at full duty, then replay the last `cycle` BRAKE_CMD sent, in order, one per period; measure
    how many BRAKE_CMD frames the car received from the first replayed one to its fail-safe (its own clock)."""
    config = EmulatorConfig(initial_speed_mps=4.0, sensors=SensorConfig.ideal(), firmware_core=firmware_core)
    car = EmulatedCar(PARAMS, config, CODEC)
    received_s: list[float] = []
    watch_new_brake_cmds(car, received_s)
    stop = threading.Event()
    out: dict = {}
    thread = threading.Thread(target=lambda: out.update(stats=run(car_bus, car, stop)), daemon=True)
    thread.start()
    try:
        rig = Sender(rig_bus, 1.0)
        rig.wait(lambda: rig.status is not None and rig.status["state"] == CarState.DISARMED, 60.0, "car DISARMED")
        started = rig.now()
        rig.wait(lambda: rig.now() > started + 0.1, 1.0, "streams")
        for attempt in range(3):  # as above: a stall just before the ARM may make the car refuse it
            rig.command(RigCommand.ARM)
            try:
                rig.wait(lambda: rig.status["state"] == CarState.ARMED, 1.0, "car ARMED")
                break
            except AssertionError as exc:
                if attempt == 2:
                    raise AssertionError(f"{exc}; the car's reason: {car.firmware.arm_refused!r}") from None
                seen = len(rig.states)
                rig.wait(lambda seen=seen: len(rig.states) > seen + 1, 1.0, "a CAR_STATUS with the new token")
        full_brake(rig, car, 2.0, _car_stopper(stop, thread, out), ready=lambda: len(rig.full_duty) >= cycle)
        received_before = len(received_s)
        rig.cycle = rig.full_duty[-cycle:]  # from now on the recorded frames again and again, one per period
        t_replay = rig.now()
        t_fail = rig.wait(lambda: rig.status["state"] == CarState.FAILSAFE, 5.0, "CAR_STATUS FAILSAFE")
        rig.wait(lambda: rig.now() > t_fail + 0.3, 1.0, "more replays")
        fw = car.firmware
        failsafe = [tr for tr in fw.transitions if tr.new == CarState.FAILSAFE]
        replayed = received_s[received_before:]
        out.update(failsafe=failsafe, replayed_frames=rig.replayed, seen_failsafe_s=t_fail - t_replay,
                   frames_to_failsafe=sum(1 for t in replayed if t <= failsafe[0].t_s) if failsafe else None,
                   armed_after=[s for t, s in rig.states if t > t_fail and s == CarState.ARMED],
                   state_end=fw.state, torque_end_Nm=float(car.brakes.torque_Nm.max()), tick_s=car.dt_s,
                   latched=set(fw.latched))
        print(f"replayed cycle of {cycle} BRAKE_CMD ({firmware_core}): fail-safe after {out['frames_to_failsafe']} "
              f"replayed frames received (car clock), seen on the bus after {out['seen_failsafe_s'] * 1e3:.1f} ms; "
              f"{failsafe[0].reason if failsafe else 'never'}")
    finally:
        stop.set()
        thread.join(timeout=10)
    return out


@pytest.mark.hil
@pytest.mark.parametrize("firmware_core", ["python", "c"])
@pytest.mark.parametrize("cycle", [5, 16, 17])
def test_a_replayed_cycle_of_brake_cmds_fails_safe_on_the_stale_challenge_on_the_virtual_bus(cycle, firmware_core):
    """The replayed frames echo challenges the car retires within 2 periods (8 frames at 1 per ms); then each is
    ERROR and the window's budget (4) fails safe at the 5th, plus the update after it: 14 frames (16 included:
    byte for byte a live sender but for the challenge)."""
    config = EmulatorConfig().firmware
    bound = round(2 * config.challenge_period_s / 0.001) + config.error_budget + 2
    m = undisturbed(lambda: on_virtual_bus("replay", replayed_cycle, cycle, firmware_core), "replayed BRAKE_CMDs")
    assert m["failsafe"], "the car never failed safe"
    # the frames received in the car's tick of the crossing frame, before its update, are counted too: a late
    # car catches up by the receive queue (max lag over one 1 ms period each)
    late = int(m["stats"].max_lag_s / 0.001) + 2
    assert m["frames_to_failsafe"] <= bound + late, (m["frames_to_failsafe"], bound, late)
    # the error score, or (a sender stall longer than a watchdog on a loaded host) a timeout first: safe as well
    assert m["latched"] <= {"BRAKE_CMD invalid", "BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT"} and m["latched"]
    assert m["armed_after"] == [] and m["state_end"] == CarState.FAILSAFE
    assert m["torque_end_Nm"] < 0.01 * PARAMS.brake.torque_max_rear_Nm


def test_full_brake_tells_a_machine_stall_from_a_car_that_never_brakes():
    """The retry is only for a run the record shows was stalled: a car that never brakes without a stall is
    still a failure; the same with a car-loop lag of 50 ms (more than the 20 ms watchdog) is Disturbed."""
    from types import SimpleNamespace
    car = SimpleNamespace(brakes=SimpleNamespace(torque_Nm=np.zeros(4)),
                          firmware=SimpleNamespace(brake_timeout_s=0.020))
    with can.Bus(interface="virtual", channel=f"stall-{uuid.uuid4().hex[:8]}") as bus:
        rig = Sender(bus, 1.0)
        with pytest.raises(AssertionError, match="not a machine stall"):
            full_brake(rig, car, 0.1, lambda: 0.0)
        with pytest.raises(Disturbed, match="50.0 ms stall"):
            full_brake(rig, car, 0.1, lambda: 0.050)
