"""Fixed-rate ticks on absolute deadlines of the monotonic clock, the wait between them, and phase lock.

Measured on this 2-core VM (bench/bench_loop.py --strategies prints the table again):
- `sleep(period)` after the work drifts (1 kHz ran at ~760-880 Hz): deadlines are absolute, k * period.
- Waiting in the bus's own blocking receive (python-can `recv(timeout)`: select() on the socket for
  socketcan and slcan, a condition variable for `virtual`) wakes ~50-100 us late at the median and
  stamps every frame as it arrives; so the wait receives until `spin_s` before the deadline, then
  spins on the monotonic clock (median lateness ~1 us). poll/epoll/selectors round their timeouts up
  to whole milliseconds and are not used.
- The thread's timer slack (50 us by default) is set to 1 ns: the median wake of select() drops from
  ~100 us to ~50 us late.
- SCHED_FIFO and pinning where permitted (root): p99 lateness falls several-fold under load. The spin
  is at most a fraction of the period, never the whole period (the kernel throttles a FIFO task that
  spins for 50 ms each second).

- Garbage collection: the start-up heap is frozen (a full collection of it took 30-60 ms here), and
  during the run automatic collection is off; GcPacer collects in the slack after each trace batch.
  Measured with bench/bench_loop.py's GcWatch, 60 s at 1 kHz, load 1.2-1.4: automatic, 118 gen-0 and
  11 gen-1 collections ran during the run wherever the allocation count tripped them, inside a tick
  or a wait (up to 0.3 ms and 1.6 ms); paced, all 660 ran in the slack (at most 0.4 ms). The only full collection left is the freeze's own,
  before the first deadline (35-60 ms).

Overrun policy: deadlines never queue up. When a tick ends after the next deadline, the next tick runs
at once (late); deadlines more than one period in the past are skipped and counted, never run in a burst.
Phase lock: the deadline grid is slewed so each tick starts `guard` after 99 % of the car's sensor frames
have arrived (sensor-synchronous control: a free-running phase adds up to one period of latency, and a
lock on the median misses the fresh sample on every other late frame).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from rollover.settings import bounded, check_fields

PR_SET_TIMERSLACK = 29
now_ns = time.monotonic_ns


def set_timer_slack(slack_ns: int = 1) -> bool:
    """Set the calling thread's timer slack (Linux prctl); False where not possible."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


@dataclass(frozen=True)
class RealtimeRequest:
    """What to ask of the kernel for the loop thread: SCHED_FIFO priority (0: none) and a CPU to pin to."""

    priority: int = field(default=0, metadata=bounded(0, 99, "", "SCHED_FIFO's priorities, 0: off"))
    cpu: int | None = field(default=None, metadata=bounded(0, 1023, "", "Linux's CPU numbers"))

    def __post_init__(self) -> None:
        check_fields(self, "loop.realtime")
        if not 0 <= self.priority <= 99:
            raise ValueError(f"realtime priority must be 0 (off) or 1..99, got {self.priority}")
        if self.cpu is not None and self.cpu < 0:
            raise ValueError(f"realtime cpu must be >= 0, got {self.cpu}")


def apply_realtime(request: RealtimeRequest) -> dict:
    """Apply the request to the calling thread where permitted; returns what was applied and what refused."""
    report: dict = {"timer_slack_ns": 1 if set_timer_slack(1) else None, "policy": "SCHED_OTHER",
                    "priority": 0, "cpu": None, "refused": []}
    if request.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(request.priority))
            report.update(policy="SCHED_FIFO", priority=request.priority)
        except (PermissionError, OSError, AttributeError) as exc:
            report["refused"].append(f"SCHED_FIFO {request.priority}: {exc}")
    if request.cpu is not None:
        try:
            os.sched_setaffinity(0, {request.cpu})
            report["cpu"] = request.cpu
        except (PermissionError, OSError, AttributeError) as exc:
            report["refused"].append(f"pin to CPU {request.cpu}: {exc}")
    return report


def restore_scheduling() -> None:
    """Return the calling thread to SCHED_OTHER on every CPU (after the loop)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (PermissionError, OSError, AttributeError):
        pass


def freeze_heap() -> None:
    """Collect once and move every object into the permanent generation (a full collection of the
    start-up heap took 30 ms here; afterwards collections only scan what the run allocates)."""
    gc.collect()
    gc.freeze()


class GcPacer:
    """The loop's garbage collection: automatic collection off while the loop runs, and an explicit one in
    the slack after each trace batch (generation 0; 1 every tenth; the oldest only after the run).

    After `freeze_heap` an automatic collection still starts whenever 700 container objects have been
    allocated, which is every few ticks, at any point of a tick, and waits for nothing: measured in
    bench/bench_loop.py (GcWatch) at 1 kHz, ~4 a second, mostly 20-100 us, up to 1.5 ms on a loaded
    machine. Paced, a collection runs only when the slack jobs find it fits before the next deadline.
    Reference cycles made during the run wait for the next batch's collection (the loop makes few: its
    per-tick garbage is freed by reference counting)."""

    def __init__(self, full_every: int = 10):
        self.full_every = full_every
        self.collections = 0
        self._was_enabled = False

    def start(self) -> None:
        self._was_enabled = gc.isenabled()
        gc.disable()

    def collect(self) -> None:
        self.collections += 1
        gc.collect(1 if self.collections % self.full_every == 0 else 0)

    def stop(self) -> None:
        if self._was_enabled:
            gc.enable()


class Deadlines:
    """The absolute deadline grid t0 + k * period (monotonic ns), with skip-on-overrun and phase slewing."""

    def __init__(self, period_ns: int, start_ns: int):
        if period_ns <= 0:
            raise ValueError(f"period must be > 0 ns, got {period_ns}")
        self.period_ns = int(period_ns)
        self.deadline_ns = int(start_ns)
        self.skipped = 0
        self.shifted_ns = 0

    def advance(self, now: int) -> int:
        """Move to the next deadline; skip (and count) every deadline more than one period in the past."""
        self.deadline_ns += self.period_ns
        behind = now - self.deadline_ns
        if behind >= self.period_ns:
            missed = behind // self.period_ns
            self.deadline_ns += missed * self.period_ns
            self.skipped += missed
            return int(missed)
        return 0

    def shift(self, delta_ns: int) -> None:
        """Slew the grid by delta_ns (phase lock)."""
        self.deadline_ns += int(delta_ns)
        self.shifted_ns += int(delta_ns)


def wait_until(deadline_ns: int, receiver, on_frame: Callable[[can.Message, int], None],
               spin_ns: int, clock: Callable[[], int] = now_ns) -> None:
    """Receive frames (stamped on arrival) until spin_ns before the deadline, then spin to it, still
    polling the bus so a frame that lands in the spin is stamped when it lands, not at the tick.
    `receiver.recv(timeout_s)` must keep its timeout (firmware_proto.busio.Receiver)."""
    recv = receiver.recv
    while (remaining := deadline_ns - clock() - spin_ns) > 0:
        msg = recv(remaining * 1e-9)
        if msg is not None:
            on_frame(msg, clock())
    while clock() < deadline_ns:
        msg = recv(0.0)
        if msg is not None:
            on_frame(msg, clock())


class PhaseLock:
    """Keeps the tick `guard_ns` after the arrival of the car's sensor frames, at the given quantile.

    Acquisition: after `acquire_samples` arrivals the grid jumps (later only, by less than a period) to
    put the `quantile` of the arrival phases `guard_ns` before the deadline. Tracking: a stochastic
    quantile estimate slews the grid by at most `step_ns` per sample (clock drift between car and rig).
    """

    def __init__(self, period_ns: int, guard_ns: int, quantile: float = 0.99, step_ns: int = 10_000,
                 acquire_samples: int = 50, reacquire_after: int = 25):
        if not 0 < quantile < 1 or guard_ns < 0 or step_ns < 0 or acquire_samples < 1:
            raise ValueError("phase lock needs 0 < quantile < 1, guard_ns >= 0, step_ns >= 0, acquire_samples >= 1")
        self.period_ns = int(period_ns)
        self.guard_ns = int(guard_ns)
        self.quantile = quantile
        self.step_ns = int(step_ns)
        self.acquire_samples = acquire_samples
        self.reacquire_after = reacquire_after
        self._samples: list[int] = []
        self._late_run = 0
        self.locked = False
        self.acquisitions = 0

    def _relative(self, arrival_ns: int, deadline_ns: int) -> int:
        """Arrival plus guard relative to the deadline, wrapped into [-period/2, period/2)."""
        half = self.period_ns // 2
        return (arrival_ns + self.guard_ns - deadline_ns + half) % self.period_ns - half

    def observe(self, arrival_ns: int, deadline_ns: int) -> int:
        """Record one sensor arrival against the tick's deadline; returns the grid shift to apply (ns)."""
        rel = self._relative(arrival_ns, deadline_ns)
        if not self.locked:
            self._samples.append(rel)
            if len(self._samples) < self.acquire_samples:
                return 0
            return self._jump()
        self._late_run = self._late_run + 1 if rel > 0 else 0
        if self.reacquire_after and self._late_run >= self.reacquire_after:
            self.locked, self._samples, self._late_run = False, [], 0
            return 0
        return round(self.step_ns * self.quantile) if rel > 0 else -round(self.step_ns * (1.0 - self.quantile))

    def _jump(self) -> int:
        """Shift (0 <= shift < period) that puts the arrival quantile guard_ns before the deadline."""
        q = int(np.quantile(np.asarray(self._samples), self.quantile))
        self._samples = []
        self.locked = True
        self.acquisitions += 1
        return q % self.period_ns



class SlackJobs:
    """Deferred work (log flushes, trace batches, Rerun sends) run in the slack after a tick's commands.

    Each job runs only if its estimated cost (a decaying maximum of its kind's run times) fits before
    `until_ns`; a job deferred longer than `max_defer_ns` runs anyway, so files stay current.
    """

    def __init__(self, max_defer_ns: int, clock: Callable[[], int] = now_ns):
        self.max_defer_ns = int(max_defer_ns)
        self.clock = clock
        self._queue: deque[tuple[str, Callable[[], None], int]] = deque()
        self.cost_ns: dict[str, int] = {}
        self.forced = 0
        self.ran = 0

    def __len__(self) -> int:
        return len(self._queue)

    def add(self, kind: str, job: Callable[[], None]) -> None:
        """Queue a job of a kind (jobs of one kind share a cost estimate)."""
        self._queue.append((kind, job, self.clock()))

    def run(self, until_ns: int) -> int:
        """Run queued jobs in order while they fit before until_ns; returns how many ran."""
        ran = 0
        while self._queue:
            kind, job, queued = self._queue[0]
            start = self.clock()
            fits = start + self.cost_ns.get(kind, 0) < until_ns
            overdue = start - queued > self.max_defer_ns
            if not (fits or overdue):
                break
            self._queue.popleft()
            job()
            took = self.clock() - start
            self.cost_ns[kind] = max(took, self.cost_ns.get(kind, 0) * 9 // 10)
            self.forced += not fits
            ran += 1
        self.ran += ran
        return ran

    def run_all(self) -> None:
        """Run everything left (at the end of a run)."""
        while self._queue:
            _, job, _ = self._queue.popleft()
            job()
