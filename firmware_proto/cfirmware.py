"""The C firmware core (firmware_proto/c/car_fw.c) on the host, through ctypes: the same calls as firmware.Firmware.

    fw = CFirmware(FirmwareConfig(), start_s=0.0)   # builds the shared library on first use
    fw.receive(msg, t_s); demand = fw.update(t_s); msg = fw.frame("CAR_STATUS", t_s, sensor_values)

The library is compiled from car.c, car_e2e.c, car_fw.c and the host HAL (c/host/car_hal_host.c) with the
system C compiler ($CC, else cc) into a cache outside the source tree ($XDG_CACHE_HOME or ~/.cache, under
rig-firmware/), named by the SHA-256 of the sources and flags, so an edit rebuilds and a build is reused.
The core counts time in integer HAL units: microseconds by default; `time_unit_s` changes the unit (the
differential test uses 2^-20 s, so that the reference's float seconds are exact). Demands and sensor
readings cross in the DBC's raw units; this module converts at the edge as the Python codec rounds.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import random
import shutil
import subprocess
import tempfile
from collections import deque
from collections.abc import Iterable, Mapping
from pathlib import Path

import can

from firmware_proto.codec import CarState, Codec, Fault, round_half_away
from firmware_proto.firmware import MAP_POINTS, Demand, FirmwareConfig, Transition
from firmware_proto.rx_check import RxCounts
from firmware_proto.e2e import SMState
from rollover.settings import ConfigError, require

log = logging.getLogger(__name__)

# $RIG_FIRMWARE_C_DIR builds a copy of the sources instead (the mutation run, firmware_proto/c/tools/mutate.py)
C_DIR = Path(os.environ.get("RIG_FIRMWARE_C_DIR") or Path(__file__).resolve().parent / "c")
SOURCES = ("car.c", "car_e2e.c", "car_fw.c", "host/car_hal_host.c")
HEADERS = ("car.h", "car_e2e.h", "car_e2e_ids.h", "car_fw.h", "car_hal.h")
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror", "-pedantic")
# $RIG_FIRMWARE_SANITIZE=1: the same library under AddressSanitizer and UndefinedBehaviorSanitizer (any finding
# aborts). Python itself is not instrumented, so the process must start with the ASan runtime first:
#   LD_PRELOAD=$(gcc -print-file-name=libasan.so) ASAN_OPTIONS=detect_leaks=0 RIG_FIRMWARE_SANITIZE=1 pytest ...
# (.ci/run does; the leak check is off because the interpreter's own allocations are never freed).
SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-g")
RX_FRAMES = ("RIG_COMMAND", "BRAKE_CMD", "DRIVE_CMD", "RIG_HEARTBEAT")  # enum car_fw_rx
TX_FRAMES = ("IMU_ACCEL", "IMU_GYRO", "WHEEL_SPEED", "STEER_MEAS", "CAR_STATUS", "CAR_DIAG",
             "FW_IDENT")  # enum car_fw_tx
FAULTS = (None, Fault.UNKNOWN_ID, Fault.WRONG_LENGTH, Fault.BAD_CRC, Fault.OUT_OF_RANGE, Fault.COUNTER_REPEATED,
          Fault.COUNTER_JUMP, Fault.NOT_VALID, Fault.STALE_CHALLENGE)  # enum car_fw_fault
ARM_REFUSED = ("", "repeated RIG_COMMAND", "session token", "state", "heartbeat requests E-stop",
               "no valid command frames", "locked out after a wrong session token",
               "clock did not keep pace with the ticks")  # enum car_fw_arm_refused
CLEAR_REFUSED = ("", "repeated RIG_COMMAND", "locked out after a wrong session token", "session token",
                 "heartbeat requests E-stop", "wheels turning", "brake demanded", "throttle demanded")
CAUSES = ((1, "BRAKE_CMD"), (2, "DRIVE_CMD"), (4, "RIG_HEARTBEAT"), (8, "BRAKE_CMD invalid"),
          (16, "BRAKE_CMD error score"), (32, "clock"))
SENSOR_SIGNALS = {  # car_fw_sensors_t field order
    "IMU_ACCEL": ("accel_x_mps2", "accel_y_mps2", "accel_z_mps2"),
    "IMU_GYRO": ("gyro_x_radps", "gyro_y_radps", "gyro_z_radps"),
    "WHEEL_SPEED": ("wheel_speed_fl_radps", "wheel_speed_fr_radps", "wheel_speed_rl_radps", "wheel_speed_rr_radps"),
    "STEER_MEAS": ("steer_angle_rad",),
}
RANDOM_LOW_WATER = 64  # refill the host HAL's random pool below this many values (a call draws a few)


class CompilerMissing(ConfigError):
    """No C compiler to build the host firmware core."""


class CanFrame(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint32), ("dlc", ctypes.c_uint8), ("flags", ctypes.c_uint8),
                ("data", ctypes.c_uint8 * 8)]


class Config(ctypes.Structure):
    _fields_ = [("brake_timeout", ctypes.c_uint64), ("drive_timeout", ctypes.c_uint64),
                ("heartbeat_timeout", ctypes.c_uint64), ("boot_time", ctypes.c_uint64),
                ("challenge_period", ctypes.c_uint64), ("arm_lockout", ctypes.c_uint64),
                ("tick_period", ctypes.c_uint64),
                ("tx_period", ctypes.c_uint64 * len(TX_FRAMES)), ("low_battery_raw", ctypes.c_uint16),
                ("max_delta_counter", ctypes.c_uint8), ("error_window", ctypes.c_uint8),
                ("error_budget", ctypes.c_uint8), ("error_leak_frames", ctypes.c_uint8),
                ("error_leak_budget", ctypes.c_uint8), ("version", ctypes.c_uint8 * 3),
                ("source_hash", ctypes.c_uint32), ("servo_angle_raw", ctypes.c_int16 * MAP_POINTS),
                ("servo_command", ctypes.c_int16 * MAP_POINTS), ("servo_points", ctypes.c_uint8),
                ("servo_neutral_us", ctypes.c_uint16), ("servo_travel_us", ctypes.c_uint16),
                ("esc_neutral_us", ctypes.c_uint16), ("esc_travel_us", ctypes.c_uint16)]


class Demand_t(ctypes.Structure):
    _fields_ = [("brake_duty", ctypes.c_uint16 * 4), ("steer_raw", ctypes.c_int16), ("throttle_raw", ctypes.c_int16),
                ("servo_pulse_us", ctypes.c_uint16), ("esc_pulse_us", ctypes.c_uint16)]


class Sensors_t(ctypes.Structure):
    _fields_ = [("accel", ctypes.c_int32 * 3), ("gyro", ctypes.c_int32 * 3), ("wheel_speed", ctypes.c_int32 * 4),
                ("steer", ctypes.c_int32), ("battery", ctypes.c_int32)]


class Counts_t(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint32) for name in ("accepted", "bad_crc", "wrong_length", "out_of_range",
                                                     "counter_repeated", "counter_jump", "not_valid",
                                                     "stale_challenge")]


def cache_dir() -> Path:
    """Where built libraries go: $RIG_FIRMWARE_CACHE, else $XDG_CACHE_HOME/rig-firmware, else ~/.cache/."""
    if os.environ.get("RIG_FIRMWARE_CACHE"):
        return Path(os.environ["RIG_FIRMWARE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rig-firmware"


def compiler() -> str:
    """The C compiler's path ($CC, else cc, else gcc); CompilerMissing names what was looked for."""
    wanted = os.environ.get("CC") or "cc"
    found = shutil.which(wanted) or (shutil.which("gcc") if "CC" not in os.environ else None)
    if found is None:
        raise CompilerMissing(f"C firmware: no C compiler {wanted!r} on PATH; expected cc or gcc (Debian: apt-get "
                              f"install gcc), or run the Python reference (--firmware python)")
    return found


_LIBRARIES: dict[tuple[str, ...], ctypes.CDLL] = {}


def build(defines: Iterable[str] = ()) -> Path:
    """Compile the host library (once per source and flag set) and return its path."""
    defines = tuple(sorted(defines))
    cc = compiler()
    flags = list(CFLAGS) + [f"-D{d}" for d in defines]
    if os.environ.get("RIG_FIRMWARE_SANITIZE") == "1":
        flags += SANITIZE_FLAGS
    digest = hashlib.sha256()
    for name in SOURCES + HEADERS:
        digest.update(name.encode() + b"\0" + (C_DIR / name).read_bytes())
    digest.update(" ".join([cc] + flags).encode())
    out_dir = cache_dir()
    lib = out_dir / f"libcarfw-{digest.hexdigest()[:16]}.so"
    if lib.exists():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    cmd = [cc, *flags, f"-I{C_DIR}", *(str(C_DIR / s) for s in SOURCES), "-o", tmp, "-lm"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        os.unlink(tmp)
        raise ConfigError(f"C firmware: {cc} failed (exit {done.returncode}): {done.stderr.strip()[:2000]}")
    os.replace(tmp, lib)
    log.info("built the C firmware core: %s", lib)
    return lib


def library(defines: Iterable[str] = ()) -> ctypes.CDLL:
    """The loaded host library with its function signatures."""
    key = tuple(sorted(defines))
    if key in _LIBRARIES:
        return _LIBRARIES[key]
    lib = ctypes.CDLL(str(build(key)))
    P, U64, INT = ctypes.c_void_p, ctypes.c_uint64, ctypes.c_int
    sig = {
        "car_fw_sizeof": ([], ctypes.c_size_t), "car_host_sizeof": ([], ctypes.c_size_t),
        "car_host_init": ([P], None), "car_host_set_time": ([P, ctypes.c_uint32], None),
        "car_host_push_rx": ([P, ctypes.POINTER(CanFrame)], INT), "car_host_pop_tx": ([P, ctypes.POINTER(CanFrame)], INT),
        "car_host_set_sensors": ([P, ctypes.POINTER(Sensors_t)], None),
        "car_host_outputs": ([P, ctypes.POINTER(ctypes.c_uint16), ctypes.POINTER(ctypes.c_uint16),
                              ctypes.POINTER(ctypes.c_uint16)], None),
        "car_host_random_room": ([P], ctypes.c_uint32), "car_host_push_random": ([P, ctypes.c_uint16], INT),
        "car_host_random_starved": ([P], ctypes.c_uint32),
        "car_fw_config_check": ([ctypes.POINTER(Config)], INT),
        "car_fw_init": ([P, ctypes.POINTER(Config), U64, P], INT),
        "car_fw_receive": ([P, ctypes.POINTER(CanFrame), U64], INT),
        "car_fw_update": ([P, U64, ctypes.POINTER(Demand_t)], None),
        "car_fw_frame": ([P, INT, U64, ctypes.POINTER(Sensors_t), ctypes.POINTER(CanFrame)], None),
        "car_fw_step": ([P], None), "car_fw_state": ([P], INT), "car_fw_token": ([P], ctypes.c_uint16),
        "car_fw_rx_state": ([P, INT], INT), "car_fw_rx_valid": ([P, INT, U64], ctypes.c_bool),
        "car_fw_rx_timed_out": ([P, INT, U64], ctypes.c_bool), "car_fw_rejected": ([P], ctypes.c_uint32),
        "car_fw_counts": ([P, INT, ctypes.POINTER(Counts_t)], None), "car_fw_unknown": ([P], ctypes.c_uint32),
        "car_fw_latched": ([P], INT), "car_fw_arm_refused": ([P], INT), "car_fw_brake_score": ([P], ctypes.c_uint16),
        "car_fw_send_errors": ([P], ctypes.c_uint32),
        "car_fw_challenge": ([P], ctypes.c_uint8), "car_fw_clear_refused": ([P], INT),
        "car_fw_clock_ok": ([P], ctypes.c_bool),
    }
    for name, (args, res) in sig.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res
    _LIBRARIES[key] = lib
    return lib


def c_config(config: FirmwareConfig, codec: Codec, time_unit_s: float = 1e-6, rate_scale: float = 1.0) -> Config:
    """The C settings of a FirmwareConfig: times in HAL units (rounded), stretched by 1 / rate_scale."""
    def units(seconds: float) -> int:
        return int(round(seconds / rate_scale / time_unit_s))

    scale = codec.db.get_message_by_name("CAR_STATUS").get_signal_by_name("battery_V").scale
    # the reference compares the volts it is given with low_battery_V; the car is given raw counts
    low_raw = next(r for r in range(1025) if not r * scale < config.low_battery_V)
    out = Config(brake_timeout=units(config.brake_timeout_s), drive_timeout=units(config.drive_timeout_s),
                 heartbeat_timeout=units(config.heartbeat_timeout_s), boot_time=units(config.boot_time_s),
                 challenge_period=units(config.challenge_period_s), arm_lockout=units(config.arm_lockout_s),
                 tick_period=units(config.tick_s),
                 low_battery_raw=low_raw, max_delta_counter=config.max_delta_counter,
                 error_window=config.error_window, error_budget=config.error_budget,
                 error_leak_frames=config.error_leak_frames, error_leak_budget=config.error_leak_budget,
                 source_hash=config.source_hash)
    for i, name in enumerate(TX_FRAMES):
        out.tx_period[i] = units(codec.spec(name).period_s)
    out.version[:] = list(config.version)
    angles, commands = config.servo_map_raw()
    out.servo_angle_raw[:len(angles)], out.servo_command[:len(commands)] = list(angles), list(commands)
    out.servo_points = len(angles)
    out.servo_neutral_us, out.servo_travel_us = config.servo_neutral_us, config.servo_travel_us
    out.esc_neutral_us, out.esc_travel_us = config.esc_neutral_us, config.esc_travel_us
    return out


def to_c_frame(msg: can.Message) -> CanFrame:
    """A python-can message as the HAL's car_can_frame_t."""
    flags = sum(bit for bit, on in ((1, msg.is_extended_id), (2, msg.is_remote_frame), (4, msg.is_error_frame),
                                    (8, msg.is_fd)) if on)
    frame = CanFrame(id=msg.arbitration_id, dlc=min(msg.dlc, 15), flags=flags)
    data = bytes(msg.data)
    if len(data) != msg.dlc or len(data) > 8:
        frame.dlc = 15  # what the car never accepts: a data length other than the DLC it names
    frame.data[:min(len(data), 8)] = list(data[:8])
    return frame


def from_c_frame(frame: CanFrame) -> can.Message:
    return can.Message(arbitration_id=frame.id, is_extended_id=False, dlc=frame.dlc, data=bytes(frame.data[:frame.dlc]))


class _CRx:
    """The part of rx_check.RxChecker's interface the emulator and tests read, from the C core."""

    def __init__(self, fw: CFirmware):
        self._fw = fw

    def totals(self) -> RxCounts:
        total = RxCounts(unknown_id=self._fw.lib.car_fw_unknown(self._fw.state_buf))
        for i in range(len(RX_FRAMES)):
            total.add(self.counts(RX_FRAMES[i]))
        return total

    def counts(self, name: str) -> RxCounts:
        c = Counts_t()
        self._fw.lib.car_fw_counts(self._fw.state_buf, RX_FRAMES.index(name), ctypes.byref(c))
        return RxCounts(**{f: getattr(c, f) for f, _ in Counts_t._fields_})

    def state(self, name: str) -> SMState:
        return SMState(self._fw.lib.car_fw_rx_state(self._fw.state_buf, RX_FRAMES.index(name)))

    def valid(self, name: str, t_s: float) -> bool:
        return bool(self._fw.lib.car_fw_rx_valid(self._fw.state_buf, RX_FRAMES.index(name), self._fw.units(t_s)))

    def timed_out(self, name: str, t_s: float) -> bool:
        return bool(self._fw.lib.car_fw_rx_timed_out(self._fw.state_buf, RX_FRAMES.index(name), self._fw.units(t_s)))


class CFirmware:
    """The C firmware core with the Python reference's interface (receive, update, state, token, ...)."""

    def __init__(self, config: FirmwareConfig = FirmwareConfig(), codec: Codec | None = None,
                 start_s: float = 0.0, *, rate_scale: float = 1.0, token_seed: int | None = None,
                 time_unit_s: float = 1e-6, defines: Iterable[str] = ()):
        require(0 < rate_scale <= 1, "rate_scale", "0 < rate_scale <= 1", rate_scale)
        self.config = config
        self.codec = codec if codec is not None else Codec()
        self.time_unit_s = time_unit_s
        self.brake_timeout_s = config.brake_timeout_s / rate_scale
        self.drive_timeout_s = config.drive_timeout_s / rate_scale
        self.heartbeat_timeout_s = config.heartbeat_timeout_s / rate_scale
        self.lib = library(defines)
        self.state_buf = ctypes.create_string_buffer(self.lib.car_fw_sizeof())
        self.host = ctypes.create_string_buffer(self.lib.car_host_sizeof())
        self.lib.car_host_init(self.host)
        # a seeded PRNG only in tests; else the OS's source (os.urandom), as the reference
        self._random = random.Random(token_seed) if token_seed is not None else random.SystemRandom()
        self._fill_random()
        self.c_config = c_config(config, self.codec, time_unit_s, rate_scale)
        check = self.lib.car_fw_init(self.state_buf, ctypes.byref(self.c_config), self.units(start_s), self.host)
        if check != 0:
            raise ConfigError(f"C firmware: car_fw_config_check returned {check} for {config}")
        self.transitions: deque[Transition] = deque(maxlen=256)
        self._state = CarState.BOOT
        self.rx = _CRx(self)
        self._scales = {name: [(s.scale, s.offset) for s in self.codec.db.get_message_by_name(name).signals
                               if s.name in signals] for name, signals in SENSOR_SIGNALS.items()}
        self._battery_scale = self.codec.db.get_message_by_name("CAR_STATUS").get_signal_by_name("battery_V").scale

    def units(self, t_s: float) -> int:
        """A time in seconds as HAL units."""
        return int(round(t_s / self.time_unit_s))

    def _fill_random(self) -> None:
        """Keep the host HAL's entropy pool full, with what random.Random.randint(1, 65535) draws (as the reference)."""
        while self.lib.car_host_random_room(self.host) > 0:
            self.lib.car_host_push_random(self.host, self._random.randint(1, 0xFFFF))

    def _after(self, t_s: float) -> None:
        if self.lib.car_host_random_room(self.host) > 256 - RANDOM_LOW_WATER:
            self._fill_random()
        new = CarState(self.lib.car_fw_state(self.state_buf))
        if new != self._state:
            causes = [name for bit, name in CAUSES if self.latched_bits & bit]
            reason = f"timeout or budget of {', '.join(causes)}" if causes else "C core"
            self.transitions.append(Transition(t_s, self._state, new, reason))
            self._state = new

    # ---- the Firmware interface -------------------------------------------------------------------------
    @property
    def state(self) -> CarState:
        return CarState(self.lib.car_fw_state(self.state_buf))

    @property
    def token(self) -> int:
        return int(self.lib.car_fw_token(self.state_buf))

    @property
    def latched_bits(self) -> int:
        return int(self.lib.car_fw_latched(self.state_buf))

    @property
    def latched(self) -> frozenset[str]:
        return frozenset(name for bit, name in CAUSES if self.latched_bits & bit)

    @property
    def brake_score(self) -> int:
        """BRAKE_CMD's long-horizon error score (Firmware.brake_score)."""
        return int(self.lib.car_fw_brake_score(self.state_buf))

    @property
    def challenge(self) -> int:
        """The current freshness challenge (IMU_ACCEL.challenge; Firmware.challenge.current)."""
        return int(self.lib.car_fw_challenge(self.state_buf))

    @property
    def clock_ok(self) -> bool:
        return bool(self.lib.car_fw_clock_ok(self.state_buf))

    @property
    def clear_refused_code(self) -> int:
        return int(self.lib.car_fw_clear_refused(self.state_buf))

    @property
    def clear_refused(self) -> str:
        return CLEAR_REFUSED[self.clear_refused_code]

    def step(self, t_s: float) -> None:
        """One board tick (car_fw_step) with the host HAL clock at t_s (32-bit HAL units, wrapping): queued
        frames received, update, the outputs and due frames into the host HAL (Firmware.step's clock check)."""
        self.lib.car_host_set_time(self.host, self.units(t_s) & 0xFFFFFFFF)
        self.lib.car_fw_step(self.state_buf)
        self._after(t_s)

    @property
    def arm_refused_code(self) -> int:
        return int(self.lib.car_fw_arm_refused(self.state_buf))

    @property
    def arm_refused(self) -> str:
        return ARM_REFUSED[self.arm_refused_code]

    def receive_frame(self, frame: CanFrame, t: int) -> Fault | None:
        """Check and act on one HAL frame at HAL time t; returns its fault (None: new valid data)."""
        fault = FAULTS[self.lib.car_fw_receive(self.state_buf, ctypes.byref(frame), t)]
        self._after(t * self.time_unit_s)
        return fault

    def receive(self, msg: can.Message, t_s: float) -> Fault | None:
        return self.receive_frame(to_c_frame(msg), self.units(t_s))

    def update_raw(self, t: int) -> Demand_t:
        demand = Demand_t()
        self.lib.car_fw_update(self.state_buf, t, ctypes.byref(demand))
        self._after(t * self.time_unit_s)
        return demand

    def update(self, t_s: float) -> Demand:
        d = self.update_raw(self.units(t_s))
        return Demand(tuple(v * 0.001 for v in d.brake_duty), d.steer_raw * 0.0001, d.throttle_raw * 0.001,
                      d.servo_pulse_us, d.esc_pulse_us)

    def frame_raw(self, name: str, t: int, sensors: Sensors_t | None = None) -> can.Message:
        """The next frame `name` at HAL time t, from raw sensor readings."""
        out = CanFrame()
        self.lib.car_fw_frame(self.state_buf, TX_FRAMES.index(name), t,
                              ctypes.byref(sensors) if sensors is not None else None, ctypes.byref(out))
        return from_c_frame(out)

    def frame(self, name: str, t_s: float, values: Mapping[str, float] | None = None,
              battery_V: float = 0.0) -> can.Message:
        """The next frame `name` at t_s from physical sensor values (rounded to raw as the codec rounds)."""
        s = Sensors_t(battery=int(round_half_away(battery_V / self._battery_scale)))
        if name in SENSOR_SIGNALS:
            raw = [int(round_half_away((min(max(values[sig], -1e9), 1e9) - off) / scale))
                   for sig, (scale, off) in zip(SENSOR_SIGNALS[name], self._scales[name])]
            target = {"IMU_ACCEL": s.accel, "IMU_GYRO": s.gyro, "WHEEL_SPEED": s.wheel_speed}.get(name)
            if target is None:
                s.steer = raw[0]
            else:
                target[:] = raw
        return self.frame_raw(name, self.units(t_s), s)
