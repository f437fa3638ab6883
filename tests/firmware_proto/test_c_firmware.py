"""The C firmware core (firmware_proto/c/car_fw.c) against the Python reference, frame by frame and bit for bit.

Seeded op streams and hypothesis-generated ones drive firmware.Firmware and the C core side by side
(tests/firmware_pair.py): states, tokens, arm refusals, latched causes, supervision states, demands and
every sent frame must agree. The streams must cover the fault matrix (asserted), and two deliberately
broken C builds (-D flags that drop one rule each) must be caught.
"""
from __future__ import annotations

import ctypes
import random

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from firmware_proto import cfirmware
from firmware_proto.cfirmware import CFirmware, CompilerMissing
from firmware_proto.codec import CarState, Codec, RigCommand, Transmitter
from firmware_proto.firmware import FirmwareConfig

import firmware_pair as fp

pytestmark = pytest.mark.skipif(cfirmware.shutil.which("cc") is None and cfirmware.shutil.which("gcc") is None,
                                reason="no C compiler")

# The fault matrix: what the streams must have exercised, in both implementations at once.
MATRIX = {"state BOOT", "state DISARMED", "state ARMED", "state FAILSAFE", "state ESTOP", "braking",
          "fault none", "fault bad_crc", "fault wrong_length", "fault out_of_range", "fault counter_repeated",
          "fault counter_jump", "fault unknown_id", "fault not_valid",
          "latched BRAKE_CMD", "latched DRIVE_CMD", "latched RIG_HEARTBEAT", "latched BRAKE_CMD invalid",
          "latched BRAKE_CMD error score", "score above the limit", "replay",
          "arm refused 1", "arm refused 2", "arm refused 3", "arm refused 5", "arm refused 6",
          "fault stale_challenge", "clear refused locked", "clear refused wheels", "clear refused brake",
          "clear refused session", "stopped",
          *(f"sent {name}" for name in fp.TX)}
# arm refused 4 ("heartbeat requests E-stop" while DISARMED) cannot happen in the reference: a new valid
# heartbeat with estop = 1 sends the car to ESTOP, and CLEAR leaves ESTOP only when no heartbeat requests it.
SEEDS = range(12)


def scenario(pair: fp.Pair) -> None:
    """Arm, brake, spend the error budget, clear, E-stop by heartbeat, clear with a stale then the current token."""
    for op in [("cycle", 60, 1049, 7), ("command", 1, "stale", False), ("command", 1, "current", False),
               ("cycle", 250, 1049, 7), ("command", 1, "current", False),
               ("command", 1, "current", True), ("cycle", 5, 1049, 7), ("burst", "crc", 6, 1049),
               ("command", 4, "current", False), ("cycle", 3, 1049, 7), ("command", 1, "current", False),
               ("cycle", 3, 1049, 3), ("wait_to", "RIG_HEARTBEAT", 0), ("wait_to", "RIG_HEARTBEAT", 1),
               ("command", 2, "random", False), ("estop_beat",), ("command", 4, "stale", False),
               ("stopped", 250), ("command", 4, "current", False), ("cycle", 3, 1049, 7), ("stopped", 3),
               ("command", 4, "current", False), ("command", 1, "current", False),
               ("fault", "RIG_COMMAND", "repeat", 0), ("wait", 30000)]:
        pair.apply(op)


def replay_scenario(pair: fp.Pair, k: int = 5) -> None:
    """Arm, replay a k-cycle of recorded BRAKE_CMD until the car fails safe (its echoed challenges retire: the
    window's budget), clear, arm again, then live frames with one lost BRAKE_CMD in 100."""
    for op in [("cycle", 60, 1049, 7), ("command", 1, "current", False), ("replay", k, 400, 1049),
               ("command", 4, "current", False), ("cycle", 20, 1049, 7), ("command", 1, "current", False)]:
        pair.apply(op)
    for _ in range(10):
        pair.apply(("cycle", 99, 1049, 7))
        pair.good("BRAKE_CMD")  # lost: never received


def test_scenario_agrees_and_arms():
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=5)
    scenario(pair)
    assert {"state ARMED", "latched BRAKE_CMD invalid", "state ESTOP", "braking"} <= pair.seen


def lossy_scenario(pair: fp.Pair, every: int = 50) -> None:
    """Arm, then live frames with one BRAKE_CMD in `every` lost for 3 s: 1 in 50 fills the error score (each loss
    costs an error and the next frame's data) to the fail-safe after about 1.5 s."""
    for op in [("cycle", 60, 1049, 7), ("command", 1, "current", False)]:
        pair.apply(op)
    for _ in range(3000 // every):
        pair.apply(("cycle", every - 1, 1049, 7))
        pair.good("BRAKE_CMD")  # lost: never received
    for mask in (5, 3):  # then DRIVE_CMD, then the heartbeat falls silent while armed
        for op in [("command", 4, "current", False), ("cycle", 30, 1049, 7), ("command", 1, "current", False),
                   ("cycle", 120, 1049, mask)]:
            pair.apply(op)


@pytest.mark.parametrize("k", [k if k in (16, 17) else pytest.param(k, marks=pytest.mark.slow)
                               for k in (5, 9, 16, 17, 23, 32)])  # rows 16 and 17 in the fast subset
def test_a_replayed_cycle_agrees_and_fails_safe(k):
    """The reference and the C core agree while a replayed cycle (16 and 32 included: byte for byte a live sender
    but for the challenge) fails safe, and after."""
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=k, rng_seed=k)
    replay_scenario(pair, k)
    assert {"latched BRAKE_CMD invalid", "fault stale_challenge", "state FAILSAFE"} <= pair.seen
    assert pair.py.state == CarState.ARMED and pair.py.brake_score < 64  # re-armed; 1 lost in 100 never trips it


@pytest.mark.slow
def test_a_lossy_link_agrees_and_fills_the_error_score():
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=7, rng_seed=7)
    lossy_scenario(pair)
    assert {"latched BRAKE_CMD error score", "score above the limit"} <= pair.seen


@pytest.mark.slow
def test_seeded_streams_agree_over_the_fault_matrix():
    seen: set[str] = set()
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=5)
    scenario(pair)
    seen |= pair.seen
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=6)
    replay_scenario(pair)
    seen |= pair.seen
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=7)
    lossy_scenario(pair)
    seen |= pair.seen
    for seed in SEEDS:
        seen |= fp.run_stream(seed, 300).seen
    assert MATRIX <= seen, f"not covered: {sorted(MATRIX - seen)}"


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(config_seed=st.integers(0, 2**32 - 1), token_seed=st.integers(0, 2**16),
       ops=st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=60))
def test_generated_streams_agree(config_seed, token_seed, ops):
    pair = fp.Pair(fp.random_config(random.Random(config_seed)), seed=token_seed, rng_seed=config_seed)
    pair.apply(("cycle", 40, 1049, 7))
    pair.apply(("command", 1, "current", False))
    for op_seed in ops:
        pair.apply(fp.random_op(random.Random(op_seed)))


@pytest.mark.parametrize("flag, rule", [("CAR_FW_BROKEN_IGNORE_BUDGET", "the error budget"),
                                        ("CAR_FW_BROKEN_REPEAT_IS_NEW", "a repeated counter is never new data"),
                                        ("CAR_FW_BROKEN_NO_LEAK", "the long-horizon error score"),
                                        ("CAR_FW_BROKEN_NO_FRESHNESS", "a BRAKE_CMD must echo a live challenge"),
                                        ("CAR_FW_BROKEN_NO_LOCKOUT", "a wrong token locks ARM and CLEAR out"),
                                        ("CAR_FW_BROKEN_UNSAFE_CLEAR", "E-stop is cleared only when safe")])
def test_a_broken_build_is_caught(flag, rule):
    """A C build without one rule differs from the reference in the same streams (else the test proves nothing)."""
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=5, defines=(flag,))
    with pytest.raises(fp.Mismatch):
        scenario(pair)
        for seed in SEEDS:
            fp.run_stream(seed, 300, defines=(flag,))


@pytest.mark.slow
def test_the_broken_no_leak_build_is_caught_by_behaviour_alone():
    """Without comparing the score, a lossy link (1 BRAKE_CMD in 50 lost) still tells the broken build apart: the
    reference fails safe (state, latched cause, released demand), the broken C core keeps braking."""
    pair = fp.Pair(fp.exact(FirmwareConfig()), seed=6, defines=("CAR_FW_BROKEN_NO_LEAK",), compare_score=False)
    with pytest.raises(fp.Mismatch, match="state: reference FAILSAFE, C ARMED|latched|demand"):
        lossy_scenario(pair)
    clean = fp.Pair(fp.exact(FirmwareConfig()), seed=6, compare_score=False)
    lossy_scenario(clean)


def test_step_sends_each_frame_at_its_period_through_the_hal():
    """car_fw_step, the board's tick: drains the receive queue, drives the PWMs, sends frames on schedule."""
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=1)
    lib, host = fw.lib, fw.host
    tx = Transmitter(Codec())
    sent = []
    for ms in range(1, 201):
        lib.car_host_set_time(host, ms * 1000)
        for name, values in (("BRAKE_CMD", {"brake_duty_fl": 0.25, "brake_duty_fr": 0.5, "brake_duty_rl": 0.0,
                                            "brake_duty_rr": 1.0, "challenge": fw.challenge}),
                             ("DRIVE_CMD", {"steer_cmd_rad": -0.2, "throttle": 0.3}),
                             ("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0})):
            lib.car_host_push_rx(host, ctypes.byref(cfirmware.to_c_frame(tx.message(name, values))))
        if ms == 50:
            cmd = tx.message("RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": fw.token})
            lib.car_host_push_rx(host, ctypes.byref(cfirmware.to_c_frame(cmd)))
        lib.car_fw_step(fw.state_buf)
        frame = cfirmware.CanFrame()
        while lib.car_host_pop_tx(host, ctypes.byref(frame)):
            sent.append((ms, frame.id, cfirmware.from_c_frame(frame)))
    assert fw.state == CarState.ARMED
    brake = (ctypes.c_uint16 * 4)()
    servo_us, esc_us = ctypes.c_uint16(), ctypes.c_uint16()
    lib.car_host_outputs(host, brake, ctypes.byref(servo_us), ctypes.byref(esc_us))
    # -0.2 rad through the default servo map (linear to the 0.6 rad lock): command -0.333, 1500 - 167 us; throttle
    # 0.3: 1500 + 150 us
    assert list(brake) == [250, 500, 0, 1000] and (servo_us.value, esc_us.value) == (1333, 1650)
    codec = Codec()
    for spec in codec.sent_by("CAR"):
        times = [ms for ms, fid, _ in sent if fid == spec.frame_id]
        period_ms = round(spec.period_s * 1000)
        assert times == list(range(period_ms, 201, period_ms)), spec.name
    decoded = [codec.decode(msg) for _, _, msg in sent]  # CRC, length and ranges as the rig checks them
    status = [d for d in decoded if d.name == "CAR_STATUS"]
    assert [d.counter for d in status] == [k % 16 for k in range(len(status))]
    assert status[-1].values["state"] == int(CarState.ARMED) and status[-1].values["session_token"] == fw.token
    assert lib.car_host_random_starved(host) == 0


def test_sent_frames_decode_and_clamp():
    fw = CFirmware(token_seed=2)
    codec = Codec()
    big = {"accel_x_mps2": 100.0, "accel_y_mps2": -100.0, "accel_z_mps2": 9.81}
    msg = fw.frame("IMU_ACCEL", 0.001, big)
    values = codec.decode(msg).values
    assert values["accel_x_mps2"] == pytest.approx(40.955) and values["accel_y_mps2"] == pytest.approx(-40.96)
    assert values["accel_z_mps2"] == pytest.approx(9.81)
    status = codec.decode(fw.frame("CAR_STATUS", 0.001, battery_V=6.5)).values
    assert status["fault_low_battery"] == 1 and status["session_token"] == fw.token


@pytest.mark.parametrize("field, value", [("error_window", 3), ("error_window", 101), ("max_delta_counter", 0),
                                          ("max_delta_counter", 4), ("brake_timeout", 0), ("error_leak_frames", 16),
                                          ("error_leak_frames", 97), ("error_leak_budget", 1),
                                          ("error_leak_budget", 17)])
def test_c_config_check_rejects_out_of_bounds(field, value):
    config = cfirmware.c_config(FirmwareConfig(), Codec())
    setattr(config, field, value)
    assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) < 0


def test_error_budget_bound_in_c():
    config = cfirmware.c_config(FirmwareConfig(error_window=20, error_budget=9), Codec())
    assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) == 0
    config.error_budget = 10
    assert cfirmware.library().car_fw_config_check(ctypes.byref(config)) == -4


def test_no_compiler_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", "no-such-cc")
    monkeypatch.setenv("RIG_FIRMWARE_CACHE", str(tmp_path))
    with pytest.raises(CompilerMissing, match=r"no C compiler 'no-such-cc' on PATH; expected cc or gcc") as info:
        cfirmware.build(("A_FRESH_BUILD",))
    assert "\n" not in str(info.value)


def _script_run(core: str, ticks: int = 400):
    """The emulated car (ideal sensors) with the given firmware core, under a scripted rig: frames per tick."""
    from firmware_proto.emulator import EmulatedCar, EmulatorConfig
    from firmware_proto.rx_check import RxChecker
    from firmware_proto.sensors import SensorConfig
    import sim

    codec = Codec()
    # a watchdog of 20.5 ms, not a whole number of 1 ms ticks: at an exact multiple the reference's float seconds
    # (ticks * dt_s) decide "> timeout" by rounding noise (0.319 - 0.299 > 0.020 in binary), the C core's integers
    # do not; the differential test (exact time units) compares the boundary itself
    config = EmulatorConfig(sensors=SensorConfig.ideal(), initial_speed_mps=4.0, firmware_core=core,
                            firmware=FirmwareConfig(brake_timeout_s=0.0205))
    car = EmulatedCar(sim.load_preset("scale10"), config, codec)
    tx, rx = Transmitter(codec), RxChecker(codec, receiver="RIG")
    token, out = 0, []
    for k in range(ticks):
        if k % 10 == 0:
            car.receive(tx.message("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0}), car.t_s)
        if k % 5 == 0:
            car.receive(tx.message("DRIVE_CMD", {"steer_cmd_rad": 0.05, "throttle": 0.0}), car.t_s)
        if k < 300:
            car.receive(tx.message("BRAKE_CMD", dict.fromkeys(("brake_duty_fl", "brake_duty_fr", "brake_duty_rl",
                                                                "brake_duty_rr"), 0.4) | {"challenge": car.firmware.challenge}),
                                   car.t_s)
        if k == 100:
            car.receive(tx.message("RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": token}), car.t_s)
        frames = car.tick()
        for msg in frames:
            result = rx.check(msg, car.t_s)
            if result.ok and result.name == "CAR_STATUS":
                token = int(result.decoded.values["session_token"])
        out.append(frames)
    return car, out


def test_the_emulated_car_runs_the_c_core_like_the_reference():
    """Same script, both cores: the same states, brake torques and frames (CAR_STATUS and IMU_ACCEL up to their
    random token and challenge)."""
    py_car, py_frames = _script_run("python")
    c_car, c_frames = _script_run("c")
    assert isinstance(c_car.firmware, CFirmware)
    assert [t.new for t in c_car.firmware.transitions] == [t.new for t in py_car.firmware.transitions] == \
        [CarState.DISARMED, CarState.ARMED, CarState.FAILSAFE]
    assert c_car.brakes.torque_Nm.max() < 0.01 and c_car.outputs.speed_mps < 3.9
    codec = Codec()
    for a_tick, b_tick in zip(py_frames, c_frames):
        assert [m.arbitration_id for m in a_tick] == [m.arbitration_id for m in b_tick]
        for a, b in zip(a_tick, b_tick):
            random_signal = {codec.spec("CAR_STATUS").frame_id: "session_token",
                             codec.spec("IMU_ACCEL").frame_id: "challenge"}.get(a.arbitration_id)
            if random_signal is not None:
                va, vb = dict(codec.decode(a).values), dict(codec.decode(b).values)
                va.pop(random_signal), vb.pop(random_signal)
                assert va == vb
            else:
                assert bytes(a.data) == bytes(b.data)


@pytest.mark.parametrize("silence_from_ms", [60, 95, 150])
def test_the_brake_watchdog_holds_across_the_hal_clock_wrap(silence_from_ms):
    """car_hal_time_us is a 32-bit counter that wraps every 71.6 min; the core extends it to 64 bits. Booted
    100 ms before the wrap, armed and braking: the car stays ARMED across the wrap while BRAKE_CMD is live,
    and fails safe watchdog + one tick after the last one, whether the silence starts before the wrap,
    straddles it or follows it (a core comparing raw 32-bit times would trip at the wrap or never)."""
    start_us = 2**32 - 100_000
    fw = CFirmware(FirmwareConfig(boot_time_s=0.0), token_seed=3, start_s=start_us * 1e-6)
    lib, host = fw.lib, fw.host
    tx = Transmitter(Codec())
    full = dict.fromkeys(("brake_duty_fl", "brake_duty_fr", "brake_duty_rl", "brake_duty_rr"), 1.0)
    states = {}
    for ms in range(1, silence_from_ms + 40):
        lib.car_host_set_time(host, (start_us + ms * 1000) & 0xFFFFFFFF)
        frames = [("DRIVE_CMD", {"steer_cmd_rad": 0.0, "throttle": 0.0}), ("RIG_HEARTBEAT", {"rig_state": 2, "estop": 0})]
        if ms < silence_from_ms:
            frames.append(("BRAKE_CMD", {**full, "challenge": fw.challenge}))
        if ms == 20:
            frames.append(("RIG_COMMAND", {"command": int(RigCommand.ARM), "session_token": fw.token}))
        for name, values in frames:
            lib.car_host_push_rx(host, ctypes.byref(cfirmware.to_c_frame(tx.message(name, values))))
        lib.car_fw_step(fw.state_buf)
        frame = cfirmware.CanFrame()
        while lib.car_host_pop_tx(host, ctypes.byref(frame)):
            pass
        brake = (ctypes.c_uint16 * 4)()
        servo_us, esc_us = ctypes.c_uint16(), ctypes.c_uint16()
        lib.car_host_outputs(host, brake, ctypes.byref(servo_us), ctypes.byref(esc_us))
        states[ms] = (fw.state, list(brake))
    last_brake_ms = silence_from_ms - 1
    assert all(states[ms] == (CarState.ARMED, [1000] * 4) for ms in range(21, last_brake_ms + 21)), states
    assert states[last_brake_ms + 21] == (CarState.FAILSAFE, [0] * 4)  # age 21 ms > the 20 ms watchdog
