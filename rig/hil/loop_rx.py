"""The loop's receive side: every frame stamped with the monotonic clock as it arrives, logged, checked
(firmware_proto.rx_check: ID, length, CRC, range, counter, age) and, if accepted, kept as the newest
value of its frame; CAR_STATUS becomes the car's state. A complete IMU sample (a new IMU_GYRO and a new
IMU_ACCEL) calls `on_sample`, so the controller steps while the loop still waits for its deadline.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping

import can
import numpy as np

import sim
from firmware_proto.busio import Receiver
from firmware_proto.codec import CarState, Codec, Fault
from firmware_proto.e2e import CHALLENGE_NONE, CHALLENGE_SIGNAL
from firmware_proto.rx_check import RxChecker, RxCounts
from rig.control.estimation import SensorFrame

IMU_FRAMES = ("IMU_ACCEL", "IMU_GYRO")
SENSOR_FRAMES = ("IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED")
_WHEEL_SIGNALS = tuple(f"wheel_speed_{w}_radps" for w in sim.WHEELS)


class ReceiveSide:
    """Frames in (see the module docstring)."""

    def __init__(self, bus: can.BusABC, codec: Codec, rate_scale: float, clock0_ns: int, recorder=None,
                 on_sample: Callable[[int], None] | None = None):
        self.receiver = Receiver(bus)
        self.rx = RxChecker(codec, receiver="RIG", rate_scale=rate_scale)
        self.clock0_ns = clock0_ns
        self._log = recorder.log_frame if recorder is not None else None
        self.on_sample = on_sample
        self.body_from_sensor: np.ndarray | None = None  # the IMU's mounting rotation, None: aligned with the body
        self.values: dict[str, Mapping[str, float]] = {}  # newest accepted values per frame
        self.counter: dict[str, int] = {}
        self.arrival_ns: dict[str, int] = {}
        self.new_gyro = self.new_accel = False  # an IMU frame since the last controller step
        self.newest_imu_ns = 0
        self.last_car_frame_ns: int | None = None
        self.car_state: CarState | None = None
        self.car_status: Mapping[str, float] | None = None
        self.challenge = CHALLENGE_NONE  # the newest IMU_ACCEL challenge, which every BRAKE_CMD echoes
        self.frames_this_tick = 0
        self.rejected_this_tick = 0
        self.discarded_before_start = 0
        self.fw_ident: Mapping[str, float] | None = None

    def on_frame(self, msg: can.Message, t_ns: int) -> None:
        """Stamp, log and check one received frame; keep it if accepted."""
        if self._log is not None:
            self._log(msg, t_ns, True)
        self.frames_this_tick += 1
        result = self.rx.check(msg, (t_ns - self.clock0_ns) * 1e-9)
        if result.name == "FW_IDENT" and result.intact is not None:
            self.fw_ident = result.intact.values  # identity, not data: any intact one (1 Hz: the first is at 1 s)
        if result.name == "IMU_ACCEL" and result.intact is not None:  # intact is enough: an old one only makes
            self.challenge = int(result.intact.values[CHALLENGE_SIGNAL])  # the car refuse (the safe side)
        if not result.ok:
            self.rejected_this_tick += result.fault is not Fault.NOT_VALID  # intact, supervision not VALID yet
            return
        name, decoded = result.name, result.decoded
        self.values[name] = decoded.values
        self.counter[name] = decoded.counter
        self.arrival_ns[name] = t_ns
        self.last_car_frame_ns = t_ns
        if name == "IMU_GYRO" or name == "IMU_ACCEL":
            if name == "IMU_GYRO":
                self.new_gyro = True
            else:
                self.new_accel = True
            if t_ns > self.newest_imu_ns:
                self.newest_imu_ns = t_ns
            if self.new_gyro and self.new_accel and self.on_sample is not None:
                self.on_sample(t_ns)  # the sample is complete: compute now, while waiting for the deadline
        elif name == "CAR_STATUS":
            self.car_status = decoded.values
            self.car_state = CarState(int(decoded.values["state"]))

    def drain(self, max_frames: int, clock: Callable[[], int]) -> None:
        """Receive whatever is queued (bounded, so a flood cannot stall the loop). A backlog (after a
        stall) is checked frame by frame, but the controller steps once, on its newest sample: stepping on
        each of them cost ~55 us a sample and kept a loop that had fallen behind from catching up."""
        recv = self.receiver.recv
        on_sample, self.on_sample = self.on_sample, None
        try:
            for _ in range(max_frames):
                msg = recv(0.0)
                if msg is None:
                    break
                self.on_frame(msg, clock())
        finally:
            self.on_sample = on_sample
        if on_sample is not None and self.new_gyro and self.new_accel:
            on_sample(self.newest_imu_ns)

    def discard_backlog(self) -> int:
        """Drop frames queued before the run started (they belong to no tick of it); returns how many."""
        n = 0
        while self.receiver.recv(0.0) is not None:
            n += 1
        self.discarded_before_start += n
        return n

    def sensors_valid(self, t_ns: int) -> bool:
        """Every sensor frame fresh, accepted and with a clean recent history."""
        t_s = (t_ns - self.clock0_ns) * 1e-9
        valid = self.rx.valid
        return valid("IMU_ACCEL", t_s) and valid("IMU_GYRO", t_s) and valid("WHEEL_SPEED", t_s)

    def invalid_sensor_frames(self, t_ns: int) -> list[str]:
        t_s = (t_ns - self.clock0_ns) * 1e-9
        return [n for n in SENSOR_FRAMES if not self.rx.valid(n, t_s)]

    def sensor_frame(self) -> SensorFrame | None:
        """The controller's input from the newest accepted IMU and wheel-speed frames."""
        v = self.values
        acc, gyr, whl = v.get("IMU_ACCEL"), v.get("IMU_GYRO"), v.get("WHEEL_SPEED")
        if acc is None or gyr is None or whl is None:
            return None
        gyro = np.array((gyr["gyro_x_radps"], gyr["gyro_y_radps"], gyr["gyro_z_radps"]))
        accel = np.array((acc["accel_x_mps2"], acc["accel_y_mps2"], acc["accel_z_mps2"]))
        if self.body_from_sensor is not None:  # the car file's IMU mounting (sim.ImuParams): sensor -> body axes
            gyro, accel = self.body_from_sensor @ gyro, self.body_from_sensor @ accel
        return SensorFrame(gyro_radps=gyro, accel_mps2=accel, wheel_speed_radps=np.array([whl[s] for s in _WHEEL_SIGNALS]))

    def car_firmware(self) -> str:
        """The car's build identity from its latest FW_IDENT ("0.1.0 src 1a2b3c4d"), for run.json's software."""
        v = self.fw_ident
        if v is None:
            return "no FW_IDENT received"
        return f"{int(v['fw_major'])}.{int(v['fw_minor'])}.{int(v['fw_patch'])} src {int(v['source_hash']):08x}"

    def take_counts(self) -> tuple[int, int]:
        """Frames received and rejected since the last call (one tick's worth)."""
        counts = (self.frames_this_tick, self.rejected_this_tick)
        self.frames_this_tick = self.rejected_this_tick = 0
        return counts

    def summary(self) -> dict:
        """Accepted frames per name, rejections by fault, losses and timeouts (run.json's `frames`)."""
        totals = self.rx.totals()
        return {
            "rx": {n: self.rx.status(n, 0.0).counts.accepted for n in self.rx.frames},
            "rejected": {k: getattr(totals, k) for k in RxCounts.REJECTIONS},
            "not_valid": totals.not_valid, "gaps": totals.gaps,
            "lost": totals.lost, "timeouts": totals.timeouts,
            "discarded_before_start": self.discarded_before_start,
        }
