"""The emulated car: frame rates, arming, braking and the watchdog, stepped and in real time on a virtual bus."""
from __future__ import annotations

import collections
import queue
import re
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
from firmware_proto.codec import CarState, Codec, Fault, RigCommand, Transmitter
from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run
from firmware_proto.firmware import FirmwareConfig
from firmware_proto.rx_check import RxChecker
from firmware_proto.sensors import SensorConfig
from rig.cli import main as rig_main
from rollover.settings import ConfigError

CODEC = Codec()
PARAMS = sim.load_preset("scale10")
DUTIES = ("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr")


class SteppedRig:
    """A scripted rig talking to an EmulatedCar tick by tick, in car time (no wall clock)."""

    def __init__(self, car: EmulatedCar):
        self.car = car
        self.tx = Transmitter(CODEC)
        self.rx = RxChecker(CODEC, receiver="RIG")
        self.received = collections.Counter()
        self.last = {}

    def send(self, name, values):
        self.car.receive(self.tx.message(name, values), self.car.t_s)

    def tick(self, brake=None, drive=True, heartbeat=True, command=None):
        """One car tick; brake=None sends no BRAKE_CMD, else its duty on all wheels."""
        k = self.car.ticks
        if heartbeat and k % 10 == 0:
            self.send("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0})
        if drive and k % 5 == 0:
            self.send("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0})
        if brake is not None:
            self.send("BRAKE_CMD", {**dict.fromkeys(DUTIES, brake), "challenge": self.challenge()})
        if command is not None:
            self.send("RIG_COMMAND", {"command": int(command), "session_token": self.token()})
        for msg in self.car.tick():
            result = self.rx.check(msg, self.car.t_s)
            assert result.ok or result.fault is Fault.NOT_VALID, result.detail  # NOT_VALID: a frame's first two
            self.received[result.name] += 1
            if result.ok:
                self.last[result.name] = result.decoded.values

    def challenge(self) -> int:
        """The car's newest challenge, from its latest IMU_ACCEL (what a BRAKE_CMD must echo)."""
        return int(self.last["IMU_ACCEL"]["challenge"]) if "IMU_ACCEL" in self.last else 0

    def token(self) -> int:
        """The car's session token, from its latest CAR_STATUS (what a RIG_COMMAND must echo)."""
        return int(self.last["CAR_STATUS"]["session_token"]) if "CAR_STATUS" in self.last else 0


def stepped_car(**config) -> tuple[EmulatedCar, SteppedRig]:
    config.setdefault("sensors", SensorConfig.ideal())
    car = EmulatedCar(PARAMS, EmulatorConfig(**config), CODEC)
    return car, SteppedRig(car)


def arm(rig: SteppedRig, ticks=100):
    for k in range(ticks):
        rig.tick(brake=0.0, command=RigCommand.ARM if k == ticks - 1 else None)
    assert rig.car.firmware.state == CarState.ARMED, rig.car.firmware.arm_refused


def test_frames_at_their_dbc_rates_in_sequence():
    car, rig = stepped_car()
    for _ in range(1000):
        rig.tick()
    expected = {s.name: round(1.0 / s.period_s) for s in CODEC.sent_by("CAR")}
    assert dict(rig.received) == expected
    assert expected["IMU_ACCEL"] == 1000 and expected["WHEEL_SPEED"] == 200
    assert rig.rx.totals().rejected == 0 and rig.rx.totals().lost == 0
    assert rig.last["CAR_STATUS"]["state"] == CarState.DISARMED
    assert rig.last["IMU_ACCEL"]["accel_z_mps2"] == pytest.approx(sim.G_MPS2, abs=0.005)
    assert rig.last["CAR_DIAG"]["fw_minor"] == 1


def test_a_late_car_catches_up_in_one_step_and_sends_each_due_frame_once():
    steady = EmulatedCar(PARAMS, EmulatorConfig(sensors=SensorConfig.ideal(), initial_speed_mps=3.0), CODEC)
    late = EmulatedCar(PARAMS, EmulatorConfig(sensors=SensorConfig.ideal(), initial_speed_mps=3.0), CODEC)
    for _ in range(7):
        steady.tick()
    frames = late.tick(7)  # 7 ticks of 1 ms: IMU frames due at every tick, WHEEL_SPEED (5 ms) once in the span
    assert late.ticks == steady.ticks == 7 and late.t_s == pytest.approx(steady.t_s)
    np.testing.assert_allclose(late.state, steady.state, rtol=1e-6, atol=1e-9)
    names = [CODEC.db.get_message_by_frame_id(m.arbitration_id).name for m in frames]
    assert len(names) == len(set(names)) and {"IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED"} <= set(names)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        late.tick(0)


def test_disarmed_car_does_not_brake():
    car, rig = stepped_car(initial_speed_mps=3.0)
    for _ in range(300):
        rig.tick(brake=1.0)
    assert car.firmware.state == CarState.DISARMED
    assert np.all(car.inputs.brake_torque_Nm == 0.0)
    assert car.outputs.speed_mps == pytest.approx(3.0, abs=1e-6)


def test_armed_braking_decelerates_and_the_watchdog_releases_within_its_timeout():
    car, rig = stepped_car(initial_speed_mps=4.0)
    arm(rig)
    for _ in range(150):
        rig.tick(brake=0.4)
    assert car.inputs.brake_torque_Nm.min() > 0.2 * PARAMS.brake.torque_max_rear_Nm
    assert rig.last["IMU_ACCEL"]["accel_x_mps2"] < -2.0
    assert car.outputs.speed_mps < 3.7
    t_last = car.t_s - car.dt_s  # the last BRAKE_CMD went in before this tick
    timeout = car.firmware.brake_timeout_s
    while car.firmware.state == CarState.ARMED:
        rig.tick(brake=None)
        assert car.t_s < t_last + 0.05, "watchdog never fired"
    assert car.firmware.state == CarState.FAILSAFE
    assert timeout <= car.t_s - t_last <= timeout + 2 * car.dt_s
    peak = car.inputs.brake_torque_Nm.copy()
    for _ in range(150):
        rig.tick(brake=None)
    assert np.all(car.inputs.brake_torque_Nm < 0.01 * peak)  # released (first-order decay, tau 25 ms)
    assert abs(rig.last["IMU_ACCEL"]["accel_x_mps2"]) < 0.1
    assert rig.last["CAR_STATUS"]["state"] == CarState.FAILSAFE
    assert rig.last["CAR_STATUS"]["fault_brake_cmd_timeout"] == 1


def test_steering_command_goes_through_the_rate_limited_servo():
    car, rig = stepped_car(initial_speed_mps=3.0)
    arm(rig)
    for k in range(200):
        if k % 5 == 0:
            rig.send("DRIVE_CMD", {"steer_cmd_rad": 1.0, "throttle": 0.0})
        rig.tick(brake=0.0, drive=False)
        if k == 49:
            assert car.inputs.steer_rad == pytest.approx(50 * PARAMS.steering.max_rate_radps * car.dt_s, rel=0.05)
    assert car.inputs.steer_rad == pytest.approx(PARAMS.steering.max_road_wheel_rad)
    assert rig.last["STEER_MEAS"]["steer_angle_rad"] == pytest.approx(0.6, abs=1e-4)
    assert rig.last["IMU_GYRO"]["gyro_z_radps"] > 0.5  # turning left


def test_throttle_accelerates():
    car, rig = stepped_car(initial_speed_mps=1.0, drive_max_accel_mps2=3.0)
    arm(rig)
    for k in range(300):
        if k % 5 == 0:
            rig.send("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 1.0})
        rig.tick(brake=0.0, drive=False)
    assert car.outputs.speed_mps == pytest.approx(1.0 + 3.0 * 0.3, rel=0.1)


def test_rate_scale_slows_every_rate_and_stretches_the_watchdog():
    car, rig = stepped_car(rate_scale=0.1)
    assert car.dt_s == pytest.approx(0.01)
    assert car.firmware.brake_timeout_s == pytest.approx(0.2)
    for _ in range(100):  # one second
        car.tick()
    counts = collections.Counter(CODEC.decode(m).name for _ in range(100) for m in car.tick())
    assert counts["IMU_ACCEL"] == 100 and counts["WHEEL_SPEED"] == 20 and counts["CAR_DIAG"] == 1


def test_frame_periods_must_be_whole_ticks():
    with pytest.raises(ConfigError, match="not a whole number of plant ticks"):
        EmulatedCar(PARAMS, EmulatorConfig(plant_rate_hz=300.0))


def test_config_from_toml_with_nested_tables(tmp_path):
    path = tmp_path / "emu.toml"
    path.write_text('initial_speed_mps = 2.0\n[firmware]\nbrake_timeout_s = 0.03\n'
                    '[sensors]\nseed = 7\n[sensors.gyro]\nnoise_std = 0.01\nbias = [0.001]\n')
    config = EmulatorConfig.load(path)
    assert config.initial_speed_mps == 2.0 and config.firmware.brake_timeout_s == 0.03
    assert config.sensors.seed == 7 and config.sensors.gyro.bias == (0.001,)
    path.write_text("[firmware]\nbrake_timeout = 0.03\n")
    with pytest.raises(ConfigError, match=r"emu.toml: unknown key firmware.brake_timeout; expected one of .*brake_timeout_s"):
        EmulatorConfig.load(path)
    with pytest.raises(ConfigError, match="rate_scale"):
        EmulatorConfig(rate_scale=2.0)
    with pytest.raises(ConfigError, match=r"emulator config file .*missing.toml does not exist"):
        EmulatorConfig.load(tmp_path / "missing.toml")


class LiveRig:
    """A scripted rig on a real-time bus: keeps its streams at their DBC rates while it waits."""

    def __init__(self, bus: can.BusABC, rate_scale: float = 1.0):
        self.bus = bus
        self.tx = Transmitter(CODEC)
        self.rx = RxChecker(CODEC, receiver="RIG", rate_scale=rate_scale)
        self.t0 = time.monotonic()
        self.brake = 0.0
        self.send_brake = True
        self.due = {"RIG_HEARTBEAT": 0.0, "DRIVE_CMD": 0.0, "BRAKE_CMD": 0.0}
        self.periods = {n: CODEC.spec(n).period_s / rate_scale for n in self.due}
        self.imu_times = []
        self.frames_heard = 0
        self.status = None
        self.accel = None
        # the car's newest IMU_ACCEL challenge, echoed by every BRAKE_CMD; None until one is heard: the car refuses
        # a BRAKE_CMD echoing no challenge of its own as stale and counts it rejected, so none goes out before
        self.challenge: int | None = None

    def now(self) -> float:
        return time.monotonic() - self.t0

    def pump(self):
        self.drain(0.0)  # first: a BRAKE_CMD echoes the newest challenge (a starved thread's is old)
        t = self.now()
        for name, due in self.due.items():
            if t >= due:
                self.due[name] = max(due + self.periods[name], t)
                if name == "BRAKE_CMD" and (not self.send_brake or self.challenge is None):
                    continue
                values = {"RIG_HEARTBEAT": {"rig_state": 2, "estop": 0},
                          "DRIVE_CMD": {"steer_cmd_rad": 0.0, "throttle": 0.0},
                          "BRAKE_CMD": {**dict.fromkeys(DUTIES, self.brake), "challenge": self.challenge}}[name]
                self.tx.send(self.bus, name, values)
        self.drain(0.0)

    def drain(self, timeout_s: float) -> None:
        """Check every frame waiting (the first wait up to timeout_s); send nothing."""
        msg = self.bus.recv(timeout=timeout_s)
        while msg is not None:
            self.frames_heard += 1
            result = self.rx.check(msg, self.now())
            if result.name == "IMU_ACCEL":
                self.imu_times.append(self.now())
                self.accel = result.decoded.values["accel_x_mps2"] if result.ok else None
                if result.intact is not None:
                    self.challenge = int(result.intact.values["challenge"])
            elif result.name == "CAR_STATUS" and result.ok:
                self.status = result.decoded.values
            msg = self.bus.recv(timeout=0.0)

    def arm_brake_and_lose_brake_commands(self, timeout_s: float, rate_scale: float = 1.0, duty: float = 0.4) -> float:
        """The scripted session: wait for DISARMED, arm, brake, stop braking, see FAILSAFE; returns t_fail - t_stop."""
        slow = 1.0 / rate_scale
        self.wait(lambda: self.status is not None and self.status["state"] == CarState.DISARMED, 2.0 * slow)
        self.wait(lambda: self.now() >= 0.15 * slow, 1.0 * slow)  # let the streams become fresh
        self.command(RigCommand.ARM)
        self.wait(lambda: self.status["state"] == CarState.ARMED, 1.0 * slow)
        self.brake = duty
        self.wait(lambda: self.accel is not None and self.accel < -2.0, 1.0 * slow)
        self.send_brake = False
        t_stop = self.now()
        t_fail = self.wait(lambda: self.status["state"] == CarState.FAILSAFE, 1.0 * slow)
        assert self.status["fault_brake_cmd_timeout"] == 1
        self.wait(lambda: self.accel is not None and abs(self.accel) < 0.2, 1.0 * slow)
        return t_fail - t_stop

    def imu_rate_hz(self) -> float:
        """IMU_ACCEL frames per second seen, after the first 0.1 s."""
        window = [t for t in self.imu_times if t > self.imu_times[0] + 0.1]
        return (len(window) - 1) / (window[-1] - window[0])

    def wait(self, condition, timeout_s):
        end = self.now() + timeout_s
        while self.now() < end:
            self.pump()
            if condition():
                return self.now()
            time.sleep(0.0003)
        raise AssertionError(f"condition not met within {timeout_s} s; status {self.status}")

    def command(self, command):
        token = int(self.status["session_token"]) if self.status is not None else 0
        self.tx.send(self.bus, "RIG_COMMAND", {"command": int(command), "session_token": token})


@pytest.mark.hil
def test_emulated_car_in_real_time_on_a_virtual_bus():
    channel = f"test-emulator-{uuid.uuid4().hex}"
    timeout_s = 0.05  # relaxed for a shared CPU; the 20 ms default is checked tick-exactly above
    config = EmulatorConfig(initial_speed_mps=4.0, sensors=SensorConfig.ideal(),
                            firmware=FirmwareConfig(brake_timeout_s=timeout_s))
    car = EmulatedCar(PARAMS, config, CODEC)
    stop = threading.Event()
    result = {}
    with can.Bus(interface="virtual", channel=channel) as car_bus, \
            can.Bus(interface="virtual", channel=channel) as rig_bus:
        thread = threading.Thread(target=lambda: result.update(stats=run(car_bus, car, stop)), daemon=True)
        thread.start()
        try:
            rig = LiveRig(rig_bus)
            to_failsafe_s = rig.arm_brake_and_lose_brake_commands(timeout_s)
            assert to_failsafe_s < timeout_s + 0.1  # + CAR_STATUS period and scheduling slack
            assert np.all(car.inputs.brake_torque_Nm < 0.05 * PARAMS.brake.torque_max_Nm)
            imu_rate_hz = rig.imu_rate_hz()
            assert rig.rx.totals().rejected == 0
        finally:
            stop.set()
            thread.join(timeout=5.0)
    stats = result["stats"]
    # one IMU frame a plant step: 1 kHz while the car keeps up; a car late on a loaded machine catches up
    # several ticks in one step and sends the frame once, so the rate follows the car's own steps
    assert imu_rate_hz == pytest.approx(1000.0 * stats.plant_steps / stats.ticks, rel=0.15)
    assert stats.frames_rejected == 0 and stats.send_errors == 0
    assert stats.frames_sent > 0 and stats.frames_received > 0
    assert stats.state == CarState.FAILSAFE


def test_cli_emulate_runs_for_a_duration_on_a_virtual_bus(capsys):
    channel = f"test-cli-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as listener:
        code = rig_main(["emulate", "--bus", f"virtual:{channel}", "--car", "scale10", "--duration-s", "0.3"])
        names = collections.Counter()
        while (msg := listener.recv(timeout=0.0)) is not None:
            names[CODEC.decode(msg).name] += 1
    assert code == 0
    ticks, steps, sent = map(int, re.search(r"(\d+) ticks in (\d+) steps, (\d+) frames sent",
                                            capsys.readouterr().out).groups())
    assert ticks == 300 and sum(names.values()) == sent  # 0.3 s of car time; every frame sent was heard
    # one IMU pair a plant step (a car late on a loaded machine catches up several ticks in one step and
    # sends each due frame once); a car that kept up sent every one of them
    assert names["IMU_ACCEL"] == names["IMU_GYRO"] == steps
    assert 1 <= names["CAR_STATUS"] <= 30
    if steps == ticks:
        assert names["CAR_STATUS"] == 30 and names["IMU_ACCEL"] == 300


@pytest.mark.parametrize("argv, message", [
    (["--bus", "nosuchbus:x"], "unknown CAN interface 'nosuchbus'"),
    (["--bus", "virtual"], "--bus: expected INTERFACE:CHANNEL"),
    (["--interface", "virtual"], "--channel"),
    (["--bus", "virtual:x", "--car", "nosuchcar"], "nosuchcar"),
    (["--bus", "virtual:x", "--rate-scale", "3"], "--rate-scale"),
])
def test_cli_emulate_bad_input_is_a_clear_error(argv, message, capsys):
    assert rig_main(["emulate", *argv, "--duration-s", "0.01"]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.socketcan
def test_rig_emulate_process_on_socketcan(vcan_channel):
    """`rig emulate` as its own process on a real SocketCAN interface (runs in the QEMU guest).

    The guest runs on QEMU's TCG, some 40 times slower than the host here, so every rate is scaled
    down (at most to 5 %: 50 Hz ticks, watchdog 0.4 s; lower when the measured guest is slower, see
    tests/guest_speed.py): the contract's rate_scale made for this case. The car starts fast and brakes
    gently so that it is still rolling when the watchdog releases the brakes.
    """
    import guest_speed
    speed = guest_speed.measure(max_scale=0.05)
    rate_scale = speed.rate_scale
    cmd = [sys.executable, "-c", "import sys; from rig.cli import main; sys.exit(main(sys.argv[1:]))", "emulate",
           "--interface", "socketcan", "--channel", vcan_channel, "--car", "scale10", "--speed-kph", "28.8",
           "--rate-scale", str(rate_scale)]
    with can.Bus(interface="socketcan", channel=vcan_channel) as rig_bus:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines = queue.Queue()
        threading.Thread(target=lambda: [lines.put(line) for line in iter(proc.stdout.readline, "")] + [lines.put("")],
                         daemon=True).start()
        failure, rig = None, None
        try:
            seen = []
            while not (seen and seen[-1].startswith("emulating scale10")):
                seen.append(lines.get(timeout=speed.start_timeout_s))  # imports are slow in the guest
                assert seen[-1], f"rig emulate ended before starting: {''.join(seen)}"
            rig = LiveRig(rig_bus, rate_scale=rate_scale)
            timeout_s = FirmwareConfig().brake_timeout_s / rate_scale
            # seen at the next CAR_STATUS (10 ms / rate scale) after the watchdog, plus the guest's lag
            # behind its receive queue (grows as the measured scale shrinks: a slower guest, longer catch-up)
            status_period_s, tcg_lag_s = 0.010 / rate_scale, max(0.5, 0.025 / rate_scale)
            released_after_s = rig.arm_brake_and_lose_brake_commands(timeout_s, rate_scale, duty=0.25)
            assert rig.rx.totals().rejected == 0
        except AssertionError as exc:
            failure = exc
        finally:
            proc.send_signal(signal.SIGINT)
            # keep reading while the car shuts down, so no frame it sent is left to overflow the socket
            deadline = time.monotonic() + 30
            while proc.poll() is None and time.monotonic() < deadline:
                if rig is not None:
                    rig.drain(0.05)
                else:
                    time.sleep(0.05)
            proc.wait(timeout=5)
            if rig is not None:
                rig.drain(0.0)
            out = "".join(iter(lines.get, ""))
    assert failure is None, f"{failure}\nrig emulate said: {out}"
    assert proc.returncode == 0, out
    # a guest starved by a busy host: the car's clock gave up real time at its overruns, which stretches its
    # watchdog in real time by as much (it says how much when it stops)
    allowed_s = timeout_s + status_period_s + tcg_lag_s + guest_speed.given_up_s(out)
    assert released_after_s < allowed_s, f"released {released_after_s:.3f} s after, allowed {allowed_s:.3f} s\n{out}"
    assert "state FAILSAFE" in out and "0 rejected" in out
    # not a wall-clock rate (a busy host slows the guest's car below its scaled 50 Hz: 36.5 Hz seen), but
    # the car's own count: one IMU pair a plant step (a late car catches up several ticks in one step and
    # sends each due frame once), and every one it sent arrived over SocketCAN
    steps, sent, send_errors = map(int, re.search(r"in (\d+) steps, (\d+) frames sent, .* (\d+) send errors",
                                                  out).groups())
    assert send_errors == 0, out
    assert len(rig.imu_times) == steps and rig.frames_heard == sent, (len(rig.imu_times), rig.frames_heard, out)
