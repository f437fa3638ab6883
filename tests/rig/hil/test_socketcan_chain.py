"""The SocketCAN chain on vcan: python-can buses in two processes and can-utils see the same frames."""
import queue
import shutil
import subprocess
import sys
import threading
import time

import can
import pytest
from repo_paths import TESTS

pytestmark = pytest.mark.socketcan

PEER = TESTS / "vcan" / "can_peer.py"
PROBE_ID = 0x001
STOP_ID = 0x7FF
Frame = tuple[int, bool, bytes]  # (arbitration id, extended, data)


class LineReader:
    """Collects a subprocess's stdout lines on a thread so the test can wait for one with a timeout."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(proc.stdout,), daemon=True).start()

    def _pump(self, stream) -> None:
        for line in stream:
            self.lines.put(line.rstrip("\n"))

    def poll(self, predicate, timeout_s: float) -> str | None:
        """The first new line for which predicate holds, or None after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                return None
            self.seen.append(line)
            if predicate(line):
                return line
        return None

    def expect(self, predicate, timeout_s: float, what: str) -> str:
        """Like poll, but fail the test naming `what` on timeout."""
        line = self.poll(predicate, timeout_s)
        if line is None:
            pytest.fail(f"no {what} within {timeout_s} s; last lines: {self.seen[-5:]}")
        return line


def parse_candump_line(line: str) -> tuple[float, Frame]:
    """Parse candump -L's '(time_s) iface ID#DATA'; an 8-digit ID is an extended one."""
    stamp, _, frame = line.split()
    ident, _, payload = frame.partition("#")
    return float(stamp.strip("()")), (int(ident, 16), len(ident) == 8, bytes.fromhex(payload))


def frame_of(msg: can.Message) -> Frame:
    """A python-can message as a comparable (id, extended, data) tuple."""
    return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


def expected_reply(frame: Frame) -> Frame:
    """What the peer must answer: the next identifier and every data bit inverted."""
    ident, extended, data = frame
    return ident + 1, extended, bytes(b ^ 0xFF for b in data)


def recv_frame(bus: can.BusABC, timeout_s: float = 10.0) -> Frame:
    """Receive one frame from bus or fail."""
    msg = bus.recv(timeout=timeout_s)
    assert msg is not None, f"no frame received within {timeout_s} s"
    return frame_of(msg)


def send(bus: can.BusABC, frame: Frame) -> None:
    """Send an (id, extended, data) frame on bus."""
    ident, extended, data = frame
    bus.send(can.Message(arbitration_id=ident, is_extended_id=extended, data=data))


@pytest.fixture
def candump(vcan_channel):
    """candump -L on the channel, already proven to be listening."""
    tool = shutil.which("candump")
    assert tool, "candump not found (Debian package can-utils)"
    proc = subprocess.Popen([tool, "-L", vcan_channel], stdout=subprocess.PIPE, text=True)
    reader = LineReader(proc)
    yield proc, reader
    proc.terminate()
    proc.wait(timeout=10)


def test_two_processes_and_can_utils_share_the_frames(vcan_channel, candump):
    dump_proc, dump = candump
    requests: list[Frame] = [(0x120, False, bytes(range(i, i + i % 9))) for i in range(12)]
    requests.append((0x1ABCDE0, True, b"\x00\x11\x22\x33\x44\x55\x66\x77"))
    from_cansend: Frame = (0x456, False, bytes.fromhex("DEADBEEF"))

    with can.Bus(interface="socketcan", channel=vcan_channel) as bus:
        # candump may still be starting: probe until it prints a probe frame.
        deadline = time.monotonic() + 30
        while True:
            send(bus, (PROBE_ID, False, b"\x01"))
            if dump.poll(lambda line: f" {PROBE_ID:03X}#" in line, 0.5) is not None:
                break
            assert time.monotonic() < deadline, "candump never showed a probe frame"

        peer = subprocess.Popen([sys.executable, str(PEER), vcan_channel], stdout=subprocess.PIPE, text=True)
        try:
            out = LineReader(peer)
            out.expect(lambda line: line == "READY", 120, "READY from the peer process")
            replies = []
            for frame in requests:
                send(bus, frame)
                replies.append(recv_frame(bus))
            subprocess.run(["cansend", vcan_channel, "456#DEADBEEF"], check=True, timeout=30)
            seen_after_cansend = [recv_frame(bus), recv_frame(bus)]
            send(bus, (STOP_ID, False, b""))
            done = out.expect(lambda line: line.startswith(("DONE", "TIMEOUT")), 30, "DONE from the peer")
            assert peer.wait(timeout=30) == 0
        finally:
            if peer.poll() is None:
                peer.kill()
                peer.wait()

    assert replies == [expected_reply(f) for f in requests]
    assert seen_after_cansend == [from_cansend, expected_reply(from_cansend)]
    assert done == f"DONE {len(requests) + 1}"

    dump.expect(lambda line: line.endswith(f" {STOP_ID:03X}#"), 10, "the stop frame in candump")
    # One frame reaches the sockets one after another, so on two CPUs a quick answer can overtake it on
    # its way to candump; the kernel's receive timestamps keep the order the frames were sent in.
    on_bus = sorted(parse_candump_line(line) for line in dump.seen)
    on_bus = [frame for _, frame in on_bus if frame[0] != PROBE_ID]
    expected = [f for req in requests for f in (req, expected_reply(req))]
    expected += [from_cansend, expected_reply(from_cansend), (STOP_ID, False, b"")]
    assert on_bus == expected
    assert all(f" {vcan_channel} " in line for line in dump.seen)
    assert dump_proc.poll() is None, "candump exited early"
