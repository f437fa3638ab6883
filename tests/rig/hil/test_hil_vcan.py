"""HIL across processes on real SocketCAN (vcan0, in the QEMU guest: make test-vcan).

`rig emulate` (the emulated car) and `rig run` (the loop) are separate processes on vcan0. The guest runs
under TCG, where one tick of the emulated car costs milliseconds and more when the host is busy, so the
rate scale (every rate of the contract x scale, every timeout / scale) is measured, not chosen: the
module times a fresh import once, and each test the car's tick, under the load of the moment
(tests/guest_speed.py), and runs at the largest scale (at most 0.1; at most 0.05 for the watchdog test)
at which the car needs under a fifth of a CPU; start-up timeouts follow the measured import time. On a
quiet machine that is 0.1, as before; with a host core kept busy it goes down (0.05 with one busy core
and load ~5: the suite passed in 15 min; a third of a CPU at load ~8 was too much). The closed vs open loop test
also relaxes the car's watchdogs (brake 50 ms instead of 20 ms at full rate): a stall of the loop's process
would otherwise put the car in fail-safe mid-run; the watchdog test keeps them. Behaviour only, waiting on
readiness (frames on the bus, a process's exit), never on a fixed sleep: both runs complete, the closed
loop brakes over the wire and the open loop does not, and a loop process killed with SIGKILL while
braking is caught by the car's own brake watchdog; the killed run's record stays readable; and a live
BRAKE_CMD sender that stops and is followed by a replay of its recorded frames (a cycle of 16, one per BRAKE_CMD
period) leaves the emulated car (the C core) braking no longer than the freshness bound (docs/safety.md, Freshness).
"""
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_proto.codec import CarState, Codec, RigCommand
from repo_paths import REPO

pytestmark = pytest.mark.socketcan

MAX_RATE_SCALE = 0.1
MAX_KILL_RATE_SCALE = 0.05  # the brake watchdog test: twice the headroom for a starved guest
SPEED_KPH_FULL_SCALE = 50.0
CODEC = Codec()
WATCHED = ("BRAKE_CMD", "CAR_STATUS")


def rig(*args: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli", *args]


class BusWatch:
    """BRAKE_CMD and CAR_STATUS frames on the channel (kernel-filtered), decoded, with kernel timestamps."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=False,
                           can_filters=[{"can_id": CODEC.spec(n).frame_id, "can_mask": 0x7FF} for n in WATCHED])
        self.codec = CODEC
        self.frames: list[tuple[float, str, dict]] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            msg = self.bus.recv(timeout=0.2)
            if msg is None:
                continue
            try:
                d = self.codec.decode(msg)
            except ValueError:
                continue
            with self.lock:
                self.frames.append((msg.timestamp, d.name, dict(d.values)))

    def snapshot(self):
        with self.lock:
            return sorted(self.frames, key=lambda f: f[0])

    def wait_for(self, predicate, timeout_s: float, what: str, context=lambda: "", alive=()):
        """The first frame satisfying predicate; fails after timeout_s, or as soon as a process of `alive`
        has exited, with context() (the processes' output)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for frame in self.snapshot():
                if predicate(frame):
                    return frame
            for proc in alive:
                if proc.poll() is not None:
                    pytest.fail(f"no {what} on the bus: {' '.join(proc.args[2:5])} exited with status "
                                f"{proc.returncode}\n{context()}")
            time.sleep(0.1)
        pytest.fail(f"no {what} on the bus within {timeout_s} s\n{context()}")

    def wait_until_steady(self, name: str, period_s: float, timeout_s: float, window_s: float = 5.0, alive=()):
        """Wait until frame `name` has come at >= 95 % of its rate for window_s: the sender keeps real time.

        A process just started in the guest competes with its own late imports and page-cache misses
        for a while; a run started then sees a car in slow motion.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            now = time.time()
            n = sum(1 for t, frame_name, _ in self.snapshot() if frame_name == name and t > now - window_s)
            if n >= 0.95 * window_s / period_s:
                return
            if any(proc.poll() is not None for proc in alive):
                pytest.fail(f"{name}: its sender exited before it kept its rate")
            time.sleep(0.5)
        pytest.fail(f"{name} never kept 95 % of its rate ({1 / period_s:g} Hz) for {window_s:g} s")

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)
        self.bus.shutdown()


@pytest.fixture(scope="module")
def import_s() -> float:
    import guest_speed
    return guest_speed.measure(max_scale=MAX_RATE_SCALE).import_s


@pytest.fixture
def speed(import_s):
    """Measured again before each test (a second, the car's tick only): the host's load changes within a
    module's minutes, and the scale must be the one the guest can keep now."""
    import guest_speed
    measured = guest_speed.measure(max_scale=MAX_RATE_SCALE, import_s=import_s)
    print(f"guest speed: {measured}")
    return measured


@pytest.fixture(scope="module")
def watch(vcan_channel):
    w = BusWatch(vcan_channel)
    yield w
    w.close()


@contextlib.contextmanager
def running_emulator(channel: str, watch: BusWatch, rate_scale: float, log: Path, start_timeout_s: float,
                     config_toml: str = "", firmware: str = "python"):
    """`rig emulate` on the channel at rate_scale, rolling at the entry speed, with the firmware core `firmware`,
    until the block ends."""
    import sim
    car = sim.load_preset("scale10")
    speed_kph = sim.car_speed_mps(car, SPEED_KPH_FULL_SCALE / 3.6) * 3.6
    config = []
    if config_toml:
        (log.parent / "emulator.toml").write_text(config_toml)
        config = ["--config", str(log.parent / "emulator.toml")]
    started = time.time()
    with open(log, "w") as out:
        proc = subprocess.Popen(rig("emulate", "--bus", f"socketcan:{channel}", "--car", "scale10", *config,
                                    "--firmware", firmware,
                                    "--rate-scale", str(rate_scale), "--speed-kph", f"{speed_kph:.3f}"),
                                stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
    proc.log_path = log
    try:
        watch.wait_for(lambda f: f[0] > started and f[1] == "CAR_STATUS", start_timeout_s,
                       "CAR_STATUS from `rig emulate`", lambda: log.read_text(), alive=(proc,))
        watch.wait_until_steady("CAR_STATUS", CODEC.spec("CAR_STATUS").period_s / rate_scale, start_timeout_s,
                                window_s=max(5.0, 0.5 / rate_scale), alive=(proc,))
        yield proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()


GUEST_SESSION = "[session]\nspeed_tolerance = 0.1\n"


def start_run(channel: str, runs_dir: Path, controller: str, duration_s: float,
              rate_scale: float) -> subprocess.Popen:
    """`rig run` in its own process; its output goes to runs_dir/rig-run.out (read it with run_output).

    The entry-speed band is 10 % (GUEST_SESSION), not 2 %: a starved guest runs the loop at 25 Hz with half
    its sensor samples late, and its speed hold then circles the target by more than 2 % for the whole
    approach (one core busy: 8.5 % over after 600 s, the run aborted). What these runs claim, braking or not
    over the wire and the car's fail-safe, does not depend on entering within 2 %."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    config = runs_dir / "guest-session.toml"
    config.write_text(GUEST_SESSION)
    with open(runs_dir / "rig-run.out", "w") as out:
        return subprocess.Popen(
            rig("run", "--bus", f"socketcan:{channel}", "--car", "scale10", "--maneuver", "fishhook",
                "--speed-kph", str(SPEED_KPH_FULL_SCALE), "--controller", controller, "--rate-scale", str(rate_scale),
                "--duration-s", str(duration_s), "--rt-priority", "10", "--runs-dir", str(runs_dir),
                # the car on vcan0 is `rig emulate` in another process: to the rig, a real car, which it arms
                # only after a check record and the operator's yes; this test is the operator
                "--skip-check", "--yes", "--config", str(config)),
            stdout=out, stderr=subprocess.STDOUT, cwd=REPO)


def run_output(runs_dir: Path) -> str:
    return (runs_dir / "rig-run.out").read_text(errors="replace")


def only_run_dir(runs_dir: Path) -> Path:
    dirs = [d for d in runs_dir.iterdir() if (d / "run.json").exists()]
    assert len(dirs) == 1, dirs
    return dirs[0]


def run_summary(run_dir: Path) -> str:
    """Ticks per phase, steering, speed and roll of a run: what a failed comparison needs to be read."""
    from rig.hil.record import read_trace
    t = read_trace(run_dir / "trace.arrow")
    phase = np.asarray(t.column("phase").to_pylist())
    col = lambda name: t.column(name).to_numpy(zero_copy_only=False)  # noqa: E731
    lines = [f"{run_dir.name}: {json.loads((run_dir / 'run.json').read_text())['status']}"]
    for name in dict.fromkeys(phase):
        m = phase == name
        lines.append(f"  {name}: {m.sum()} ticks, |steer| max {np.degrees(np.nanmax(np.abs(col('steer_cmd_rad')[m]))):.2f} deg, "
                     f"speed {np.nanmin(col('speed_est_mps')[m]) * 3.6:.2f}..{np.nanmax(col('speed_est_mps')[m]) * 3.6:.2f} "
                     f"km/h, |roll| max {np.degrees(np.nanmax(np.abs(col('roll_est_rad')[m]))):.2f} deg, "
                     f"throttle {np.nanmin(col('throttle_cmd')[m]):.2f}..{np.nanmax(col('throttle_cmd')[m]):.2f}")
    return "\n".join(lines)


def brake_duty(values: dict[str, float]) -> float:
    """The largest wheel duty of one decoded BRAKE_CMD (its challenge echo is no duty)."""
    return max(values[f"brake_duty_{w}"] for w in ("fl", "fr", "rl", "rr"))


def max_brake_duty(run_dir: Path, phase: str) -> float:
    """The largest wheel duty the rig commanded in one phase of the run (from trace.arrow), checked against the
    BRAKE_CMD frames it put on the wire (frames.log): the wire's largest duty is at least the phase's."""
    from rig.hil.record import read_frames, read_trace
    trace = read_trace(run_dir / "trace.arrow")
    in_phase = np.asarray(trace.column("phase").to_pylist()) == phase
    assert in_phase.any(), f"no {phase} rows in {run_dir / 'trace.arrow'}"
    commanded = max(float(trace.column(f"brake_duty_{w}").to_numpy()[in_phase].max()) for w in ("fl", "fr", "rl", "rr"))
    brake_id = CODEC.spec("BRAKE_CMD").frame_id
    wire = [brake_duty(CODEC.decode(m).values) for m in read_frames(run_dir / "frames.log")
            if m.arbitration_id == brake_id]
    assert wire, f"no BRAKE_CMD in {run_dir / 'frames.log'}"
    assert max(wire) >= commanded - 0.001, (max(wire), commanded)  # 0.001: the signal's resolution
    return commanded


def test_loop_and_emulated_car_as_processes_over_vcan(watch, vcan_channel, tmp_path, speed):
    # the watchdogs and the freshness challenge's period relaxed for the guest's TCG (the car lags its receive
    # queue by up to 0.25 s there): a BRAKE_CMD echoes a challenge the car still accepts 2 periods later
    relaxed = ("[firmware]\nbrake_timeout_s = 0.05\ndrive_timeout_s = 0.1\nheartbeat_timeout_s = 0.2\n"
               "challenge_period_s = 0.01\n")
    scale = speed.scale_at_most(MAX_RATE_SCALE)
    with running_emulator(vcan_channel, watch, scale, tmp_path / "emulate.out", speed.start_timeout_s,
                          relaxed) as emulator:
        run_both_controllers(emulator, vcan_channel, tmp_path, scale, speed.start_timeout_s)


def run_both_controllers(emulator, vcan_channel: str, tmp_path: Path, rate_scale: float, start_timeout_s: float):
    dirs = {}
    for controller in ("none", "pid-ltr"):
        runs = tmp_path / controller
        proc = start_run(vcan_channel, runs, controller, duration_s=1.0, rate_scale=rate_scale)
        # the run's own phases time out (stretched by 1 / rate scale); this only bounds a hung process
        proc.wait(timeout=start_timeout_s + 60 / rate_scale)
        out = run_output(runs)
        run_dir = only_run_dir(runs)
        meta = json.loads((run_dir / "run.json").read_text())
        assert meta["status"] == "complete", out
        assert proc.returncode in (0, 1), out  # 1: the timing budget broke, which TCG cannot keep
        # the run went through connect, calibrate, arm, approach and maneuver: each needs valid IMU frames
        assert meta["config"]["bus"]["interface"] == "socketcan" and meta["frames"]["rx"]["IMU_GYRO"] > 0
        assert sum(meta["frames"]["rejected"].values()) == 0
        from rig.hil.record import read_frames
        assert len(read_frames(run_dir / "frames.log")) == len(read_frames(run_dir / "frames.blf"))
        dirs[controller] = run_dir
    # Functional: the closed loop braked over the wire and the open loop did not. Whether it lowers the
    # peak roll is timing truth the guest cannot give (TCG stalls of 100 ms and more inside a 5 Hz roll
    # mode); test_hil_virtual checks it on the host, where these two runs over a cross-process bus cut
    # the peak roll by 12-14 %.
    summaries = "\n".join(run_summary(d) for d in dirs.values())
    # (after the maneuver both runs brake to a stop: only the maneuver's duties tell the controllers apart)
    assert max_brake_duty(dirs["none"], "maneuver") == 0.0, summaries
    assert max_brake_duty(dirs["pid-ltr"], "maneuver") > 0.05, summaries
    assert emulator.poll() is None


def test_killing_the_loop_process_makes_the_car_release_its_brakes(watch, vcan_channel, tmp_path, speed):
    scale = speed.scale_at_most(MAX_KILL_RATE_SCALE)
    with running_emulator(vcan_channel, watch, scale, tmp_path / "emulate.out", speed.start_timeout_s) as emulator:
        released_after_s = kill_while_braking(emulator, watch, vcan_channel, tmp_path / "runs", scale,
                                              speed.start_timeout_s)
    # the watchdog (20 ms / rate scale) fired, seen at the next CAR_STATUS (10 ms / rate scale), give or
    # take the emulated car's lag behind its receive queue under TCG (0.25 s seen) and the real time a guest
    # starved by a busy host made the car give up (its clock fell that far behind, which it says when it stops).
    # Its timing to the tick is tested on the host (test_firmware, test_hil_virtual's pulled bus); here: it
    # fires, in time. The lag allowance grows as the measured scale shrinks (a slower guest: a longer catch-up)
    timeout_s, status_period_s, tcg_lag_s = 0.020 / scale, 0.010 / scale, max(0.5, 0.025 / scale)
    import guest_speed
    emulate_said = emulator.log_path.read_text()
    starved_s = guest_speed.given_up_s(emulate_said)
    assert timeout_s <= released_after_s + 0.01 <= timeout_s + status_period_s + tcg_lag_s + starved_s, \
        (released_after_s, emulate_said[-500:])


def kill_while_braking(emulator, watch: BusWatch, vcan_channel: str, runs: Path, rate_scale: float,
                       start_timeout_s: float) -> float:
    """Kill `rig run` while it brakes; returns the time from its last BRAKE_CMD to the car's FAILSAFE."""
    started = time.time()
    proc = start_run(vcan_channel, runs, "pid-ltr", duration_s=3.0, rate_scale=rate_scale)
    try:
        # readiness: the loop brakes once it has connected, calibrated, armed and reached the maneuver
        watch.wait_for(lambda f: f[0] > started and f[1] == "BRAKE_CMD" and brake_duty(f[2]) > 0.05,
                       start_timeout_s + 60 / rate_scale, "a braking BRAKE_CMD from the loop",
                       lambda: f"rig run:\n{run_output(runs)}\nrig emulate:\n{emulator.log_path.read_text()[-3000:]}",
                       alive=(proc, emulator))
        proc.send_signal(signal.SIGKILL)  # the loop dies mid-braking, no chance to disarm
        killed = time.time()
        proc.wait(timeout=30)
        failsafe = watch.wait_for(lambda f: f[1] == "CAR_STATUS" and f[0] > killed - 0.05
                                  and int(f[2]["state"]) == CarState.FAILSAFE, 60 / rate_scale * 0.05,
                                  "CAR_STATUS in FAILSAFE", alive=(emulator,))
    finally:
        if proc.poll() is None:
            proc.kill()
    frames = watch.snapshot()
    last_brake = max(t for t, name, _ in frames if name == "BRAKE_CMD" and t <= failsafe[0])
    assert failsafe[2]["fault_brake_cmd_timeout"] == 1.0
    # the killed run's record is readable up to the kill
    run_dir = only_run_dir(runs)
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["status"] == "running"  # it never closed: the process was killed
    from rig.hil.record import read_frames, read_trace
    from runformat.trace import trace_format
    log = read_frames(run_dir / "frames.log")
    assert log and log[-1].timestamp > last_brake - 0.5
    # the record writer outlives the loop: it drains the batches already in its pipe, then closes the
    # stream into an IPC file. Readiness is that file (under TCG with a busy host the drain took seconds,
    # and a read before it saw only the approach); a writer that never finishes fails here
    deadline = time.monotonic() + start_timeout_s + 60
    while trace_format(run_dir / "trace.arrow") != "arrow-ipc-file":
        assert time.monotonic() < deadline, "the record writer never closed trace.arrow after the loop was killed"
        time.sleep(0.2)
    trace = read_trace(run_dir / "trace.arrow")
    assert trace.num_rows > 0 and "maneuver" in trace.column("phase").to_pylist()
    assert os.path.getsize(run_dir / "run.rrd") > 0
    return failsafe[0] - last_brake


REPLAY_CYCLE = 16  # byte for byte a live sender under the 4-bit counter but for the challenge


def test_a_replayed_cycle_of_brake_cmds_makes_the_emulated_car_fail_safe_within_the_freshness_bound(
        watch, vcan_channel, speed, tmp_path):
    """`rig emulate --firmware c`: the core the car runs. The freshness rule is each core's and both are held
    to it on python-can's virtual bus (tests/firmware_proto/test_repeated_frame_watchdog.py, cycles 5, 16, 17),
    and the differential tests tie the Python reference to the C core (tests/firmware_proto/test_c_firmware.py);
    the Python core runs on vcan in the loop and kill tests above. What vcan adds, a second process and the
    kernel's queues and timestamps between the replaying sender and the car, is the same for either core."""
    firmware = "c"
    scale = speed.scale_at_most(MAX_KILL_RATE_SCALE)
    with running_emulator(vcan_channel, watch, scale, tmp_path / "emulate.out", speed.start_timeout_s,
                          firmware=firmware) as emulator:
        released_after_s, allowed_s = replay_after_the_live_sender(emulator, watch, vcan_channel, scale)
    # and the real time a guest starved by a busy host made the car give up (its clock fell that far behind)
    import guest_speed
    emulate_said = emulator.log_path.read_text()
    assert released_after_s <= allowed_s + guest_speed.given_up_s(emulate_said), \
        (released_after_s, allowed_s, emulate_said[-500:])


def replay_after_the_live_sender(emulator, watch: BusWatch, channel: str, rate_scale: float) -> tuple[float, float]:
    """The test is the rig (heartbeat, DRIVE_CMD and BRAKE_CMD at their scaled rates, echoing the car's newest
    challenge): it arms the car, brakes at full duty, then stops the live BRAKE_CMD and replays its last 16 frames
    in order, one per BRAKE_CMD period (1 ms of the contract: 1 / rate_scale ms here), the other streams live.
    The car's FAILSAFE must show on the bus within the bound, watchdog + one challenge period + one tick, of the
    last live BRAKE_CMD (kernel timestamps), scaled and allowed the next CAR_STATUS and the TCG lag as the kill
    test is; and the car must not arm again. Returns the time to FAILSAFE and that allowance."""
    from brake_sender import Sender
    slow = 1.0 / rate_scale
    context = lambda: f"rig emulate:\n{emulator.log_path.read_text()[-3000:]}"  # noqa: E731
    with can.Bus(interface="socketcan", channel=channel) as bus:
        rig_side = Sender(bus, rate_scale)

        def statuses(k: int, what: str) -> None:  # k more CAR_STATUS frames received
            seen = len(rig_side.states)
            rig_side.wait(lambda: len(rig_side.states) >= seen + k, 2.0 * slow, what)
        rig_side.wait(lambda: rig_side.status is not None and rig_side.status["state"] == CarState.DISARMED,
                      60.0 * slow, "car DISARMED")
        started = rig_side.now()
        rig_side.wait(lambda: rig_side.now() > started + 0.1 * slow, 1.0 * slow, "streams")
        for _ in range(5):  # a guest stall longer than a watchdog before the replay: arm again (CLEAR first)
            if rig_side.status["state"] == CarState.FAILSAFE:
                rig_side.brake = 0.0
                rig_side.full_duty = []
                rig_side.command(RigCommand.CLEAR)
                rig_side.wait(lambda: rig_side.status["state"] == CarState.DISARMED, 2.0 * slow, "car DISARMED")
            statuses(2, "a CAR_STATUS with the token")
            rig_side.command(RigCommand.ARM)
            try:
                rig_side.wait(lambda: rig_side.status["state"] == CarState.ARMED, 2.0 * slow, "car ARMED")
            except AssertionError:
                continue
            rig_side.brake = 1.0
            rig_side.wait(lambda: len(rig_side.full_duty) >= REPLAY_CYCLE
                          or rig_side.status["state"] != CarState.ARMED, 2.0 * slow, "16 full-duty BRAKE_CMD")
            statuses(1, "a CAR_STATUS while braking")
            if rig_side.status["state"] == CarState.ARMED:
                break
        else:
            pytest.fail(f"the car never stayed ARMED while braking live; {context()}")
        rig_side.cycle = rig_side.full_duty[-REPLAY_CYCLE:]  # from the next BRAKE_CMD on: the recording
        switched = time.time()  # every live frame was sent before this (the same thread sends them all)
        t_replay = rig_side.now()
        rig_side.wait(lambda: rig_side.status["state"] == CarState.FAILSAFE, 10.0 * slow, "CAR_STATUS FAILSAFE")
        rig_side.wait(lambda: rig_side.now() > t_replay + 0.5 * slow, 1.0 * slow, "more replays")
    frames = watch.snapshot()
    last_live = max(t for t, name, _ in frames if name == "BRAKE_CMD" and t <= switched)
    failsafe = next(f for f in frames if f[1] == "CAR_STATUS" and f[0] > last_live
                    and int(f[2]["state"]) == CarState.FAILSAFE)
    replayed = sum(1 for t, name, _ in frames if name == "BRAKE_CMD" and last_live < t <= failsafe[0])
    assert rig_side.replayed > replayed >= 1, (rig_side.replayed, replayed)
    assert failsafe[2]["fault_brake_cmd_invalid"] == 1.0 or failsafe[2]["fault_brake_cmd_timeout"] == 1.0
    bound_s = (0.020 + 0.004 + 0.001) / rate_scale  # watchdog + one challenge period + one tick, scaled
    # the car's lag behind its receive queue under TCG (the kill test's allowance) counts twice here: the replay
    # keeps the queue as full as the live sender did, so the car takes the last live frame late and still lags
    # when it sends the FAILSAFE status (one lag allowed: 1.53 s seen against 1.50 s at scale 0.04, the C core)
    status_period_s, tcg_lag_s = 0.010 / rate_scale, max(0.5, 0.025 / rate_scale)
    released_after_s = failsafe[0] - last_live
    print(f"replayed cycle of {REPLAY_CYCLE} over vcan at scale {rate_scale:g}: FAILSAFE on the bus "
          f"{released_after_s * 1e3:.0f} ms after the last live BRAKE_CMD ({replayed} replayed frames before it; "
          f"bound {bound_s * 1e3:.0f} ms + status {status_period_s * 1e3:.0f} ms + 2 x TCG lag "
          f"{tcg_lag_s * 1e3:.0f} ms)")
    after = [int(f[2]["state"]) for f in frames if f[1] == "CAR_STATUS" and f[0] > failsafe[0]]
    assert after and CarState.ARMED not in after, after
    assert emulator.poll() is None
    return released_after_s, bound_s + status_period_s + 2 * tcg_lag_s
