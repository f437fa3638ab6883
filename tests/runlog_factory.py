"""Test data: run directories (per the rig-run/1 contract) of an emulated car with known parameters.

    run_dir = make_run(tmp_path / "run1", true_params=perturbed(car, roll_stiffness=1.2), seed=1)

The car is the 8-DOF model (sim.simulate) driven by a maneuver and a brake-duty schedule; its
sensors are firmware_proto.sensors' model applied to the whole series at once (IMU at the sprung CG
rolling with the body, latency, bias, white noise; SENSORS by default), and every frame goes on
the log encoded by firmware_proto's codec (counter and CRC) at its DBC rate, with a little
timestamp jitter. The rig's own frames (BRAKE_CMD, DRIVE_CMD, RIG_HEARTBEAT) are logged with
is_rx=False. run.json (written by runformat, the rig's own writer) names the nominal car as the
model and the true car as the emulated car that was driven, so a validation compares the nominal
model with what the perturbed car did. Faults can be injected (bad CRCs, repeated counters, a cut last line).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np

import firmware_proto
import sim
from firmware_proto.codec import Codec, Transmitter
from firmware_proto.sensors import FRAME_SIGNALS, ChannelModel, SensorConfig, delayed, imu_truth, measure_series
from runformat import CarRecord, FilesRecord, ManeuverRecord, RunRecord, write_dbc, write_run

T0_EPOCH_S = 1_700_000_000.0
HANDWHEEL_03G_RAD = 0.29  # NHTSA delta_0.3g of scale10 (sim.delta_03g gives 0.289), fixed to keep tests fast


# The factory car's sensors: an uncalibrated gyro offset, no quantisation of their own (the DBC quantises).
SENSORS = SensorConfig(
    accel=ChannelModel(noise_std=0.02, latency_s=0.001),
    gyro=ChannelModel(noise_std=0.0015, bias=(0.004, -0.002, 0.003), latency_s=0.001),
    wheel_speed=ChannelModel(noise_std=0.2, latency_s=0.0025),
    steer=ChannelModel(noise_std=0.001),
)
IMU_TRUTH = ("roll_rad", "roll_rate_radps", "yaw_rate_radps", "ax_mps2", "ay_mps2")


def perturbed(params: sim.VehicleParams, *, roll_stiffness: float = 1.0, roll_damping: float = 1.0,
              c_alpha_front: float = 1.0, c_alpha_rear: float = 1.0, cg_height: float = 1.0,
              name: str | None = None) -> sim.VehicleParams:
    """The car with parameters multiplied by the given factors (the 'true' car of a test).

    Roll stiffness and damping scale front and rear alike; a CG height change moves the sprung
    mass by the change times m / m_s (the sprung mass carries it).
    """
    s, t, g = params.suspension, params.tire, params.geometry
    sus = replace(s, roll_stiffness_front_Nm_per_rad=s.roll_stiffness_front_Nm_per_rad * roll_stiffness,
                  roll_stiffness_rear_Nm_per_rad=s.roll_stiffness_rear_Nm_per_rad * roll_stiffness,
                  roll_damping_front_Nms_per_rad=s.roll_damping_front_Nms_per_rad * roll_damping,
                  roll_damping_rear_Nms_per_rad=s.roll_damping_rear_Nms_per_rad * roll_damping)
    tire = replace(t, cornering_stiffness_front_N_per_rad=t.cornering_stiffness_front_N_per_rad * c_alpha_front,
                   cornering_stiffness_rear_N_per_rad=t.cornering_stiffness_rear_N_per_rad * c_alpha_rear)
    dh = g.cg_height_m * (cg_height - 1.0)
    geo = replace(g, cg_height_m=g.cg_height_m + dh,
                  sprung_cg_height_m=g.sprung_cg_height_m + dh * params.mass.total_kg / params.mass.sprung_kg)
    return replace(params, name=name or params.name, suspension=sus, tire=tire, geometry=geo)


def default_maneuver(params: sim.VehicleParams, speed_mps: float = 4.39) -> sim.Maneuver:
    """A left fishhook at the given entry speed (about 50 km/h full-scale on scale10)."""
    return sim.fishhook(params, speed_mps, handwheel_03g_rad=HANDWHEEL_03G_RAD)


def default_brake(t_s: np.ndarray) -> np.ndarray:
    """A brake-duty schedule (n, 4): outside-front pulses like an active-braking controller's."""
    duty = np.zeros((t_s.size, 4))
    duty[(t_s > 0.35) & (t_s < 0.6), 1] = 0.45  # fr during the first turn (left)
    duty[(t_s > 0.85) & (t_s < 1.25), 0] = 0.6  # fl after the countersteer
    duty[(t_s > 0.9) & (t_s < 1.1), 2] = 0.3
    return duty


def make_run(run_dir: str | Path, *, true_params: sim.VehicleParams | None = None,
             nominal_params: sim.VehicleParams | None = None, maneuver: sim.Maneuver | None = None,
             brake_schedule=default_brake, sensors: SensorConfig = SENSORS, jitter_s: float = 50e-6, seed: int = 0,
             dt_s: float = 0.00025, t0_epoch_s: float = T0_EPOCH_S, bad_crc_frames: int = 0, repeated_frames: int = 0,
             cut_last_line: bool = False, blf: bool = False, write_run_json: bool = True) -> Path:
    """Write run_dir/frames.log (and .blf) and run.json for one emulated run; returns run_dir.

    One RNG seeded by `seed` draws the sensor noise, the timestamp jitter and the faults (sensors.seed is unused).
    """
    nominal = nominal_params or sim.load_preset("scale10")
    true = true_params or nominal
    man = maneuver or default_maneuver(nominal)
    rng = np.random.default_rng(seed)
    codec = Codec()
    period = {s.name: s.period_s for s in codec.specs}

    n_steps = int(round(man.duration_s / dt_s)) + 1
    t_grid = np.arange(n_steps) * dt_s
    brake_period = period["BRAKE_CMD"]
    t_brake = np.arange(0.0, man.duration_s + 1e-12, brake_period)
    duty = np.round(np.clip(brake_schedule(t_brake), 0, 1) / 0.001) * 0.001  # the DBC's resolution
    step_duty = duty[np.clip(np.floor(t_grid / brake_period + 1e-9).astype(int), 0, t_brake.size - 1)]
    res = sim.simulate(true, man, dt_s=dt_s, stop_at_two_wheel_lift=False,
                       brake_command_Nm=true.brake.duty_to_torque_Nm(step_duty))
    t_grid = res.t_s

    accel, gyro = imu_truth(SimpleNamespace(**{k: res[k] for k in IMU_TRUTH}))
    steer = res["steer_rad"]
    truth = {"accel": accel, "gyro": gyro, "wheel_speed": res.wheel("wheel_speed_{w}_radps"), "steer": steer[:, None]}

    events: list[tuple[float, str, dict, bool]] = []

    def cyclic(name: str, values_at, is_rx: bool, jitter: bool = True):
        t_frames = np.arange(0.0, t_grid[-1] + 1e-12, period[name])
        rows = values_at(t_frames)
        jit = rng.uniform(0, jitter_s, t_frames.size) if jitter and jitter_s else 0.0
        for _t, ts, row in zip(t_frames, t_frames + jit, rows):
            events.append((float(ts), name, row, is_rx))

    def sensed(frame: str):
        channel, signals = FRAME_SIGNALS[frame]

        def values_at(t_f):
            rows = measure_series(getattr(sensors, channel), t_grid, truth[channel], t_f, rng)
            return [dict(zip(signals, row)) for row in rows]
        return values_at

    def brk(t_f):
        d = duty[np.clip(np.round(t_f / brake_period).astype(int), 0, t_brake.size - 1)]
        return [{f"brake_duty_{k}": v for k, v in zip(sim.WHEELS, row)} for row in d]

    def drv(t_f):
        return [{"steer_cmd_rad": v, "throttle": 0.0} for v in delayed(t_grid, steer, t_f, 0.0)]

    for frame in FRAME_SIGNALS:
        cyclic(frame, sensed(frame), True)
    cyclic("CAR_STATUS", lambda t_f: [{"state": 2, "battery_V": 7.4, "session_token": 1, **{f: 0 for f in (
        "fault_brake_cmd_timeout", "fault_drive_cmd_timeout", "fault_rig_heartbeat_timeout", "fault_frame_rejected",
        "fault_low_battery", "fault_estop_requested", "fault_arm_refused", "fault_brake_cmd_invalid",
        "fault_clear_refused", "fault_clock")}}
        for _ in t_f], True)
    cyclic("BRAKE_CMD", brk, False, jitter=False)
    cyclic("DRIVE_CMD", drv, False, jitter=False)
    cyclic("RIG_HEARTBEAT", lambda t_f: [{"rig_state": 2, "estop": 0} for _ in t_f], False, jitter=False)
    events.sort(key=lambda e: e[0])

    tx = {True: Transmitter(codec), False: Transmitter(codec)}
    messages = []
    challenge = 0  # the car's challenge (a new one every 4 ms in IMU_ACCEL), echoed by every BRAKE_CMD after it
    for ts, name, values, is_rx in events:
        if name == "IMU_ACCEL":
            challenge = 1 + (int(ts / 0.004) * 37) % 255
            values = {**values, "challenge": challenge}
        elif name == "BRAKE_CMD":
            values = {**values, "challenge": challenge}
        msg = tx[is_rx].message(name, values)
        msg.timestamp = t0_epoch_s + ts
        msg.is_rx = is_rx
        msg.channel = "vcan0"
        messages.append(msg)
    messages = _inject_faults(messages, rng, bad_crc_frames, repeated_frames)

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    log_path = run_dir / "frames.log"
    with can.CanutilsLogWriter(str(log_path), channel="vcan0") as writer:
        for msg in messages:
            writer.on_message_received(msg)
    if cut_last_line:
        text = log_path.read_text()
        log_path.write_text(text[: len(text) - 12])  # a crash in the middle of writing the last frame
    if blf:
        with can.BLFWriter(str(run_dir / "frames.blf")) as writer:
            for msg in messages:
                writer.on_message_received(msg)
    if write_run_json:
        _write_run_json(run_dir, nominal, man, t0_epoch_s, blf, true)
    return run_dir


def _inject_faults(messages: list[can.Message], rng, bad_crc: int, repeated: int) -> list[can.Message]:
    """Corrupt the payload of `bad_crc` IMU_GYRO frames and duplicate `repeated` of them (same counter)."""
    gyro_idx = [i for i, m in enumerate(messages) if m.arbitration_id == 0x101]
    picks = rng.choice(gyro_idx[10:-10], size=bad_crc + repeated, replace=False)
    for i in picks[:bad_crc]:
        data = bytearray(messages[i].data)
        data[3] ^= 0x10
        messages[i].data = data
    out = list(messages)
    for i in sorted(picks[bad_crc:], reverse=True):
        dup = can.Message(timestamp=messages[i].timestamp + 1e-5, arbitration_id=messages[i].arbitration_id,
                          is_extended_id=False, dlc=messages[i].dlc, data=bytes(messages[i].data), is_rx=True,
                          channel="vcan0")
        out.insert(i + 1, dup)
    return out


def _write_run_json(run_dir: Path, nominal: sim.VehicleParams, man: sim.Maneuver, t0_epoch_s: float, blf: bool,
                    true: sim.VehicleParams) -> None:
    """run.json through runformat, as the rig writes it: the nominal car as the model, the true car as the
    emulated car that was driven, the DBC copied into the run directory."""
    record = RunRecord(
        status="complete", car=CarRecord.of(sim.params_to_dict(nominal), nominal.name),
        dbc=write_dbc(run_dir, firmware_proto.dbc_text()),
        driven_car=CarRecord.of(sim.params_to_dict(true), "runlog_factory true_params"), emulated=True,
        maneuver=ManeuverRecord.of(man), controller="scripted-brake", speed_note=f"{man.speed_mps * 3.6:.2f} km/h",
        started_utc="2023-11-14T22:13:20Z", ended_utc="2023-11-14T22:13:24Z", t0_epoch_s=t0_epoch_s,
        files=FilesRecord(frames_log="frames.log", frames_blf="frames.blf" if blf else None, trace=None,
                          trace_format=None),
        settings={"bus": {"interface": "virtual", "channel": "vcan0", "bitrate": 1_000_000}, "rate_hz": 1000},
        software={"rig": "test-factory"}, results={"timing": {}, "safety": [], "frames": {}})
    write_run(run_dir, record)
