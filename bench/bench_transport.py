"""Cross-process CAN transports on this machine: one-way latency and CPU per frame, against python-can
`virtual` inside one process, measured in the same run.

The rig sends one 8-byte frame per millisecond; a peer echoes it (python-can on the other end). Printed:
one-way latency (half the round trip) p50/p99/max, CPU time per frame on each side, and the ratios to the
in-process `virtual` baseline. Candidates: python-can `serial` and `slcan` over a pty pair (rig.hil.transport),
each with the peer in another process; `socketcan` on a vcan channel if the kernel has one (--vcan).
`udp_multicast` is not measured: it needs msgpack, echoes every frame to its sender, and its datagrams
leave through the default route here (`ip route get 239.74.163.2` -> dev eth0).

    .venv/bin/python bench/bench_transport.py --frames 5000
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
import uuid

import can
import numpy as np

from firmware_proto.busio import Receiver
from rig.hil.transport import open_pty_bus

STOP_ID = 0x7FF


def echo(bus: can.BusABC) -> None:
    rx = Receiver(bus)
    while True:
        msg = rx.recv(1.0)
        if msg is None:
            continue
        if msg.arbitration_id == STOP_ID:
            return
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data, is_extended_id=False))


def peer_main(interface: str, channel: str) -> None:
    kw = {"sleep_after_open": 0} if interface == "slcan" else {}
    bus = can.Bus(interface=interface, channel=channel, **kw)
    print("READY", flush=True)
    cpu0 = time.process_time()
    try:
        echo(bus)
    finally:
        print(f"CPU {time.process_time() - cpu0:.6f}", flush=True)
        bus.shutdown()


def measure(bus: can.BusABC, frames: int, period_s: float = 1e-3) -> dict:
    rx = Receiver(bus)
    one_way = np.zeros(frames)
    data = bytes(range(8))
    cpu0 = time.process_time()
    t_next = time.monotonic()
    for k in range(frames):
        t_next += period_s
        while (left := t_next - time.monotonic()) > 0:
            time.sleep(left)
        t0 = time.monotonic_ns()
        bus.send(can.Message(arbitration_id=0x100, data=data, is_extended_id=False))
        give_up = t0 + 500_000_000
        while True:
            msg = rx.recv(0.5)
            if msg is not None and msg.arbitration_id == 0x101:
                break
            if time.monotonic_ns() > give_up:
                raise RuntimeError("the peer did not answer within 0.5 s")
        one_way[k] = (time.monotonic_ns() - t0) * 0.5e-9
    cpu = time.process_time() - cpu0
    bus.send(can.Message(arbitration_id=STOP_ID, data=b"", is_extended_id=False))
    return {"p50": np.percentile(one_way, 50), "p99": np.percentile(one_way, 99), "max": one_way.max(),
            "cpu_per_frame_s": cpu / (2 * frames)}


def run_virtual(frames: int) -> dict:
    channel = f"bench-transport-{uuid.uuid4().hex[:8]}"
    a, b = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    t = threading.Thread(target=echo, args=(b,), daemon=True)
    t.start()
    try:
        out = measure(a, frames)  # process time counts both threads: halve it for one side
        out["cpu_per_frame_s"] /= 2
        out["peer_cpu_per_frame_s"] = out["cpu_per_frame_s"]
        return out
    finally:
        t.join(timeout=5)
        a.shutdown()
        b.shutdown()


def run_process(interface: str, frames: int, channel: str | None = None) -> dict:
    if channel is None:
        bus, car_channel = open_pty_bus(interface)
    else:
        bus, car_channel = can.Bus(interface=interface, channel=channel), channel
    peer = subprocess.Popen([sys.executable, __file__, "--peer", interface, car_channel], stdout=subprocess.PIPE,
                            text=True)
    try:
        if peer.stdout.readline().strip() != "READY":
            raise RuntimeError(f"the {interface} peer did not start (exit {peer.wait()})")
        out = measure(bus, frames)
        cpu_line = peer.stdout.readline().split()
        peer.wait(timeout=10)
        out["peer_cpu_per_frame_s"] = float(cpu_line[1]) / (2 * frames)  # its work from READY on
        return out
    finally:
        if peer.returncode is None:
            peer.kill()
            peer.wait()
        bus.shutdown()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--vcan", default=None, help="also measure socketcan on this channel (e.g. vcan0)")
    p.add_argument("--peer", nargs=2, metavar=("INTERFACE", "CHANNEL"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.peer:
        peer_main(*args.peer)
        return 0
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}; "
          f"{args.frames} frames at 1 kHz each")
    rows = {"virtual, one process (baseline)": run_virtual(args.frames)}
    for iface in ("serial", "slcan"):
        rows[f"{iface} over a pty, two processes"] = run_process(iface, args.frames)
    if args.vcan:
        rows[f"socketcan {args.vcan}, two processes"] = run_process("socketcan", args.frames, args.vcan)
    base = rows["virtual, one process (baseline)"]
    print(f"  {'transport':36s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>8s} {'cpu/frame us':>13s} "
          f"{'peer cpu us':>12s}  {'p99 ratio':>9s} {'cpu ratio':>9s}")
    for name, r in rows.items():
        print(f"  {name:36s} {r['p50'] * 1e6:8.1f} {r['p99'] * 1e6:8.1f} {r['max'] * 1e6:8.0f} "
              f"{r['cpu_per_frame_s'] * 1e6:13.1f} {r['peer_cpu_per_frame_s'] * 1e6:12.1f}  "
              f"{r['p99'] / base['p99']:9.2f} {r['cpu_per_frame_s'] / base['cpu_per_frame_s']:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
