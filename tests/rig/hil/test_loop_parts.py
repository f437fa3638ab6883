"""The loop's parts on their own: the receive wait on a pty (python-can serial), the stale-sensor guard,
the transmit schedule."""
import time

import can
import numpy as np
import pytest

from firmware_proto.busio import Receiver
from firmware_proto.codec import Codec
from rig.hil.loop_control import StaleGuard
from rig.hil.loop_tx import TransmitSide
from rig.hil.transport import open_pty_bus


@pytest.fixture
def pty_link():
    rig, channel = open_pty_bus("serial")
    car = can.Bus(interface="serial", channel=channel)
    yield rig, car
    car.shutdown()
    rig.shutdown()


def test_receiver_keeps_its_timeout_on_a_serial_pty_where_recv_does_not(pty_link):
    rig, car = pty_link
    t = time.monotonic()
    assert Receiver(rig).recv(0.002) is None
    waited = time.monotonic() - t
    t = time.monotonic()
    assert rig.recv(timeout=0.002) is None  # python-can's SerialBus blocks for its serial timeout (0.1 s)
    assert time.monotonic() - t > 0.05 > waited
    car.send(can.Message(arbitration_id=0x101, data=bytes(7), is_extended_id=False))
    msg = Receiver(rig).recv(5.0)
    assert msg is not None and msg.arbitration_id == 0x101 and bytes(msg.data) == bytes(7)


def test_two_pty_links_are_separate(pty_link):
    rig, car = pty_link
    other, other_channel = open_pty_bus("serial")
    try:
        assert other_channel != car.channel_info
        car.send(can.Message(arbitration_id=0x20, data=b"\x01", is_extended_id=False))
        assert Receiver(other).recv(0.2) is None and Receiver(rig).recv(5.0) is not None
    finally:
        other.shutdown()


def test_stale_guard_releases_after_its_limit_and_recovers():
    g = StaleGuard(limit_ns=5_000_000)
    assert g.update(0, True, True, armed=True) is None
    # stale from 1 ms on: released once more than 5 ms have passed (at 7 ms), not before
    assert [g.update(t * 1_000_000, True, False, armed=True) for t in range(1, 8)] == [None] * 6 + ["released"]
    assert g.released and g.update(8_000_000, False, True, armed=True) is None  # fresh but invalid: still stale
    assert g.update(9_000_000, True, True, armed=True) == "recovered" and not g.released


def test_stale_guard_has_nothing_to_release_before_the_first_step():
    g = StaleGuard(limit_ns=1)
    assert [g.update(t, False, False, armed=False) for t in range(5)] == [None] * 5 and not g.released


class RecordingBus:
    def __init__(self):
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)


class RecordingLog:
    def __init__(self):
        self.lines = []

    def log_frame(self, msg, t_ns, is_rx):
        self.lines.append((msg.arbitration_id, is_rx))


def test_transmit_side_schedule_clipping_and_deferred_log():
    codec = Codec()
    bus, log = RecordingBus(), RecordingLog()
    tx = TransmitSide(bus, codec, rate_hz=1000.0, rate_scale=1.0, recorder=log)
    assert tx.every_drive == 5 and tx.every_heartbeat == 10  # the DBC's 5 and 10 ms periods at 1 kHz
    base = time.monotonic_ns()  # wake times are monotonic: a command's interval counts from its send time
    sent = tx.tick(0, base, np.array([1.5, -0.2, 0.25, 0.0]), command=2, send_drive=True, steer_rad=0.1,
                   throttle=0.2, rig_state=1, estop=False)
    assert sent.duty == (1.0, 0.0, 0.25, 0.0)
    assert [m.arbitration_id for m in bus.sent] == [0x20, 0x30, 0x10, 0x40]  # brakes first
    assert log.lines == []  # nothing logged before the tick's last command frame
    tx.log_sent()
    assert log.lines == [(0x20, False), (0x30, False), (0x10, False), (0x40, False)]
    bus.sent.clear()
    for tick in range(1, 10):
        tx.tick(tick, base + tick * 1_000_000, np.zeros(4), command=3 if tick == 1 else None, send_drive=True,
                steer_rad=0.0, throttle=0.0, rig_state=1, estop=False)
    ids = [m.arbitration_id for m in bus.sent]
    assert ids.count(0x20) == 9 and ids.count(0x30) == 1 and 0x40 not in ids  # drive at tick 5 only
    assert tx.command_interval_ns == 20_000_000 and 0x10 not in ids  # the second command waits 20 ms
    assert tx.pending_command == 3
    tx.tick(20, tx.last_command_ns + tx.command_interval_ns, np.zeros(4), command=None, send_drive=False, steer_rad=0.0, throttle=0.0,
            rig_state=1, estop=False)
    assert [m.arbitration_id for m in bus.sent[-3:]] == [0x20, 0x10, 0x40] and tx.pending_command is None
    assert codec.decode(bus.sent[0]).values["brake_duty_fl"] == 0.0


def _frames(n):
    rng = np.random.default_rng(7)
    return [can.Message(arbitration_id=int(rng.integers(0, 0x7FF)), data=bytes(rng.integers(0, 256, k % 9).astype(np.uint8)),
                        is_extended_id=False) for k in range(n)]


def test_lean_serial_carries_every_frame_both_ways_as_pyserial_does(pty_link):
    from rig.hil.transport import lean_serial
    rig, car = pty_link
    assert getattr(rig, "_lean", False) and lean_serial(car) and not lean_serial(car)  # once per bus
    sent = _frames(300)
    for direction, (tx, rx) in (("rig->car", (rig, car)), ("car->rig", (car, rig))):
        got = []
        receiver = Receiver(rx)
        for msg in sent:
            tx.send(msg)
            while (m := receiver.recv(0.0)) is not None:
                got.append(m)
        while len(got) < len(sent) and (m := receiver.recv(5.0)) is not None:
            got.append(m)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
            [(m.arbitration_id, bytes(m.data)) for m in sent], direction


def test_lean_serial_write_on_a_full_pty_falls_back_to_pyserial_and_keeps_frames_whole(pty_link):
    """The car stops reading: the lean write's short write or EAGAIN goes to pyserial's write, which
    waits (here for its write timeout, then CanTimeoutError); every frame before stays whole and in order."""
    rig, car = pty_link
    rig._ser.write_timeout = 0.05
    sent = _frames(20000)
    n = 0
    with pytest.raises(can.CanTimeoutError):
        for msg in sent:
            rig.send(msg)
            n += 1
    assert 100 < n < len(sent)  # the pty filled up
    receiver, got = Receiver(car), []
    while len(got) < n and (m := receiver.recv(2.0)) is not None:
        got.append(m)
    assert [(m.arbitration_id, bytes(m.data)) for m in got[:n]] == [(m.arbitration_id, bytes(m.data)) for m in sent[:n]]


@pytest.mark.slow
def test_a_car_that_stops_reading_makes_the_rig_s_send_fail_not_hang(pty_link):
    """Without a write timeout pyserial blocks for good once the pty is full: the loop would hang with no
    car-lost check and no closed record. The rig's end has one (rig.hil.transport.WRITE_TIMEOUT_S): the send
    that cannot be written raises CanTimeoutError, which the loop ends as a bus error."""
    import threading

    from rig.hil.transport import WRITE_TIMEOUT_S
    rig, _car = pty_link  # the car's end is open and never read
    assert rig._ser.write_timeout == WRITE_TIMEOUT_S
    outcome = {}

    def fill():
        started = None
        try:
            for msg in _frames(200000):
                started = time.monotonic()
                rig.send(msg)
        except can.CanTimeoutError:
            outcome["blocked_s"] = time.monotonic() - started
    thread = threading.Thread(target=fill, daemon=True)
    thread.start()
    thread.join(timeout=60)  # a broken variant (write_timeout None) never returns: it is caught here
    assert not thread.is_alive(), "the rig's send blocked on a full pty with no timeout"
    assert WRITE_TIMEOUT_S * 0.9 <= outcome["blocked_s"] <= WRITE_TIMEOUT_S + 5.0
