"""Timing of the rig's fixed-rate loop against C cyclictest, measured at the same rate in the same run.

The loop runs the whole pipeline (receive and check frames, estimator, controller, allocation, send
BRAKE/DRIVE/heartbeat, record frames.log, trace.arrow and run.rrd) against a car on the bus, while
cyclictest (Debian's rt-tests) measures the machine's own wake-up latency concurrently at the same
period and scheduling policy. Printed: wake lateness p50/p99/max of both and the ratio, the loop's
overruns against cyclictest's wake-ups later than one period, and the loop's sensor-frame-to-brake-frame
latency. Targets: p99 lateness <= 1.5x cyclictest's, overruns <= 1.5x cyclictest's late wake-ups
and <= 0.1 % of ticks, p99 sensor-to-brake < 1 ms; with the firmware car, compute p50 <= 30 us and
p99 <= 150 us. A stall witness pinned to each CPU (bench/stall_witness.c) tells the overruns during a stall
of the machine (a vCPU descheduled by the host) from the loop's own, with the rate of chance overlaps.

Cars: `emulated` (firmware_proto.emulator: firmware, 8-DOF plant, sensors, in its own process on a
python-can `serial` pty link: the demo's set-up, rig.hil.harness.process_car), `firmware` (the car's firmware
logic with constant sensor frames, a light stand-in, in its own process on a pty link), `emulated-thread`
and `firmware-thread` (the same cars in a thread of this process on a `virtual` bus: the old set-ups, for
comparison), or `external` (a car already on --bus, e.g. `rig emulate` in another process on
socketcan:vcan0). Each result is printed with the load average before and after it. `--strategies` first prints the wait strategies measured here.

    .venv/bin/python bench/bench_loop.py --seconds 60                 # 1 kHz, both in-process cars
    .venv/bin/python bench/bench_loop.py --seconds 5 --car firmware   # a quick trial
    .venv/bin/python bench/bench_loop.py --strategies --seconds 0
    (guest) python bench/bench_loop.py --bus socketcan:vcan0 --car external --rate-scale 0.25 --seconds 20

cyclictest: `apt-get install rt-tests` (the script says so if it is missing).
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import os
import re
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np

import sim
from firmware_proto.cfirmware import CompilerMissing, compiler
from firmware_proto.codec import Codec
from firmware_proto.firmware import Firmware, FirmwareConfig
from rig.hil import session
from rig.hil.busconfig import BusConfig
from firmware_proto.busio import Receiver
from rig.hil.harness import emulated_car, process_car
from rig.hil.transport import lean_serial, open_pty_bus
from rig.hil.loop import LoopConfig, StopFlag
from rig.hil.scheduler import RealtimeRequest, now_ns, set_timer_slack


# ---- cyclictest ------------------------------------------------------------------------------------

def cyclictest_command(period_us: int, seconds: float, priority: int, max_us: int = 100_000) -> list[str]:
    exe = shutil.which("cyclictest")
    if exe is None:
        sys.exit("cyclictest not found: install Debian's rt-tests (apt-get install -y rt-tests) and run again")
    cmd = [exe, "-q", "-t1", f"-i{period_us}", f"-D{max(1, math.ceil(seconds))}s", f"-h{max_us}"]
    if priority:
        cmd.append(f"-p{priority}")
    return cmd


def parse_histogram(text: str, period_us: int) -> dict:
    """p50/p99/max latency (s) and wake-ups later than one period from cyclictest's -h output."""
    latency, counts = [], []
    overflows = 0
    for line in text.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)\s*$", line)
        if m:
            latency.append(int(m.group(1)))
            counts.append(int(m.group(2)))
        elif line.startswith("# Histogram Overflows"):
            overflows = int(line.split(":")[1].split()[0])
    lat, cnt = np.asarray(latency), np.asarray(counts)
    max_m = re.search(r"# Max Latencies:\s*(\d+)", text)
    total = int(cnt.sum()) + overflows
    if total == 0:
        raise RuntimeError(f"cyclictest printed no histogram:\n{text[-2000:]}")
    cum = np.cumsum(cnt)

    def pct(p: float) -> float:
        i = np.searchsorted(cum, p / 100 * total)
        return float(lat[i]) * 1e-6 if i < lat.size else math.inf

    return {"n": total, "p50": pct(50), "p99": pct(99),
            "max": int(max_m.group(1)) * 1e-6 if max_m else float(lat[cnt > 0].max()) * 1e-6,
            "later_than_period": int(cnt[lat > period_us].sum()) + overflows}


class Cyclictest:
    """cyclictest running alongside, for `seconds`."""

    def __init__(self, period_us: int, seconds: float, priority: int):
        self.period_us = period_us
        self.proc = subprocess.Popen(cyclictest_command(period_us, seconds, priority), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)

    def result(self) -> dict:
        out, _ = self.proc.communicate(timeout=600)
        return parse_histogram(out, self.period_us)


# ---- the stall witness: which overruns were the machine's --------------------------------------------

WITNESS_LATE_NS = 200_000  # the witness reports wake-ups later than this


class StallWitness:
    """bench/stall_witness.c running alongside, one pinned to each CPU (built with the system C compiler):
    every wake-up of a cyclictest-like thread later than WITNESS_LATE_NS, on the loop's clock. An overrun
    of the loop while a witness was late too is a stall of the machine (on this VM: the host descheduling
    a vCPU, which shows only on that CPU's witness); one without is the loop's own."""

    def __init__(self, period_ns: int, seconds: float, priority: int):
        try:
            cc = compiler()
        except CompilerMissing as exc:
            sys.exit(f"bench_loop: the stall witness needs a C compiler (--witness off runs without it): {exc}")
        self.exe = Path(tempfile.mkdtemp(prefix="stall_witness_")) / "stall_witness"
        subprocess.run([cc, "-O2", "-Wall", "-Wextra", "-o", str(self.exe), str(Path(__file__).with_name("stall_witness.c"))],
                       check=True)
        self.procs = [subprocess.Popen([str(self.exe), str(period_ns), f"{seconds:.3f}", str(priority),
                                        str(WITNESS_LATE_NS), str(cpu)], stdout=subprocess.PIPE, text=True)
                      for cpu in sorted(os.sched_getaffinity(0))]

    def result(self) -> dict:
        stalls, clocks, over_period = [], None, 0
        for proc in self.procs:
            out, _ = proc.communicate(timeout=600)
            summary = None
            for line in out.splitlines():
                word, *rest = line.split()
                if word == "late":
                    stalls.append((int(rest[0]), int(rest[1])))
                elif word == "clocks" and clocks is None:
                    clocks = (int(rest[0]), int(rest[1]))
                elif word == "wakes":
                    summary = dict(zip(rest[1::2], map(int, rest[2::2])))
            if clocks is None or summary is None:
                raise RuntimeError(f"stall witness printed no summary: {out[-500:]!r}")
            over_period += summary["over_period"]
        return {"stalls": np.array(stalls, dtype=np.int64).reshape(-1, 2), "clocks": clocks,
                "over_period": over_period, "cpus": len(self.procs)}


def attribute_overruns(run_dir: Path, witness: dict) -> dict:
    """Split the loop's overruns into those during a witness stall (the machine's) and the loop's own."""
    from rig.hil.record import read_trace, run_json
    meta = run_json(run_dir)
    mono0, real0 = witness["clocks"]
    clock0_epoch_s = meta["t0_epoch_s"] - meta["t0_mono_s"]
    clock0_ns = mono0 + round((clock0_epoch_s - real0 * 1e-9) * 1e9)
    trace = read_trace(run_dir / "trace.arrow")
    col = lambda name: trace.column(name).to_numpy(zero_copy_only=False)  # noqa: E731
    late_all, compute_all = col("wake_lateness_s"), col("compute_s")
    start = clock0_ns + np.round(col("t_mono_s") * 1e9).astype(np.int64)  # each tick's deadline ..
    stop = start + np.round((late_all + compute_all) * 1e9).astype(np.int64)  # .. to its end
    in_stall = np.zeros(start.shape, dtype=bool)
    if len(witness["stalls"]):
        stalls = witness["stalls"][np.argsort(witness["stalls"][:, 0])]
        s_start, s_stop_max = stalls[:, 0], np.maximum.accumulate(stalls[:, 0] + stalls[:, 1])
        before = np.searchsorted(s_start, stop)  # the stalls that began before the tick ended ..
        in_stall = (before > 0) & (s_stop_max[np.maximum(before - 1, 0)] > start)  # .. one still on at its deadline
    over = col("overrun").astype(bool)
    shared, own = in_stall[over], ~in_stall[over]
    late_s, compute_s = late_all[over], compute_all[over]
    return {"overruns": int(over.sum()), "shared": int(shared.sum()), "own": int(own.sum()),
            "chance": float(in_stall[~over].mean()) if (~over).any() else math.nan,
            "own_ticks": col("tick")[over][own].astype(int).tolist(),
            "own_late_us": np.round(late_s[own] * 1e6).astype(int).tolist(),
            "own_compute_us": np.round(compute_s[own] * 1e6).astype(int).tolist()}


# ---- a light car: the firmware logic with constant sensor frames ------------------------------------

class FirmwareCar:
    """The car's firmware state machine on the bus, sending pre-encoded constant sensor frames."""

    def __init__(self, bus_config: BusConfig, params: sim.VehicleParams, speed_mps: float, rate_scale: float,
                 realtime: RealtimeRequest):
        self.bus = bus_config.open()
        lean_serial(self.bus)  # as the emulated car's process does on a pty (rig.hil.transport)
        self.receiver = Receiver(self.bus)
        self.codec = Codec()
        self.fw = Firmware(FirmwareConfig(), self.codec, rate_scale=rate_scale)
        self.dt_ns = round(1e6 / rate_scale)
        w = speed_mps / params.wheel.radius_m
        values = {"IMU_ACCEL": {"accel_x_mps2": 0.0, "accel_y_mps2": 0.0, "accel_z_mps2": 9.81, "challenge": 1},
                  "IMU_GYRO": {"gyro_x_radps": 0.0, "gyro_y_radps": 0.0, "gyro_z_radps": 0.0},
                  "WHEEL_SPEED": {f"wheel_speed_{k}_radps": w for k in sim.WHEELS},
                  "STEER_MEAS": {"steer_angle_rad": 0.0}}
        self.frames = {n: [self.codec.encode(n, v, c) for c in range(16)] for n, v in values.items()}
        self.every = {s.name: round(s.period_s * 1000) for s in self.codec.sent_by("CAR")}
        self.realtime = realtime
        self.skipped = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        from rig.hil.scheduler import apply_realtime, freeze_heap
        apply_realtime(self.realtime)
        freeze_heap()  # as the loop and the emulated car's process do
        t0 = now_ns()
        k, counters = 0, {}
        while not self.stop.is_set():
            k += 1
            deadline = t0 + k * self.dt_ns
            behind = (now_ns() - deadline) // self.dt_ns
            if behind > 0:  # stalled (blocked on a full pty while the rig was not reading, before its loop
                k += behind  # started): skip the missed ticks, as the emulated car does, instead of sending
                deadline += behind * self.dt_ns  # thousands of them in a burst (the loop drained 64 frames
                self.skipped += behind  # a tick for 70 ticks, all overruns, at the start of 1 run in 4)
            while (left := deadline - now_ns()) > 0:
                msg = self.receiver.recv(left * 1e-9)
                if msg is not None:
                    self.fw.receive(msg, (now_ns() - t0) * 1e-9)
            for _ in range(64):  # late: what arrived while this car was not running counts before its update
                msg = self.receiver.recv(0.0)
                if msg is None:
                    break
                self.fw.receive(msg, (now_ns() - t0) * 1e-9)
            t = (now_ns() - t0) * 1e-9
            self.fw.update(t)
            for name, every in self.every.items():
                if k % every:
                    continue
                c = counters.get(name, 0)
                counters[name] = (c + 1) % 16
                if name in self.frames:
                    msg = self.frames[name][c]
                elif name == "CAR_STATUS":
                    msg = self.codec.encode(name, self.fw.status_values(t, 7.4), c)
                else:
                    msg = self.codec.encode(name, self.fw.diag_values(), c)
                self.bus.send(msg)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.shutdown()


class FirmwareCarProcess:
    """The light car in a child process (this script, --firmware-car-child) on a pty link of its own."""

    def __init__(self, params: sim.VehicleParams, speed_mps: float, rate_scale: float, realtime: RealtimeRequest):
        self.args = [params.name, repr(speed_mps), repr(rate_scale), str(realtime.priority)]

    def __enter__(self):
        self.bus, channel = open_pty_bus("serial")
        self._hold = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self.bus_config = BusConfig(interface="serial", channel="/dev/ptmx")
        self.transport = f"python-can serial over pty {channel}"
        self.proc = subprocess.Popen([sys.executable, __file__, "--firmware-car-child", channel, str(os.getpid()),
                                      *self.args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        if self.proc.stdout.readline().strip() != "READY":
            raise RuntimeError(f"the firmware car process exited at start with status {self.proc.wait()}")
        self.pid = self.proc.pid
        return self

    def __exit__(self, *exc):
        self.proc.stdin.close()
        rx = Receiver(self.bus)
        deadline = time.monotonic() + 10
        while self.proc.poll() is None and time.monotonic() < deadline:
            rx.recv(0.01)  # drain, so a car blocked writing sees the EOF
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.bus.shutdown()
        os.close(self._hold)


def firmware_car_child(channel: str, parent_pid: str, car: str, speed: str, rate_scale: str, priority: str) -> int:
    from rig.hil.car_process import _die_with_parent
    _die_with_parent(int(parent_pid))
    car_ctx = FirmwareCar(BusConfig(interface="serial", channel=channel), sim.load_preset(car), float(speed),
                          float(rate_scale), RealtimeRequest(priority=int(priority)))
    print("READY", flush=True)
    threading.Thread(target=lambda: (sys.stdin.read(), car_ctx.stop.set()), daemon=True).start()
    try:
        car_ctx._run()
    except (can.CanError, OSError):
        if not car_ctx.stop.is_set():
            raise
    finally:
        car_ctx.bus.shutdown()
    return 0


# ---- one measured loop run -----------------------------------------------------------------------

def loop_run(args, car_kind: str) -> tuple[dict, dict, Path]:
    """Run the loop against the car with cyclictest alongside; returns (loop timing, cyclictest, run dir)."""
    params = sim.load_preset("scale10")
    speed = sim.car_speed_mps(params, 50 / 3.6)
    rate_hz = args.rate_hz or 1000.0 * args.rate_scale
    bus_cfg = BusConfig.parse(args.bus or f"virtual:bench-{uuid.uuid4().hex[:8]}")
    rt = RealtimeRequest(priority=args.rt_priority, cpu=args.cpu)
    car_rt = RealtimeRequest(priority=args.rt_priority, cpu=args.car_cpu)
    loop_cfg = LoopConfig(rate_hz=rate_hz, rate_scale=args.rate_scale, spin_s=args.spin_us * 1e-6,
                          phase_guard_s=min(args.phase_guard_us * 1e-6, 0.5 / rate_hz),
                          phase_quantile=args.phase_quantile, realtime=rt, pace_gc=not args.no_pace_gc)
    # a long steady cornering at the entry speed, speed held, the controller closed throughout
    maneuver = sim.steady_turn(params, speed, steer_rad=0.03, duration_s=args.seconds)
    runs_dir = Path(args.runs_dir or tempfile.mkdtemp(prefix="bench_loop_"))
    spec = session.RunSpec(bus=bus_cfg, car=params, maneuver=maneuver, controller=args.controller, loop=loop_cfg,
                           runs_dir=runs_dir, twin=args.twin == "on")
    stop = StopFlag()
    if car_kind == "emulated":
        car_ctx = process_car(params, args.rate_scale, speed, realtime=car_rt, on_exit=stop.set)
    elif car_kind == "emulated-thread":
        car_ctx = emulated_car(params, bus_cfg, args.rate_scale, speed, realtime=car_rt)
    elif car_kind == "firmware":
        car_ctx = FirmwareCarProcess(params, speed, args.rate_scale, car_rt)
    elif car_kind == "firmware-thread":
        car_ctx = FirmwareCar(bus_cfg, params, speed, args.rate_scale, car_rt)
    else:
        car_ctx = _Nothing()
    with car_ctx as car:
        if car_kind in ("emulated", "firmware"):
            bus, spec = car.bus, dataclasses.replace(spec, bus=car.bus_config)
            pid = car.car.pid if car_kind == "emulated" else car.pid
            print(f"\n  {car_kind} car: process {pid} on {car.transport}", flush=True)
        else:
            bus = bus_cfg.open()
        try:
            lead_s = 3.0  # writer start, connect, calibrate, approach before the maneuver
            cyc = Cyclictest(round(1e6 / rate_hz), args.seconds + lead_s, args.rt_priority)
            witness = StallWitness(round(1e9 / rate_hz), args.seconds + lead_s, args.rt_priority) \
                if args.witness == "on" else None
            with GcWatch() as gcw:
                outcome = session.run(spec, bus=bus, stop=stop)
            cyc_result = cyc.result()
            if witness is not None:
                cyc_result["witness"] = witness.result()
        finally:
            if car_kind not in ("emulated", "firmware"):
                bus.shutdown()
    return outcome.result.timing | {"status": outcome.result.status, "gc_watch": gcw.summary()}, cyc_result, outcome.run_dir


class GcWatch:
    """Counts the garbage collections of this process while the block runs, and how long they took."""

    def __init__(self):
        self.times: dict[int, list[int]] = {0: [], 1: [], 2: []}
        self.long: list[tuple[float, int, float]] = []  # (s into the block, generation, ms) of those over 1 ms
        self._start = 0
        self._t0 = time.perf_counter_ns()

    def _callback(self, phase, info):
        if phase == "start":
            self._start = time.perf_counter_ns()
        else:
            took = time.perf_counter_ns() - self._start
            self.times[info["generation"]].append(took)
            if took > 1_000_000:
                self.long.append(((self._start - self._t0) * 1e-9, info["generation"], took * 1e-6))

    def __enter__(self):
        gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc):
        gc.callbacks.remove(self._callback)

    def summary(self) -> str:
        counts = ", ".join(f"gen{g} {len(t)} (max {max(t) / 1e3:.0f} us)" if t else f"gen{g} 0"
                           for g, t in self.times.items())
        return counts + "".join(f"; {ms:.1f} ms gen{g} at {t:.1f} s" for t, g, ms in self.long[:6])


class _Nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


def report(name: str, timing: dict, cyc: dict, period_s: float) -> bool:
    """Print the figures with their ratios; True if every target is met."""
    late, lat = timing["wake_lateness_s"], timing["sensor_to_brake_latency_s"]
    r99 = late["p99"] / cyc["p99"] if cyc["p99"] else math.inf
    ro = timing["overruns"] / max(cyc["later_than_period"], 1)
    print(f"\n== loop with the {name} car{'' if timing['gc']['paced'] else ' (gc not paced)'}: {timing['ticks']} ticks at {timing['rate_hz']:g} Hz "
          f"(achieved {timing.get('achieved_rate_hz') or float('nan'):.1f} Hz), run {timing['status']}")
    print(f"  {'':28s} {'loop':>10s} {'cyclictest':>11s} {'ratio':>7s}  target")
    print(f"  {'wake lateness p50':28s} {late['p50'] * 1e6:9.1f}us {cyc['p50'] * 1e6:10.1f}us "
          f"{late['p50'] / cyc['p50'] if cyc['p50'] else math.inf:7.2f}")
    print(f"  {'wake lateness p99':28s} {late['p99'] * 1e6:9.1f}us {cyc['p99'] * 1e6:10.1f}us {r99:7.2f}  <= 1.5")
    print(f"  {'wake lateness max':28s} {late['max'] * 1e6:9.1f}us {cyc['max'] * 1e6:10.1f}us "
          f"{late['max'] / cyc['max'] if cyc['max'] else math.inf:7.2f}")
    print(f"  {'overruns / late wake-ups':28s} {timing['overruns']:10d} {cyc['later_than_period']:11d} {ro:7.2f}"
          f"  <= 1.5   (cyclictest: wake-ups later than one period, of {cyc['n']})")
    print(f"  {'overruns, share of ticks':28s} {timing['overrun_fraction'] * 100:9.3f}%"
          f" {cyc['later_than_period'] / max(cyc['n'], 1) * 100:10.3f}%          <= 0.1 %")
    if "attribution" in cyc:
        a, w = cyc["attribution"], cyc["witness"]
        own = ", ".join(f"{la}+{co} (tick {k})" for k, la, co in zip(a["own_ticks"][:10], a["own_late_us"][:10],
                                                                    a["own_compute_us"][:10]))
        print(f"  {'overruns in a machine stall':28s} {a['shared']:10d}   (the stall witness late > "
              f"{WITNESS_LATE_NS // 1000} us at the same time; on {w['cpus']} CPUs they saw {len(w['stalls'])} "
              f"such, {w['over_period']} later than one period; by chance {a['chance']:.2%} of the other ticks overlap one)")
        print(f"  {'overruns of the loop alone':28s} {a['own']:10d}   wake lateness + compute, us: {own or '-'}")
    print(f"  {'longest overrun run':28s} {timing['longest_overrun_run']:10d}")
    print(f"  {'skipped deadlines':28s} {timing['skipped_deadlines']:10d}")
    print(f"  {'garbage collections':28s} {timing.get('gc_watch', '-')}")
    comp = timing["compute_s"]
    print(f"  {'compute p50 / p99':28s} {comp['p50'] * 1e6:9.1f}us {comp['p99'] * 1e6:9.1f}us"
          + ("    <= 30 / 150 us (the firmware car)" if name == "firmware" else ""))
    print(f"  {'sensor age at use p50/p99':28s} {timing['sensor_age_s']['p50'] * 1e6:9.1f}us "
          f"{timing['sensor_age_s']['p99'] * 1e6:9.1f}us")
    if "samples_missed" in timing:
        print(f"  {'samples missed (car late)':28s} {timing['samples_missed']:10d}   ticks without a fresh sample")
    print(f"  {'sensor->brake p50 / p99':28s} {lat['p50'] * 1e6:9.1f}us {lat['p99'] * 1e6:9.1f}us "
          f"ratio to 1 ms {lat['p99'] / 1e-3:.2f}  < 1.0")
    ok = r99 <= 1.5 and ro <= 1.5 and timing["overrun_fraction"] <= 1e-3 and lat["p99"] < 1e-3
    if name == "firmware":  # the compute target is the hot path's own, measured with the light car
        ok &= comp["p50"] <= 30e-6 and comp["p99"] <= 150e-6
    print(f"  targets {'met' if ok else 'NOT met'}")
    print(f"  summary: car={name} late_p99_us={late['p99'] * 1e6:.0f} cyclictest_p99_us={cyc['p99'] * 1e6:.0f} "
          f"overruns={timing['overruns']} cyclictest_late={cyc['later_than_period']} "
          f"latency_p99_us={lat['p99'] * 1e6:.0f} status={timing['status'].split(':')[0]}")
    return ok


# ---- wait strategies -----------------------------------------------------------------------------

def _work(us: float) -> None:
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def strategy_lateness(kind: str, period_ns: int, n: int, work_us: float, spin_ns: int) -> dict:
    """Wake lateness of one wait strategy over n periods with work_us of work per tick."""
    a, b = socket.socketpair()
    vbus = can.Bus(interface="virtual", channel=f"strategy-{uuid.uuid4().hex[:6]}")
    late = np.zeros(n)
    start = now_ns()
    deadline = start + period_ns
    for k in range(n):
        if kind == "sleep(period) after work":
            _work(work_us)
            time.sleep(period_ns * 1e-9)
            continue
        rem = deadline - now_ns()
        if kind == "sleep to deadline":
            if rem > 0:
                time.sleep(rem * 1e-9)
        elif kind == "select to deadline":
            if rem > 0:
                select.select([a], [], [], rem * 1e-9)
        elif kind == "poll to deadline":
            p = select.poll()
            p.register(a, select.POLLIN)
            if rem > 0:
                p.poll(rem * 1e-6)
        elif kind == "epoll to deadline":
            with select.epoll() as e:
                e.register(a, select.EPOLLIN)
                if rem > 0:
                    e.poll(rem * 1e-9)
        elif kind == "select, then spin":
            if rem > spin_ns:
                select.select([a], [], [], (rem - spin_ns) * 1e-9)
            while now_ns() < deadline:
                pass
        elif kind == "bus recv, then spin (virtual)":
            if rem > spin_ns:
                vbus.recv(timeout=(rem - spin_ns) * 1e-9)
            while now_ns() < deadline:
                pass
        late[k] = now_ns() - deadline
        _work(work_us)
        deadline += period_ns
    elapsed = (now_ns() - start) * 1e-9
    vbus.shutdown()
    a.close()
    b.close()
    return {"rate_hz": n / elapsed, "p50": np.percentile(late, 50) * 1e-9, "p99": np.percentile(late, 99) * 1e-9,
            "max": late.max() * 1e-9, "late_over_period": int((late > period_ns).sum())}


def strategies(args) -> None:
    period_ns = round(1e9 / (args.rate_hz or 1000.0))
    n = int(args.strategy_seconds * 1e9 / period_ns)
    kinds = ["sleep(period) after work", "sleep to deadline", "select to deadline", "poll to deadline",
             "epoll to deadline", "select, then spin", "bus recv, then spin (virtual)"]
    print(f"wait strategies at {1e9 / period_ns:g} Hz, {n} ticks each, {args.strategy_work_us:g} us of work per "
          f"tick, spin {args.spin_us:g} us, SCHED_{'FIFO %d' % args.rt_priority if args.rt_priority else 'OTHER'}")
    from rig.hil.scheduler import apply_realtime, restore_scheduling
    for slack in (False, True):
        if slack:
            set_timer_slack(1)
        apply_realtime(RealtimeRequest(priority=args.rt_priority)) if args.rt_priority else None
        cyc = Cyclictest(period_ns // 1000, len(kinds) * args.strategy_seconds + 1, args.rt_priority)
        rows = {k: strategy_lateness(k, period_ns, n, args.strategy_work_us, round(args.spin_us * 1e3)) for k in kinds}
        c = cyc.result()
        restore_scheduling()
        print(f"\n  timer slack {'1 ns' if slack else 'default (50 us)'}; cyclictest alongside: "
              f"p50 {c['p50'] * 1e6:.0f} us, p99 {c['p99'] * 1e6:.0f} us, {c['later_than_period']} late")
        print(f"  {'strategy':32s} {'rate Hz':>9s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>8s} {'>period':>8s}"
              f" {'p99 / cyclictest':>17s}")
        for k, r in rows.items():
            print(f"  {k:32s} {r['rate_hz']:9.1f} {r['p50'] * 1e6:8.1f} {r['p99'] * 1e6:8.1f} {r['max'] * 1e6:8.0f} "
                  f"{r['late_over_period']:8d} {r['p99'] / c['p99'] if c['p99'] else math.inf:17.2f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="length of each measured loop run (0: none)")
    if len(sys.argv) > 1 and sys.argv[1] == "--firmware-car-child":
        return firmware_car_child(*sys.argv[2:])
    p.add_argument("--car", choices=("emulated", "emulated-thread", "firmware", "firmware-thread", "both", "external"),
                   default="both")
    p.add_argument("--bus", default=None, help="default: a fresh virtual channel")
    p.add_argument("--rate-hz", type=float, default=None, help="default 1000 x rate scale")
    p.add_argument("--rate-scale", type=float, default=1.0)
    p.add_argument("--rt-priority", type=int, default=50 if os.geteuid() == 0 else 0,
                   help="SCHED_FIFO priority of the loop, the car thread and cyclictest (0: SCHED_OTHER for all)")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop thread to this CPU")
    p.add_argument("--car-cpu", type=int, default=None, help="pin the in-process car's thread to this CPU")
    p.add_argument("--spin-us", type=float, default=250.0)
    p.add_argument("--phase-guard-us", type=float, default=150.0)
    p.add_argument("--phase-quantile", type=float, default=0.99)
    p.add_argument("--controller", default="pid-ltr")
    p.add_argument("--no-pace-gc", action="store_true", help="leave garbage collection automatic in the loop "
                   "(rig.hil.scheduler.GcPacer off), to compare")
    p.add_argument("--runs-dir", default=None)
    p.add_argument("--twin", choices=("on", "off"), default="on", help="the model's twin in the record writer (rig.hil.twin)")
    p.add_argument("--witness", choices=("on", "off"), default="on",
                   help="a stall witness on each CPU (bench/stall_witness.c) to attribute the overruns")
    p.add_argument("--strategies", action="store_true", help="first measure the wait strategies")
    p.add_argument("--strategy-seconds", type=float, default=5.0)
    p.add_argument("--strategy-work-us", type=float, default=150.0)
    args = p.parse_args()
    if args.strategies:
        strategies(args)
    ok = True
    if args.seconds > 0:
        kinds = ("emulated", "firmware") if args.car == "both" else (args.car,)
        for kind in kinds:
            load_before = os.getloadavg()
            timing, cyc, run_dir = loop_run(args, kind)
            if "witness" in cyc:
                cyc["attribution"] = attribute_overruns(run_dir, cyc["witness"])
            ok &= report(kind, timing, cyc, 1.0 / timing["rate_hz"])
            print(f"  load average (1/5/15 min) before {' '.join(f'{v:.2f}' for v in load_before)}, "
                  f"after {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
            print(f"  run directory: {run_dir}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
