"""Receive-side checks per frame: CRC, counter, length, range and timeout, and per-frame validity.

In the spirit of opendbc's RX checks. One RxChecker serves one receiving node:

    rx = RxChecker(codec, receiver="RIG")        # tracks the frames the CAR sends
    result = rx.check(msg, t_s)                  # t_s: the receiver's monotonic clock
    if result.ok:
        use(result.decoded.values)               # never act on a frame that is not ok
    rx.valid("IMU_ACCEL", t_s)                   # fresh, in sequence, recent history clean

A frame is rejected (and counted) for an unknown or unexpected ID, a wrong length, a bad CRC,
an out-of-range value, a repeated counter (stuck or replayed) or a counter that jumps by more
than `max_delta_counter`. After a rejected jump the checker resynchronises on that frame, so the
next in-sequence frame is accepted. A frame is timed out when no accepted frame arrived for
`timeout_periods` of its DBC period; the first frame after a timeout is accepted whatever its
counter. A frame is valid when it has been seen, is not timed out, its latest frame was
accepted and fewer than `max_errors` net rejections are outstanding (each rejection adds one,
each accepted frame takes one off).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields

import can

from firmware_proto import e2e
from firmware_proto.codec import Codec, Decoded, Fault, FrameError


@dataclass(frozen=True)
class RxResult:
    """Outcome of checking one received frame."""

    name: str | None  # None for an unknown ID
    fault: Fault | None  # None when accepted
    detail: str
    decoded: Decoded | None  # only when accepted

    @property
    def ok(self) -> bool:
        """True if the frame was accepted and may be acted on."""
        return self.fault is None


@dataclass
class RxCounts:
    """Counts of accepted and rejected frames of one frame (or totals)."""

    accepted: int = 0
    bad_crc: int = 0
    wrong_length: int = 0
    out_of_range: int = 0
    counter_repeated: int = 0
    counter_jump: int = 0
    unknown_id: int = 0
    lost: int = 0  # frames skipped by accepted counter jumps (max_delta_counter > 1)
    timeouts: int = 0  # gaps longer than the timeout seen at the next frame

    @property
    def rejected(self) -> int:
        """All rejected frames."""
        return (self.bad_crc + self.wrong_length + self.out_of_range + self.counter_repeated
                + self.counter_jump + self.unknown_id)

    def add(self, other: RxCounts) -> None:
        """Add another count into this one."""
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


@dataclass(frozen=True)
class FrameStatus:
    """A snapshot of one frame's reception."""

    name: str
    valid: bool
    seen: bool
    timed_out: bool
    age_s: float | None  # since the latest accepted frame
    counts: RxCounts


class _Track:
    """Mutable reception state of one frame."""

    def __init__(self, timeout_s: float | None):
        self.timeout_s = timeout_s
        self.counts = RxCounts()
        self.last_counter: int | None = None
        self.last_ok_s: float | None = None
        self.last_ok = False
        self.errors = 0
        self.latest: Decoded | None = None

    def timed_out(self, t_s: float) -> bool:
        return self.timeout_s is not None and (self.last_ok_s is None or t_s - self.last_ok_s > self.timeout_s)


_FAULT_FIELD = {
    Fault.BAD_CRC: "bad_crc",
    Fault.WRONG_LENGTH: "wrong_length",
    Fault.OUT_OF_RANGE: "out_of_range",
    Fault.COUNTER_REPEATED: "counter_repeated",
    Fault.COUNTER_JUMP: "counter_jump",
    Fault.UNKNOWN_ID: "unknown_id",
}


class RxChecker:
    """Per-frame integrity and freshness tracker for the frames one node receives."""

    def __init__(self, codec: Codec, receiver: str | None = None, frames: Iterable[str] | None = None, *,
                 timeout_periods: float = 10.0, timeouts_s: Mapping[str, float] | None = None,
                 max_delta_counter: int = 1, max_errors: int = 5, rate_scale: float = 1.0):
        """Track `frames`, or all frames not sent by `receiver`; timeouts_s overrides per frame."""
        if not 1 <= max_delta_counter < e2e.COUNTER_MODULO:
            raise ValueError(f"max_delta_counter must be 1..15, got {max_delta_counter}")
        if timeout_periods <= 0 or rate_scale <= 0 or max_errors < 1:
            raise ValueError("timeout_periods and rate_scale must be > 0 and max_errors >= 1")
        self.codec = codec
        names = list(frames) if frames is not None else [s.name for s in codec.specs if s.sender != receiver]
        overrides = dict(timeouts_s or {})
        unknown = [n for n in overrides if n not in names]
        if unknown:
            raise ValueError(f"timeouts_s names frames not tracked: {unknown}; tracked: {names}")
        self.max_delta_counter = max_delta_counter
        self.max_errors = max_errors
        self._tracks: dict[str, _Track] = {}
        for name in names:
            period = codec.spec(name).period_s
            default = None if period is None else timeout_periods * period / rate_scale
            self._tracks[name] = _Track(overrides.get(name, default))
        self._unknown = RxCounts()

    @property
    def frames(self) -> tuple[str, ...]:
        """Names of the tracked frames."""
        return tuple(self._tracks)

    def timeout_s(self, name: str) -> float | None:
        """Timeout of a tracked frame (None: an event frame, never times out)."""
        return self._track(name).timeout_s

    def check(self, msg: can.Message, t_s: float) -> RxResult:
        """Check one received frame at receiver time t_s, update the tracking, say whether to use it."""
        try:
            decoded = self.codec.decode(msg)
        except FrameError as exc:
            track = self._tracks.get(exc.frame) if exc.frame is not None else None
            if exc.frame is not None and track is None:
                return self._unknown_frame(exc.frame, f"{exc.frame} is not received by this node")
            if track is None:
                self._unknown.unknown_id += 1
                return RxResult(None, exc.fault, str(exc), None)
            return self._reject(exc.frame, track, exc.fault, str(exc))
        track = self._tracks.get(decoded.name)
        if track is None:
            return self._unknown_frame(decoded.name, f"{decoded.name} is not received by this node")
        if track.last_ok_s is not None and track.timed_out(t_s):
            track.counts.timeouts += 1
            track.last_counter = None
        if track.last_counter is not None:
            delta = e2e.counter_delta(track.last_counter, decoded.counter)
            if delta == 0:
                return self._reject(decoded.name, track, Fault.COUNTER_REPEATED,
                                    f"{decoded.name}: counter {decoded.counter} repeated")
            if delta > self.max_delta_counter:
                track.last_counter = decoded.counter
                return self._reject(decoded.name, track, Fault.COUNTER_JUMP,
                                    f"{decoded.name}: counter jumped by {delta} to {decoded.counter}, "
                                    f"expected at most {self.max_delta_counter}")
            track.counts.lost += delta - 1
        track.last_counter = decoded.counter
        track.last_ok_s = t_s
        track.last_ok = True
        track.errors = max(0, track.errors - 1)
        track.latest = decoded
        track.counts.accepted += 1
        return RxResult(decoded.name, None, "", decoded)

    def _reject(self, name: str, track: _Track, fault: Fault, detail: str) -> RxResult:
        """Count a rejected frame of a tracked frame."""
        field = _FAULT_FIELD[fault]
        setattr(track.counts, field, getattr(track.counts, field) + 1)
        track.errors = min(track.errors + 1, self.max_errors)
        track.last_ok = False
        return RxResult(name, fault, detail, None)

    def _unknown_frame(self, name: str, detail: str) -> RxResult:
        """Count a frame of the DBC that this node does not receive (another node masquerading)."""
        self._unknown.unknown_id += 1
        return RxResult(name, Fault.UNKNOWN_ID, detail, None)

    def _track(self, name: str) -> _Track:
        try:
            return self._tracks[name]
        except KeyError:
            raise KeyError(f"frame {name!r} is not tracked; tracked: {list(self._tracks)}") from None

    def valid(self, name: str, t_s: float) -> bool:
        """True if the frame is fresh, its latest frame was accepted and its recent history is clean."""
        track = self._track(name)
        return (track.latest is not None and track.last_ok and track.errors < self.max_errors
                and not track.timed_out(t_s))

    def timed_out(self, name: str, t_s: float) -> bool:
        """True if no frame `name` was accepted within its timeout before t_s (or ever)."""
        return self._track(name).timed_out(t_s)

    def latest(self, name: str) -> Decoded | None:
        """The latest accepted frame `name`, however old."""
        return self._track(name).latest

    def fresh(self, name: str, t_s: float) -> Decoded | None:
        """The latest accepted frame `name` if the frame is valid at t_s, else None."""
        return self._track(name).latest if self.valid(name, t_s) else None

    def status(self, name: str, t_s: float) -> FrameStatus:
        """Snapshot of a frame's reception at t_s."""
        track = self._track(name)
        age = None if track.last_ok_s is None else t_s - track.last_ok_s
        counts = RxCounts(**{f.name: getattr(track.counts, f.name) for f in fields(RxCounts)})
        return FrameStatus(name, self.valid(name, t_s), track.latest is not None, track.timed_out(t_s), age, counts)

    def totals(self) -> RxCounts:
        """Counts summed over all tracked frames plus frames with unknown or unexpected IDs."""
        total = RxCounts()
        for track in self._tracks.values():
            total.add(track.counts)
        total.add(self._unknown)
        return total
