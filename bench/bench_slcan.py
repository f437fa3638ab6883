"""What receiving the car's frames costs over slcan, against python-can `serial` over the same kind of pty in
the same run: the car's frame mix at its full rate (2,510 frames/s: rig.hil.bus_capacity) written by another
process into a pty, read by python-can on the other end; CPU of the reading thread per received frame.

    .venv/bin/python bench/bench_slcan.py [seconds]

A pty has no baud rate: this is python-can's parsing cost alone, what an USB-CDC slcan adapter (a ttyACM)
costs the loop. A real UART at 115,200 baud carries 23 % of those frames at most (rig.hil.bus_capacity).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
import threading
import time

import can

from firmware_proto.busio import Receiver
from firmware_proto.codec import Codec
from rig.hil.busconfig import BusConfig
from rig.hil.bus_capacity import load
from rig.hil.transport import open_pty_bus


def _writer(channel: str, interface: str, seconds: float, go) -> None:
    """The car's cyclic frames at their rates, every ms, on `interface` over the pty's other end."""
    codec = Codec()
    specs = [(s, round(s.period_s * 1000)) for s in codec.sent_by("CAR") if s.period_s]
    msgs = {s.name: codec.encode(s.name, dict.fromkeys(s.signals, 0.0), 0) for s, _ in specs}
    options = {"sleep_after_open": 0} if interface == "slcan" else {}
    bus = BusConfig(interface=interface, channel=channel, options=tuple(options.items())).open()
    go.wait()
    t0 = time.monotonic()
    tick = 0
    while time.monotonic() - t0 < seconds:
        for spec, every in specs:
            if tick % every == 0:
                bus.send(msgs[spec.name])
        tick += 1
        time.sleep(max(0.0, t0 + tick * 1e-3 - time.monotonic()))
    bus.shutdown()


def measure(interface: str, seconds: float) -> tuple[int, float, float]:
    """(frames received, CPU s of the reader, wall s) of `seconds` of the car's frames over `interface`."""
    bus, channel = open_pty_bus(interface)
    hold = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)  # no EIO on the rig's end when the writer ends
    receiver = Receiver(bus)  # select() on the descriptor: python-can's serial and slcan ignore recv's timeout
    go = mp.Event()
    proc = mp.Process(target=_writer, args=(channel, interface, seconds, go), daemon=True)
    proc.start()
    frames, cpu = 0, 0.0
    done = threading.Event()

    def read() -> None:
        nonlocal frames, cpu
        start = time.thread_time()
        while not done.is_set():
            if receiver.recv(0.05) is not None:
                frames += 1
        cpu = time.thread_time() - start
    reader = threading.Thread(target=read)
    time.sleep(0.5)  # the writer's bus open
    go.set()
    t0 = time.monotonic()
    reader.start()
    proc.join(seconds + 10)
    time.sleep(0.2)
    done.set()
    reader.join()
    wall = time.monotonic() - t0
    bus.shutdown()
    os.close(hold)
    return frames, cpu, wall


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
    expected = load("CAR").frames_per_s * seconds
    print(f"the car's frames for {seconds:g} s ({expected:.0f} expected), load {os.getloadavg()[0]:.1f}, "
          f"python-can {can.__version__}")
    base = None
    for interface in ("serial", "slcan"):
        frames, cpu, wall = measure(interface, seconds)
        per = cpu / frames if frames else float("nan")
        base = base or per
        print(f"  {interface:<7} {frames:6d} frames ({frames / expected:.0%}), reader CPU {cpu:.2f} s: "
              f"{per * 1e6:.0f} us per frame, {per * frames / wall:.0%} of a core; ratio to serial {per / base:.2f}")


if __name__ == "__main__":
    main()
