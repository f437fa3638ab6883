"""HIL on the host: the emulated 1/10 car (firmware_proto.emulator) and the rig's loop. Closed loop against
open loop and the run record with the car in its own process (rig.hil.car_process, python-can `serial` over a
pty); a crashed car process, a car that outlives no parent, two runs at once. The tests that look inside
the car (its firmware state, its brake torque) or inject frames as a third node run it in a thread on a
python-can `virtual` bus: injected bad frames, stale sensors, a pulled bus with the car's watchdog,
Ctrl-C / E-stop / exception shutdowns.

The loop runs at half rate (500 Hz, every frame rate and timeout of the contract scaled by 0.5) so the
tests keep their timing on a shared 2-core machine; `bench/bench_loop.py` measures 1 kHz."""
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid

import can
import numpy as np
import pytest

import sim
from firmware_proto.codec import CarState, Codec, Fault, Transmitter
from firmware_proto import e2e
from firmware_proto.rx_check import RxChecker
from rig.hil.busconfig import BusConfig
from rig.campaign.demo import maneuver_peaks
from rig.hil.car_process import CarProcess, CarProcessError
from rig.hil.harness import emulated_car, process_car
from rig.control.config import load_config
from rig.control.controller import RolloverController
from rig.hil.loop import LoopConfig, RigLoop, StopFlag
from rig.hil.record import read_frames, read_trace, run_json
from runformat.run import SCHEMA
from rig.hil.scheduler import RealtimeRequest
from rig.hil.timing import longest_run
from rig.hil import session

from car_settings import RELAXED_WATCHDOGS

pytestmark = pytest.mark.hil  # the rig's fixed-rate loop in real time against the emulated car

RATE_SCALE = 0.5
RATE_HZ = 1000.0 * RATE_SCALE
MANEUVER_S = 1.0  # the fishhook's peak roll comes at ~0.47 s on the 1/10 car


@pytest.fixture(scope="module")
def car():
    return sim.load_preset("scale10")


@pytest.fixture(scope="module")
def fishhook(car):
    speed = sim.car_speed_mps(car, 50 / 3.6)
    return sim.fishhook(car, speed, handwheel_03g_rad=sim.delta_03g(car), duration_s=MANEUVER_S)


def loop_config(**changes) -> LoopConfig:
    base = dict(rate_hz=RATE_HZ, rate_scale=RATE_SCALE, spin_s=0.0, phase_guard_s=300e-6,
                realtime=RealtimeRequest(priority=10))
    base.update(changes)
    return LoopConfig(**base)


class FlakyBus:
    """The rig's side of a bus that can drop received frames or die (a pulled cable) on cue."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.drop = None  # predicate(msg) -> True to lose the frame
        self.dead = threading.Event()

    def recv(self, timeout=None):
        if self.dead.is_set():
            time.sleep(timeout or 0)
            raise can.CanOperationError("the CAN cable was pulled")
        msg = self.bus.recv(timeout)
        if msg is not None and self.drop is not None and self.drop(msg):
            return None
        return msg

    def send(self, msg, timeout=None):
        if self.dead.is_set():
            raise can.CanOperationError("the CAN cable was pulled")
        self.bus.send(msg, timeout)

    def shutdown(self):
        self.bus.shutdown()


class TapBus:
    """The rig's side of a bus, passing everything through and keeping the car's newest CAR_STATUS and
    the rig's newest BRAKE_CMD: what a test can know of a car in another process."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.codec = Codec()
        self.car_state = None
        self.brake_duty = 0.0

    def fileno(self):
        return self.bus.fileno()

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if msg is not None and msg.arbitration_id == 0x200:
            with contextlib.suppress(ValueError):
                self.car_state = CarState(int(self.codec.decode(msg).values["state"]))
        return msg

    def send(self, msg, timeout=None):
        if msg.arbitration_id == 0x20:
            values = self.codec.decode(msg).values  # the wheels' duties, not the challenge echo
            self.brake_duty = max(values[f"brake_duty_{w}"] for w in ("fl", "fr", "rl", "rr"))
        self.bus.send(msg, timeout)

    def wait_for(self, predicate, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate(self):
            assert time.monotonic() < deadline, f"the run never got there (car {self.car_state})"
            time.sleep(0.002)


def process_run(tmp_path, car, maneuver, controller="pid-ltr", during=None, stop=None):
    """One HIL run with the car in its own process; `during(link, tap)` runs in a thread alongside."""
    stop = stop or StopFlag()
    spec = session.RunSpec(bus=BusConfig.parse("virtual:unused"), car=car, maneuver=maneuver, controller=controller,
                           loop=loop_config(), runs_dir=tmp_path)
    with process_car(car, RATE_SCALE, maneuver.speed_mps, realtime=RealtimeRequest(priority=10),
                     on_exit=stop.set, firmware=RELAXED_WATCHDOGS) as link:
        tap = TapBus(link.bus)
        with alongside(during, link, tap):
            outcome = session.run(spec, bus=tap, stop=stop)
    return outcome, link


@contextlib.contextmanager
def alongside(during, *args):
    """Run during(*args) in a thread for the block (nothing if during is None)."""
    helper = threading.Thread(target=during, args=args, daemon=True) if during is not None else None
    if helper is not None:
        helper.start()
    yield
    if helper is not None:
        helper.join(timeout=10)


def hil_run(tmp_path, car, maneuver, controller="pid-ltr", during=None, loop=None, stop=None, bus_wrapper=None,
            firmware_core="python"):
    """One HIL run with the car in a thread on a virtual bus; `during(worker, bus)` runs in a thread
    alongside. Returns (outcome, worker)."""
    bus_cfg = BusConfig.parse(f"virtual:hil-{uuid.uuid4().hex[:8]}")
    spec = session.RunSpec(bus=bus_cfg, car=car, maneuver=maneuver, controller=controller,
                           loop=loop or loop_config(), runs_dir=tmp_path)
    raw = bus_cfg.open()
    bus = bus_wrapper(raw) if bus_wrapper else raw
    try:
        with emulated_car(car, bus_cfg, RATE_SCALE, maneuver.speed_mps,
                          realtime=RealtimeRequest(priority=10), firmware_core=firmware_core) as worker, \
                alongside(during, worker, bus):
            outcome = session.run(spec, bus=bus, stop=stop)
        return outcome, worker
    finally:
        raw.shutdown()


def wait_for_phase(worker, *, after_s: float = 0.0, braking: bool = False):
    """Block until the emulated car is ARMED (and braking, if asked), plus after_s of car time."""
    car = worker.car
    deadline = time.monotonic() + 20
    while (car.firmware.state != CarState.ARMED or (braking and car.brakes.torque_Nm.max() < 0.05)) \
            and time.monotonic() < deadline:
        time.sleep(0.001)
    start = car.t_s
    while car.t_s < start + after_s and time.monotonic() < deadline:
        time.sleep(0.001)


# A claim about the controller (the closed loop lowers the peak roll) needs a run the machine did not
# disturb in the maneuver: on a loaded 2-core VM the whole VM stalls now and then (10-50 ms seen in CI),
# and a stall at the fishhook's first roll peak delays the brakes by as much (a 40 ms delay alone costs
# half the controller's cut in SIL: peak roll 0.86 -> 0.95 of open loop). Such a run is repeated; the
# record itself says it was disturbed (a late wake-up, a gap in the IMU stream), which is checked here.
MAX_STALL_TICKS = 3  # 6 ms at 500 Hz: a third of the car's brake-command timeout at this rate scale
ATTEMPTS = 3


def maneuver_disturbance(run_dir) -> str | None:
    """Why a run cannot stand for the controller (a stall in its maneuver phase, from its trace), or None."""
    trace = read_trace(run_dir / "trace.arrow")
    in_maneuver = np.asarray(trace.column("phase").to_pylist()) == "maneuver"
    period_s = 1.0 / RATE_HZ
    late = trace.column("wake_lateness_s").to_numpy(zero_copy_only=False)[in_maneuver]
    fresh = trace.column("sensors_fresh").to_numpy(zero_copy_only=False)[in_maneuver].astype(bool)
    longest = longest_run(~fresh)
    if late.size and late.max() > MAX_STALL_TICKS * period_s:
        return f"a wake-up {late.max() * 1e3:.1f} ms late in the maneuver"
    if longest > MAX_STALL_TICKS:
        return f"no IMU sample for {longest} ticks ({longest * period_s * 1e3:.0f} ms) in the maneuver"
    return None


def undisturbed(make_run, what: str):
    """make_run(attempt) -> Outcome, repeated until a run's maneuver was not disturbed (ATTEMPTS at most)."""
    reasons = []
    for attempt in range(ATTEMPTS):
        outcome = make_run(attempt)
        why = maneuver_disturbance(outcome.run_dir)
        if why is None:
            return outcome
        reasons.append(f"{outcome.run_dir.name}: {why}")
    pytest.fail(f"{what}: no undisturbed run in {ATTEMPTS} attempts ({'; '.join(reasons)})")


def test_a_stalled_maneuver_is_told_apart(tmp_path, open_and_closed):
    """The disturbance check reads the record: an undisturbed run passes it, the same run with a stall
    written into its trace (a 10 ms late wake-up, 23 ticks without an IMU sample) does not."""
    import pyarrow as pa
    import pyarrow.ipc as ipc
    run_dir = open_and_closed["pid-ltr"].run_dir
    assert maneuver_disturbance(run_dir) is None
    trace = read_trace(run_dir / "trace.arrow")
    start = trace.column("phase").to_pylist().index("maneuver") + 100
    for column, values in (("wake_lateness_s", {start: 0.0099}), ("sensors_fresh", dict.fromkeys(range(start, start + 23), 0))):
        stalled_dir = tmp_path / column
        stalled_dir.mkdir()
        data = trace.column(column).to_pylist()
        for k, v in values.items():
            data[k] = type(data[k])(v)
        table = trace.set_column(trace.column_names.index(column), column, pa.array(data, trace.schema.field(column).type))
        with ipc.new_file(stalled_dir / "trace.arrow", table.schema) as writer:
            writer.write_table(table)
        assert maneuver_disturbance(stalled_dir) is not None, column


@pytest.fixture(scope="module")
def open_and_closed(tmp_path_factory, car, fishhook):
    root = tmp_path_factory.mktemp("hil")
    return {name: undisturbed(lambda attempt, name=name: process_run(root / f"{name}-{attempt}", car, fishhook, name)[0],
                              f"the {name} fishhook")
            for name in ("none", "pid-ltr")}


def test_closed_loop_fishhook_lowers_peak_roll_against_open_loop(open_and_closed):
    none, pid = open_and_closed["none"], open_and_closed["pid-ltr"]
    assert none.result.status == "complete", none.result.status
    assert pid.result.status == "complete", pid.result.status
    p0, p1 = maneuver_peaks(none.run_dir), maneuver_peaks(pid.run_dir)
    assert math.degrees(p0["peak_roll_rad"]) > 3.0  # the open-loop fishhook at 50 km/h-equivalent is severe
    assert p1["peak_roll_rad"] < 0.93 * p0["peak_roll_rad"]
    assert p1["peak_abs_ltr"] < 0.93 * p0["peak_abs_ltr"]
    assert p0["peak_brake_torque_Nm"] == 0.0 and p1["peak_brake_torque_Nm"] > 0.1


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_closed_loop_fishhook_with_the_c_firmware_core(tmp_path, open_and_closed, car, fishhook):
    """The same closed loop against the car running the C core (firmware_proto/c/car_fw.c): armed, braked, safe."""
    workers = []

    def c_core_run(attempt):
        out, worker = hil_run(tmp_path / str(attempt), car, fishhook, "pid-ltr", firmware_core="c")
        workers.append(worker)
        return out

    out = undisturbed(c_core_run, "the C-core fishhook")
    worker = workers[-1]
    assert type(worker.car.firmware).__name__ == "CFirmware"
    assert out.result.status == "complete", out.result.status
    p0, p1 = maneuver_peaks(open_and_closed["none"].run_dir), maneuver_peaks(out.run_dir)
    assert p1["peak_brake_torque_Nm"] > 0.1
    assert p1["peak_roll_rad"] < 0.93 * p0["peak_roll_rad"] and p1["peak_abs_ltr"] < 0.93 * p0["peak_abs_ltr"]
    assert [t.new for t in worker.car.firmware.transitions][:2] == [CarState.DISARMED, CarState.ARMED]
    assert worker.car.firmware.state == CarState.DISARMED and worker.car.brakes.torque_Nm.max() < 0.05


def test_run_directory_has_every_file_readable(open_and_closed):
    out = open_and_closed["pid-ltr"]
    meta = run_json(out.run_dir)
    assert meta["schema"] == SCHEMA and meta["status"] == "complete"
    assert meta["car"]["name"] == "scale10" and meta["config"]["maneuver"]["name"] == "fishhook"
    assert meta["config"]["controller"]["name"] == "pid-ltr" and len(meta["dbc"]["sha256"]) == 64
    prov = meta["provenance"]  # the rig's software; the car's firmware identity (FW_IDENT) beside it
    assert prov["project"] == "rollover-hil-rig" and prov["python"] and prov["source"]["commit"]
    assert {"numpy", "python-can", "cantools", "rerun-sdk"} <= {k for k, v in prov["dependencies"].items() if v}
    assert meta["software"]["car_firmware"] and meta["metadata"]["notes"] == []
    assert meta["t0_epoch_s"] > 1.6e9 and meta["ended_utc"]
    log = read_frames(out.run_dir / "frames.log")
    blf = read_frames(out.run_dir / "frames.blf")
    assert len(log) == len(blf) == meta["frames_logged"] > 1000
    assert {m.arbitration_id for m in log if not m.is_rx} == {0x10, 0x20, 0x30, 0x40}  # every rig frame is logged
    assert {0x100, 0x101, 0x110, 0x120, 0x200} <= {m.arbitration_id for m in log if m.is_rx}
    stamps = np.array([m.timestamp for m in log])
    assert np.all(np.diff(stamps) >= 0) and abs(stamps[0] - meta["t0_epoch_s"]) < 30
    trace = read_trace(out.run_dir / "trace.arrow")
    assert trace.num_rows == meta["trace_rows"] == meta["ticks"]
    t_s = trace.column("t_s").to_numpy(zero_copy_only=False)
    phases = trace.column("phase").to_pylist()
    assert phases[0] == "connect" and "maneuver" in phases
    start = phases.index("maneuver")
    assert np.isnan(t_s[:start]).all() and t_s[start] == 0.0  # t = 0 is the maneuver's first tick
    t_mono = trace.column("t_mono_s").to_numpy()
    assert t_mono[start] == pytest.approx(meta["t0_mono_s"]) and np.all(np.diff(t_mono) > 0)
    assert (out.run_dir / "run.rrd").stat().st_size > 10_000
    from rerun.chunk import RrdReader
    chunks = RrdReader(str(out.run_dir / "run.rrd")).stream().to_chunks()
    rows = {}
    for chunk in chunks:
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/estimate/roll_rad"] == rows["/command/brake_duty"] == rows["/measured/imu/gyro_radps"] == trace.num_rows
    rerun = shutil.which("rerun") or os.path.join(os.path.dirname(os.sys.executable), "rerun")
    if os.path.exists(rerun):
        check = subprocess.run([rerun, "rrd", "verify", str(out.run_dir / "run.rrd")], capture_output=True,
                               text=True, env={**os.environ, "CI": "1"}, timeout=120)
        assert check.returncode == 0, check.stderr


def test_timing_statistics_are_present_and_plausible(open_and_closed):
    for out in open_and_closed.values():
        t = out.result.timing
        assert t["rate_hz"] == RATE_HZ and t["ticks"] == out.result.ticks
        # the deadline grid keeps the rate whatever the load: ticks run plus deadlines skipped span the run
        span_s = (t["ticks"] - 1) / t["achieved_rate_hz"]
        assert (t["ticks"] - 1 + t["skipped_deadlines"]) / span_s == pytest.approx(RATE_HZ, rel=0.05)
        period = 1 / RATE_HZ
        assert 0 <= t["wake_lateness_s"]["p50"] < 0.5 * period
        assert 0 < t["compute_s"]["p50"] < 0.5 * period
        assert 0 < t["sensor_to_brake_latency_s"]["p50"] < period  # phase-locked to the car's IMU frames
        assert 0 <= t["sensor_age_s"]["p50"] < t["sensor_to_brake_latency_s"]["p50"]
        assert t["overruns"] <= t["ticks"] and isinstance(t["budget"]["within_budget"], bool)
        assert out.metadata["phase_lock"]["enabled"] and out.metadata["phase_lock"]["acquisitions"] >= 1


def test_bad_frames_are_counted_and_never_acted_on(tmp_path, car, fishhook):
    codec = Codec()
    spec_gyro = codec.spec("IMU_GYRO")
    forged = {"gyro_x_radps": 7.0, "gyro_y_radps": 0.0, "gyro_z_radps": -7.0}  # a roll rate no car reaches
    sent = {"bad_crc": 0, "counter_jump": 0, "wrong_length": 0, "unknown_id": 0}

    def inject(worker, _bus):
        bus = can.Bus(interface="virtual", channel=worker.bus.channel_id)
        tx = Transmitter(codec)
        try:
            wait_for_phase(worker, after_s=0.1)
            counter = 0
            for _k in range(6):
                good = tx.message("IMU_GYRO", forged)
                bad = bytearray(good.data)
                bad[0] ^= 0x5A
                bus.send(can.Message(arbitration_id=spec_gyro.frame_id, data=bytes(bad), is_extended_id=False))
                sent["bad_crc"] += 1
                while (msg := bus.recv(0)) is not None:  # the car's latest IMU_GYRO counter
                    if msg.arbitration_id == spec_gyro.frame_id:
                        # one behind the car's newest seen here: a jump of 15 to the rig, still a jump if
                        # this thread's view is up to 13 frames stale (a loaded machine); +8 was accepted
                        # as in sequence when it lagged by 7
                        counter = (e2e.counter(msg.data) - 1) % 16
                bus.send(codec.encode("IMU_GYRO", forged, counter))
                sent["counter_jump"] += 1
                bus.send(can.Message(arbitration_id=0x101, data=bytes(good.data[:5]), is_extended_id=False))
                sent["wrong_length"] += 1
                bus.send(can.Message(arbitration_id=0x7A5, data=bytes(8), is_extended_id=False))
                sent["unknown_id"] += 1
                time.sleep(0.05)
            for _ in range(100):  # a burst
                junk = bytearray(tx.message("IMU_GYRO", forged).data)
                junk[0] ^= 0xFF
                bus.send(can.Message(arbitration_id=spec_gyro.frame_id, data=bytes(junk), is_extended_id=False))
            sent["bad_crc"] += 100
        finally:
            bus.shutdown()

    out, _ = hil_run(tmp_path, car, fishhook, "pid-ltr", during=inject)
    rejected = out.result.frames["rejected"]
    assert rejected["bad_crc"] == sent["bad_crc"]
    assert rejected["wrong_length"] == sent["wrong_length"]
    assert rejected["unknown_id"] == sent["unknown_id"]
    assert rejected["counter_jump"] >= sent["counter_jump"]  # the car's next frame after a forged one, too
    trace = read_trace(out.run_dir / "trace.arrow")
    gyro_x = trace.column("gyro_x_radps").to_numpy(zero_copy_only=False)
    assert np.nanmax(np.abs(gyro_x)) < 3.0  # no forged value ever reached the estimator
    assert np.nanmax(np.abs(trace.column("roll_rate_est_radps").to_numpy(zero_copy_only=False))) < 3.0
    assert trace.column("rx_rejected").to_numpy().sum() == sum(rejected.values())
    frames = read_frames(out.run_dir / "frames.log")
    assert sum(1 for m in frames if m.arbitration_id == 0x7A5) == sent["unknown_id"]  # logged, though refused
    assert out.result.status in ("complete",) or out.result.status.startswith("aborted: the car left ARMED")


def test_stale_sensor_data_releases_the_brakes_and_marks_the_run(tmp_path, car, fishhook):
    flaky: dict = {}

    def wrap(bus):
        flaky["bus"] = FlakyBus(bus)
        return flaky["bus"]

    def drop_imu(worker, _bus):
        wait_for_phase(worker, braking=True)
        flaky["bus"].drop = lambda m: m.arbitration_id in (0x100, 0x101)
        time.sleep(0.04)  # 40 ms = 20 sensor periods at this rate, far below the car's watchdogs
        flaky["bus"].drop = None

    out, _ = hil_run(tmp_path, car, fishhook, "pid-ltr", during=drop_imu, bus_wrapper=wrap)
    events = [e["event"] for e in out.result.safety]
    assert "brakes_released_stale_sensors" in events and "sensors_recovered" in events
    assert out.metadata["safety_ok"] is False
    trace = read_trace(out.run_dir / "trace.arrow")
    released = trace.column("brakes_released_by_safety").to_numpy(zero_copy_only=False)
    duty = np.column_stack([trace.column(f"brake_duty_{w}").to_numpy() for w in sim.WHEELS])
    assert released.any() and np.all(duty[released] == 0.0)
    # released after stale_ticks sensor periods without data, not before
    first = int(np.argmax(released))
    stale = ~trace.column("sensors_fresh").to_numpy(zero_copy_only=False)
    assert stale[first - 5: first].all()


@pytest.mark.parametrize("core", ["python", "c"])
def test_pulled_bus_leaves_a_readable_record_and_the_car_watchdog_releases_the_brakes(tmp_path, car, fishhook, core):
    flaky: dict = {}
    seen: dict = {}

    def wrap(bus):
        flaky["bus"] = FlakyBus(bus)
        return flaky["bus"]

    def pull(worker, _bus):
        wait_for_phase(worker, braking=True)
        seen["torque_before_Nm"] = float(worker.car.brakes.torque_Nm.max())
        seen["pulled_t_s"] = worker.car.t_s  # the car's clock; its last BRAKE_CMD came before this
        flaky["bus"].dead.set()
        time.sleep(0.3)
        seen["torque_after_Nm"] = float(worker.car.brakes.torque_Nm.max())
        fw = worker.car.firmware
        seen["transitions"] = list(fw.transitions)
        if core == "python":  # the reference's receiver tells the age of the newest valid BRAKE_CMD
            seen["brake_age"] = [fw.rx.status("BRAKE_CMD", tr.t_s).age_s for tr in fw.transitions
                                 if tr.new == CarState.FAILSAFE]

    out, worker = hil_run(tmp_path, car, fishhook, "pid-ltr", during=pull, bus_wrapper=wrap, firmware_core=core)
    assert type(worker.car.firmware).__name__ == {"python": "Firmware", "c": "CFirmware"}[core]
    assert out.result.status.startswith("aborted: bus error: CanOperationError: the CAN cable was pulled")
    meta = run_json(out.run_dir)
    assert meta["status"] == out.result.status
    frames = read_frames(out.run_dir / "frames.log")
    assert len(frames) == meta["frames_logged"] > 500
    assert len(read_frames(out.run_dir / "frames.blf")) == len(frames)
    trace = read_trace(out.run_dir / "trace.arrow")
    assert trace.num_rows == meta["ticks"] and "maneuver" in trace.column("phase").to_pylist()
    # the car's own watchdog caught the rig that went silent, within its timeout, and released the brakes
    timeout_s = worker.car.firmware.brake_timeout_s
    assert seen["torque_before_Nm"] > 0.05
    failsafe = [tr for tr in seen["transitions"] if tr.new == CarState.FAILSAFE]
    assert failsafe and "BRAKE_CMD" in failsafe[0].reason
    assert failsafe[0].t_s - seen["pulled_t_s"] <= timeout_s + 2 * worker.car.dt_s  # both cores
    if core == "python":
        assert seen["brake_age"][0] <= timeout_s + 2 * worker.car.dt_s
    assert seen["torque_after_Nm"] < 0.01


@pytest.mark.parametrize("core", ["python", "c"])
@pytest.mark.parametrize("estop", [False, True], ids=["ctrl-c", "e-stop"])
def test_stop_request_disarms_the_car_and_closes_the_record(tmp_path, car, fishhook, estop, core):
    stop = StopFlag()

    def press(worker, _bus):
        wait_for_phase(worker, after_s=0.2)
        stop.set("operator pressed Ctrl-C" if not estop else "operator E-stop", estop=estop)

    out, worker = hil_run(tmp_path, car, fishhook, "pid-ltr", during=press, stop=stop, firmware_core=core)
    assert type(worker.car.firmware).__name__ == {"python": "Firmware", "c": "CFirmware"}[core]
    want = CarState.ESTOP if estop else CarState.DISARMED
    assert out.result.car_state == want.name and worker.car.firmware.state == want
    assert out.result.status == ("aborted: E-stop: operator E-stop" if estop else
                                 "aborted: stopped: operator pressed Ctrl-C")
    assert run_json(out.run_dir)["status"] == out.result.status
    assert worker.car.brakes.torque_Nm.max() < 0.05
    trace = read_trace(out.run_dir / "trace.arrow")
    assert trace.column("phase").to_pylist()[-1] == "stop"
    assert read_frames(out.run_dir / "frames.blf")


def test_exception_in_the_loop_disarms_and_closes_the_record(tmp_path, car, fishhook):
    calls = {"n": 0}

    class Exploding(RolloverController):
        def step(self, frame, dt_s):
            calls["n"] += 1
            if calls["n"] == 400:
                raise ZeroDivisionError("controller bug")
            return super().step(frame, dt_s)

    bus_cfg = BusConfig.parse(f"virtual:hil-{uuid.uuid4().hex[:8]}")
    config = load_config().for_car(car)
    controller = Exploding(car, "pid-ltr", config)
    rec_dir = tmp_path / "run"
    rec_dir.mkdir()
    from rig.hil.record import Clock0, RunRecorder
    from runformat import CarRecord, RunRecord
    recorder = RunRecorder(rec_dir, bus_cfg.channel, Clock0(time.monotonic_ns(), time.time()),
                           RunRecord(status="running", car=CarRecord.of(sim.params_to_dict(car))))
    bus = bus_cfg.open()
    try:
        with emulated_car(car, bus_cfg, RATE_SCALE, fishhook.speed_mps) as worker:
            # the car thread shares this interpreter: on a heavily loaded machine it once starved past the
            # default car_lost_s (0.5 s here) before the 400th step; the longest allowed keeps this test on its
            # subject, the exception (car loss has its own test, the pulled bus)
            loop = RigLoop(bus, car, controller, loop_config(car_lost_s=1.0), recorder=recorder)
            result = loop.run(session.Session(car, controller, fishhook))
            assert isinstance(result.error, ZeroDivisionError), result.status
            assert result.status == "aborted: exception: ZeroDivisionError: controller bug"
            assert worker.car.firmware.state == CarState.DISARMED
        recorder.close(result.status, {"timing": result.timing})
    finally:
        bus.shutdown()
    meta = json.loads((rec_dir / "run.json").read_text())
    assert meta["status"] == "aborted: exception: ZeroDivisionError: controller bug"
    assert read_trace(rec_dir / "trace.arrow").num_rows == result.ticks


def test_a_car_process_that_crashes_aborts_the_run_cleanly(tmp_path, car, fishhook):
    killed = {}

    def crash(link, tap):
        tap.wait_for(lambda t: t.car_state == CarState.ARMED and t.brake_duty > 0.05)
        killed["pid"] = link.car.pid
        os.kill(link.car.pid, signal.SIGKILL)

    out, link = process_run(tmp_path, car, fishhook, during=crash)
    want = f"aborted: stopped: the emulated car process (pid {killed['pid']}) exited with status -9"
    assert out.result.status.startswith(want), out.result.status
    assert link.car.exit_status == -9
    meta = run_json(out.run_dir)
    assert meta["status"] == out.result.status
    trace = read_trace(out.run_dir / "trace.arrow")
    assert trace.num_rows == meta["ticks"] and trace.column("phase").to_pylist()[-1] == "stop"
    assert len(read_frames(out.run_dir / "frames.log")) == meta["frames_logged"]


def test_a_car_process_that_cannot_start_reports_its_status_and_stderr(car):
    from firmware_proto.emulator import EmulatorConfig
    proc = CarProcess(car, EmulatorConfig(), BusConfig(interface="serial", channel="/dev/pts/no-such-pty"))
    with pytest.raises(CarProcessError, match=r"exited at start with status 1:(.|\n)*cannot open CAN bus "
                                              r"interface='serial' channel='/dev/pts/no-such-pty'"):
        proc.start()


def test_the_car_process_dies_with_its_parent(tmp_path):
    parent = subprocess.Popen(
        [sys.executable, "-c", "import sim, sys, time\nfrom rig.hil.harness import process_car\n"
         "with process_car(sim.load_preset('scale10')) as link:\n"
         "    print(link.car.pid, flush=True)\n    time.sleep(600)\n"], stdout=subprocess.PIPE, text=True)
    try:
        car_pid = int(parent.stdout.readline())
        assert os.path.exists(f"/proc/{car_pid}")
        parent.kill()  # SIGKILL: no cleanup in the parent
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30
        while _alive(car_pid) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not _alive(car_pid)
    finally:
        if parent.poll() is None:
            parent.kill()


def _alive(pid: int) -> bool:
    """True while pid is a running process (a zombie waiting for its reaper counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_two_car_processes_at_once_do_not_cross_talk(car):
    codec = Codec()
    with process_car(car, 1.0) as a, process_car(car, 1.0) as b:
        assert a.transport != b.transport
        for link in (a, b):
            rx = RxChecker(codec, receiver="RIG")
            frames = 0
            deadline = time.monotonic() + 10
            while frames < 300 and time.monotonic() < deadline:
                msg = link.bus.recv(0.1)
                if msg is not None and msg.arbitration_id == 0x200:
                    frames += 1
                    result = rx.check(msg, time.monotonic())
                    assert result.ok or result.fault is Fault.NOT_VALID  # NOT_VALID: the supervision's start-up
            assert frames == 300 and rx.valid("CAR_STATUS", time.monotonic())
            # a second car on the link would repeat or skip CAR_STATUS counters
            totals = rx.totals()
            assert totals.counter_repeated == 0 and totals.counter_jump == 0
