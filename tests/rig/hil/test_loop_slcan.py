"""The rig's bus over slcan (python-can + pyserial) without hardware: a fake Lawicel adapter on a pty."""
import os
import select
import threading
import time
import tty

import pytest

from firmware_proto.codec import Codec, Transmitter
from firmware_proto.e2e import Status
from firmware_proto.rx_check import RxChecker
from rig.hil.busconfig import BusConfig


class FakeLawicel:
    """The adapter end of a pty: records the ASCII commands the host writes, can answer with frames."""

    def __init__(self):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        self.lines: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                buf += os.read(self.master, 4096)
            except OSError:
                return
            *done, buf = buf.split(b"\r")
            self.lines.extend(line.decode() for line in done)

    def send_frame(self, arbitration_id: int, data: bytes):
        os.write(self.master, f"t{arbitration_id:03X}{len(data)}{data.hex().upper()}\r".encode())

    def wait_for(self, prefix: str, timeout_s: float = 5.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines:
                if line.startswith(prefix):
                    return line
            time.sleep(0.01)
        pytest.fail(f"the adapter never got {prefix!r}; got {self.lines}")

    def close(self):
        self._stop.set()
        self._thread.join(timeout=1)
        os.close(self.master)
        os.close(self._slave)


def test_slcan_bus_from_port_at_baud_sends_and_receives_car_frames():
    fake = FakeLawicel()
    cfg = BusConfig.parse(f"slcan:{fake.path}@115200", bitrate=1_000_000, options={"sleep_after_open": 0})
    bus = cfg.open()
    try:
        assert fake.wait_for("S8") == "S8"  # 1 Mbit/s, then the channel opened
        fake.wait_for("O")
        codec = Codec()
        tx = Transmitter(codec)
        sent = tx.send(bus, "BRAKE_CMD", {"brake_duty_fl": 0.0, "brake_duty_fr": 0.25, "brake_duty_rl": 0.0,
                                          "brake_duty_rr": 0.125, "challenge": 0})
        line = fake.wait_for("t020")
        assert line == f"t0208{bytes(sent.data).hex().upper()}"
        car = Transmitter(codec)
        gyro = car.message("IMU_GYRO", {"gyro_x_radps": 0.5, "gyro_y_radps": 0.0, "gyro_z_radps": -0.25})
        fake.send_frame(gyro.arbitration_id, bytes(gyro.data))
        msg = bus.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x101
        result = RxChecker(codec, receiver="RIG").check(msg, 0.0)  # intact and in sequence (the first frame:
        assert result.status is Status.OK and result.intact.values["gyro_x_radps"] == pytest.approx(0.5)  # INIT)
        assert result.intact.values["gyro_z_radps"] == pytest.approx(-0.25)
    finally:
        bus.shutdown()
        fake.close()
