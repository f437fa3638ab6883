"""Whether a CAN interface can carry the car's contract at its rate: frames per second, the UART of an slcan
adapter, and the CPU python-can spends per received frame.

    cap = assess(BusConfig.parse("slcan:/dev/ttyUSB0@115200"))
    cap.ok                 # False
    cap.message            # "slcan at 115200 baud carries 22 % of the car's frames ..."

The car sends 2,511 frames/s at rate scale 1 (IMU_ACCEL and IMU_GYRO 1 kHz each, WHEEL_SPEED and STEER_MEAS
200 Hz, CAR_STATUS 100 Hz, CAR_DIAG 10 Hz, FW_IDENT 1 Hz) and the rig 1,300 (BRAKE_CMD 1 kHz, DRIVE_CMD 200 Hz,
RIG_HEARTBEAT 100 Hz, plus RIG_COMMAND events). slcan is ASCII over a serial line: a standard frame of n
data bytes is `t` + 3 ID digits + 1 DLC digit + 2n data digits + CR = 2n + 6 characters of 10 bits (8N1), so
the car's frames need 51,442 characters/s where a 115,200-baud UART moves 11,520 (22 %), and the rig's
commands need 26,200 the other way (44 %). On top, python-can's slcan parses each received frame in Python:
197 us of CPU a frame here, 7.2 times python-can `serial`'s 28 us over the same pty in the same run
(bench/bench_slcan.py, python-can 4.6.1, load 12 on 2 cores), so 0.48 s of CPU per second of the car's
frames, most of a 1 kHz loop's budget; the slcan writer on the other end delivered only 20 % of the frames
in that run. An USB-CDC slcan adapter (a ttyACM) ignores the baud rate but not
the CPU cost. A gs_usb / candleLight adapter on SocketCAN moves the frames in the kernel (about 20 us per
frame through python-can's socketcan): it keeps the rate.
"""
from __future__ import annotations

from dataclasses import dataclass

from firmware_proto.codec import Codec
from rig.hil.busconfig import BusConfig

SLCAN_DEFAULT_BAUD = 115_200  # python-can's slcan `ttyBaudrate` default
SLCAN_RX_CPU_S = 190e-6  # python-can's slcan: CPU per received frame, 190-200 us (bench/bench_slcan.py)
UART_BITS_PER_CHAR = 10  # 8N1
MAX_CPU_FRACTION = 0.25  # of one core for receiving alone: the rest of a 1 kHz tick needs the other 75 %
RECOMMENDATION = "use a gs_usb/candleLight adapter on SocketCAN (--bus socketcan:can0)"


def slcan_chars(length: int) -> int:
    """ASCII characters of one standard slcan frame with `length` data bytes (`tIIILDD..\\r`)."""
    return 1 + 3 + 1 + 2 * length + 1


@dataclass(frozen=True)
class Load:
    """What one direction of the contract asks of the bus each second."""

    frames_per_s: float
    slcan_chars_per_s: float


def load(sender: str, rate_scale: float = 1.0, codec: Codec | None = None) -> Load:
    """The cyclic frames `sender` (CAR or RIG) puts on the bus per second, at the rate scale."""
    codec = codec or Codec()
    frames = chars = 0.0
    for spec in codec.sent_by(sender):
        if spec.period_s:
            rate = rate_scale / spec.period_s
            frames += rate
            chars += rate * slcan_chars(spec.length)
    return Load(frames, chars)


@dataclass(frozen=True)
class Capacity:
    """Whether the bus keeps the contract's rate, and the one-line reason when it does not."""

    interface: str
    car_frames_per_s: float
    uart_fraction_rx: float | None  # of the car's frames the UART can carry (slcan on a UART), else None
    uart_fraction_tx: float | None
    cpu_fraction: float | None  # of one core python-can spends receiving the car's frames, where known
    message: str

    @property
    def ok(self) -> bool:
        return not self.message


def assess(bus: BusConfig, rate_scale: float = 1.0, codec: Codec | None = None) -> Capacity:
    """Can `bus` carry the contract at `rate_scale`? (Only slcan is known not to: other interfaces pass.)"""
    car, rig = load("CAR", rate_scale, codec), load("RIG", rate_scale, codec)
    if bus.interface != "slcan":
        return Capacity(bus.interface, car.frames_per_s, None, None, None, "")
    _, sep, baud_text = bus.channel.partition("@")
    baud = int(baud_text) if sep and baud_text.isdigit() else SLCAN_DEFAULT_BAUD
    chars_per_s = baud / UART_BITS_PER_CHAR
    rx, tx = chars_per_s / car.slcan_chars_per_s, chars_per_s / rig.slcan_chars_per_s
    cpu = car.frames_per_s * SLCAN_RX_CPU_S
    problems = []
    if rx < 1.0 or tx < 1.0:
        problems.append(f"a {baud}-baud UART carries {min(rx, 1.0):.0%} of the car's {car.frames_per_s:,.0f} frames/s "
                        f"and {min(tx, 1.0):.0%} of the rig's {rig.frames_per_s:,.0f}")
    if cpu > MAX_CPU_FRACTION:
        problems.append(f"python-can's slcan costs ~{SLCAN_RX_CPU_S * 1e6:.0f} us of CPU per received frame, "
                        f"{cpu:.0%} of a core at the car's rate")
    message = ""
    if problems:
        message = (f"slcan cannot keep the contract's rate at rate scale {rate_scale:g}: {'; '.join(problems)} "
                   f"(frames lost, the IMU late, the brake watchdog at risk); {RECOMMENDATION}")
    return Capacity("slcan", car.frames_per_s, rx, tx, cpu, message)
