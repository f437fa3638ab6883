"""The emulated car in a child process, as a real car is another device: started, watched and stopped
by the rig's process, on a CAN link that crosses processes (rig.hil.transport).

    car = CarProcess(params, EmulatorConfig(rate_scale=0.5), BusConfig("serial", "/dev/pts/3"))
    car.start(on_exit=lambda why: stop.set(why))   # returns when the car is on the bus (READY), or raises
    ...                                            # car.pid, car.exit_status, car.stderr_tail()
    car.stop()                                     # stdin EOF -> the car stops; then SIGTERM, SIGKILL

The child (`python -m rig.hil.car_process`) reads its configuration as one JSON line on stdin and then
watches stdin: EOF (the parent closed it, or died) ends it. It also asks the kernel for SIGKILL when
its parent dies (PR_SET_PDEATHSIG; the kernel sends it when the thread that started the child ends, so
start it from a thread that outlives the run). It ignores SIGINT: Ctrl-C in a terminal reaches the whole
process group, and the rig must disarm the car before the car goes away. It prints `READY <pid>` once
the car is built, warmed up and on the bus, and a `STATS {json}` line when it stops; errors go to
stderr, exit status 1. A car that exits while the parent did not ask it to calls `on_exit` with its exit
status and the last line of its stderr, so the loop aborts the run with that reason.

Timing: the child freezes its start-up heap (rig.hil.scheduler.freeze_heap) before it says READY, as the
loop does: unfrozen, a full collection of it (sim, numba, cantools: ~30-45 ms here) stalled the car
now and then, so its sensor frames came late (the rig's tick went without a fresh sample) or its brake
watchdog saw a 20 ms gap it had itself made.
"""
from __future__ import annotations

import collections
import contextlib
import ctypes
import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import can
import serial

from rollover.errors import RunFailed

log = logging.getLogger(__name__)

PR_SET_PDEATHSIG = 1
STDERR_LINES = 40


class CarProcessError(RunFailed, RuntimeError):
    """The car process did not start, or it exited on its own; the message has its status and stderr."""


class CarProcess:
    """One emulated car in a child process (see the module docstring)."""

    def __init__(self, params, emulator_config, bus_config, realtime=None, start_timeout_s: float = 120.0):
        self.params = params
        self.emulator_config = emulator_config
        self.bus_config = bus_config
        self.realtime = realtime
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None
        self.stats: dict | None = None
        self.startup_s: float | None = None
        self._stderr: collections.deque[str] = collections.deque(maxlen=STDERR_LINES)
        self._ready = threading.Event()
        self._stopping = False
        self._threads: list[threading.Thread] = []

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def exit_status(self) -> int | None:
        return self.proc.returncode if self.proc is not None else None

    def stderr_tail(self, lines: int = 10) -> str:
        return "\n".join(list(self._stderr)[-lines:])

    def describe_exit(self) -> str:
        last = self._stderr[-1] if self._stderr else "no output on stderr"
        return f"the emulated car process (pid {self.pid}) exited with status {self.exit_status}: {last}"

    def start(self, on_exit: Callable[[str], None] | None = None) -> None:
        """Start the child and return once it is on the bus; CarProcessError if it fails to start."""
        from sim import params_to_dict
        config = {"parent_pid": os.getpid(), "car": params_to_dict(self.params),
                  "emulator": dataclasses.asdict(self.emulator_config), "bus": self.bus_config.to_dict(),
                  "realtime": dataclasses.asdict(self.realtime) if self.realtime is not None else None}
        started = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "rig.hil.car_process"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        self.proc.stdin.write(json.dumps(config) + "\n")
        self.proc.stdin.flush()
        for target in (self._read_stdout, self._read_stderr, lambda: self._watch(on_exit)):
            t = threading.Thread(target=target, name=f"car-process-{target.__name__}", daemon=True)
            t.start()
            self._threads.append(t)
        deadline = started + self.start_timeout_s
        while not self._ready.wait(0.05):
            if self.proc.poll() is not None:
                self._threads[1].join(timeout=2.0)  # the rest of its stderr
                raise CarProcessError(f"the emulated car process (pid {self.pid}) exited at start with status "
                                      f"{self.proc.returncode}:\n{self.stderr_tail() or '(no output on stderr)'}")
            if time.monotonic() > deadline:
                self.stop()
                raise CarProcessError(f"the emulated car process (pid {self.pid}) was not on the bus within "
                                      f"{self.start_timeout_s:g} s:\n{self.stderr_tail()}")
        self.startup_s = time.monotonic() - started

    def _read_stdout(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("READY"):
                self._ready.set()
            elif line.startswith("STATS "):
                with contextlib.suppress(ValueError):
                    self.stats = json.loads(line[6:])
            else:
                log.info("car process: %s", line.rstrip())

    def _read_stderr(self) -> None:
        for line in self.proc.stderr:
            self._stderr.append(line.rstrip())

    def _watch(self, on_exit) -> None:
        status = self.proc.wait()
        if not self._stopping and on_exit is not None:
            self._threads[1].join(timeout=2.0)
            on_exit(self.describe_exit())
        elif status not in (0, None) and not self._stopping:
            log.error("%s", self.describe_exit())

    def stop(self, timeout_s: float = 5.0, while_waiting: Callable[[], None] | None = None) -> int | None:
        """Ask the car to stop (stdin EOF), then SIGTERM, then SIGKILL; returns its exit status.
        `while_waiting` runs repeatedly until the car exits (the rig drains its end of the link, so a car
        blocked writing frames nobody read gets to see the request)."""
        if self.proc is None:
            return None
        self._stopping = True
        with contextlib.suppress(OSError, ValueError):
            self.proc.stdin.close()
        for step in ("eof", "term", "kill"):
            deadline = time.monotonic() + timeout_s
            while self.proc.poll() is None and time.monotonic() < deadline:
                if while_waiting is not None:
                    while_waiting()
                else:
                    time.sleep(0.01)
            if self.proc.poll() is not None:
                break
            self.proc.terminate() if step == "eof" else self.proc.kill()
        self.proc.wait()
        for t in self._threads:
            t.join(timeout=2.0)
        if self.proc.returncode:
            log.error("%s", self.describe_exit())
        return self.proc.returncode


# ---- the child ------------------------------------------------------------------------------------------

def _die_with_parent(parent_pid: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(3)


def _tell_parent(line: str) -> None:
    """One line of the child-to-parent protocol on stdout (READY, STATS): a pipe the parent reads, not a
    message to a person (those go through logging to stderr)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()

def child_main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    config = json.loads(sys.stdin.readline())
    _die_with_parent(config["parent_pid"])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    import sim
    from firmware_proto.emulator import EmulatedCar, EmulatorConfig, run
    from rig.hil.busconfig import BusConfig
    from rig.hil.transport import lean_serial
    from rig.hil.scheduler import RealtimeRequest, apply_realtime, freeze_heap
    from rollover.settings import from_mapping

    params = sim.params_from_dict(config["car"])
    emulator_config = from_mapping(EmulatorConfig, config["emulator"], "car process", "emulator")
    car = EmulatedCar(params, emulator_config)
    b = config["bus"]
    bus = BusConfig(interface=b["interface"], channel=b["channel"], bitrate=b["bitrate"],
                    filters=tuple(tuple(f) for f in b["filters"]), options=tuple(sorted(b["options"].items()))).open()
    lean_serial(bus)  # a pty link: pyserial's per-call overhead off the car's sends and reads (rig.hil.transport)

    def watch_stdin() -> None:
        sys.stdin.read()  # returns at EOF: the parent closed it or died
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    if config["realtime"] is not None:
        apply_realtime(RealtimeRequest(**config["realtime"]))
    freeze_heap()  # the start-up heap (sim, numba, cantools) out of every later collection: see below
    _tell_parent(f"READY {os.getpid()}")
    try:
        stats = run(bus, car, stop)
    except (can.CanError, OSError, serial.SerialException):
        if not stop.is_set():
            raise
        stats = None  # the rig closed its end of the link while the car was stopping
    finally:
        with contextlib.suppress(Exception):
            bus.shutdown()
    if stats is not None:
        out = dataclasses.asdict(stats)
        out["state"] = stats.state.name
        _tell_parent("STATS " + json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(child_main())
