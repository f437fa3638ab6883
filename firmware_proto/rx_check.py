"""Receive-side checks per frame: integrity, E2E check status, supervision state, timeout, gaps.

One RxChecker serves one receiving node (the rig, or the car's firmware):

    rx = RxChecker(codec, receiver="RIG")        # tracks the frames the CAR sends
    result = rx.check(msg, t_s)                  # t_s: the receiver's monotonic clock
    if result.ok:                                # new, valid data: the only thing to act on or feed a watchdog
        use(result.decoded.values)
    rx.valid("IMU_ACCEL", t_s)                   # supervision VALID and new data within the timeout

Each frame goes through the machine defined once in firmware_proto.e2e: the codec's integrity
checks (ID, length, CRC over the payload and the frame's data ID, DBC ranges) give ERROR, else the
counter against the previous one gives OK, OKSOMELOST (1 < delta <= max_delta_counter), REPEATED
(delta 0) or WRONGSEQUENCE (a larger delta; the reference moves to that counter). A cyclic frame's
status feeds its supervision state machine (NODATA, INIT, VALID, INVALID over a window of statuses);
the frame is new valid data (`result.ok`) only when its status is OK or OKSOMELOST and the machine is
VALID after it. No new valid data for a frame's timeout (`timeout_periods` DBC periods, stretched by
1 / rate_scale) makes it not valid (the watchdog's and "car lost"'s input); silence (no frame of
the ID at all) for the timeout resets the machine to NODATA at the next frame, keeping the counter
reference: a repeated counter is never new data, however long the silence before it, and a sender
that keeps sending bad frames stays INVALID until its window is clean. An event frame (no DBC
period, RIG_COMMAND) has no timeout and no window: it is ok unless ERROR or REPEATED, and the
receiver's own rules (the car's session token) decide what it may do. A frame given a freshness check
(`freshness`: the car's e2e.Challenge for BRAKE_CMD) whose echoed challenge the receiver no longer
accepts is not intact: status ERROR, fault STALE_CHALLENGE, whatever its counter; one echoing only the previous
challenge feeds the watchdog as of the moment that challenge was superseded (e2e.Challenge.fresh_as_of). Every interval between two
new valid frames of a cyclic frame longer than GAP_PERIODS periods is recorded as a gap (start, length).
validation.decode runs the same machine, compiled, over whole logs.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace

import can

from firmware_proto import e2e
from firmware_proto.codec import Codec, Decoded, Fault, FrameError
from firmware_proto.e2e import SMState, Status, Supervision, SupervisionConfig

GAP_PERIODS = 3.0  # an interval between new valid frames longer than this many periods is a gap
MAX_GAPS = 4096  # gaps kept per frame (the count goes on)


@dataclass(frozen=True)
class RxResult:
    """Outcome of checking one received frame."""

    name: str | None  # None for an unknown ID
    fault: Fault | None  # None when the frame is new valid data
    detail: str
    decoded: Decoded | None  # only when ok (new valid data)
    status: Status = Status.ERROR
    state: SMState = SMState.NODATA  # supervision state after this frame (cyclic frames)
    intact: Decoded | None = None  # the frame's content whenever its integrity was good (status not ERROR)

    @property
    def ok(self) -> bool:
        """True if the frame is new valid data and may be acted on."""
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
    stale_challenge: int = 0  # intact but echoing a retired challenge (status ERROR)
    not_valid: int = 0  # good status but supervision not VALID (starting up, or recovering from errors)
    lost: int = 0  # frames skipped by tolerated counter jumps (OKSOMELOST)
    timeouts: int = 0  # supervision resets after no new valid data for the timeout
    gaps: int = 0  # intervals between new valid frames longer than GAP_PERIODS periods

    REJECTIONS = ("bad_crc", "wrong_length", "out_of_range", "counter_repeated", "counter_jump", "unknown_id",
                  "stale_challenge")

    @property
    def rejected(self) -> int:
        """All frames rejected for a fault (not_valid ones are intact and in sequence: counted apart)."""
        return sum(getattr(self, name) for name in self.REJECTIONS)

    def add(self, other: RxCounts) -> None:
        """Add another count into this one."""
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


@dataclass(frozen=True)
class Gap:
    """An interval without new valid data of one frame."""

    start_s: float  # the last new valid frame before it
    length_s: float


@dataclass(frozen=True)
class FrameStatus:
    """A snapshot of one frame's reception."""

    name: str
    valid: bool
    seen: bool
    timed_out: bool
    age_s: float | None  # since the latest new valid frame
    counts: RxCounts
    state: SMState = SMState.NODATA
    status: Status = Status.NONEWDATA  # the latest frame's, NONEWDATA when timed out or none yet
    gaps: tuple[Gap, ...] = field(default=())


class _Track:
    """Mutable reception state of one frame."""

    def __init__(self, timeout_s: float | None, period_s: float | None, supervision: SupervisionConfig):
        self.timeout_s = timeout_s
        self.gap_s = None if period_s is None else GAP_PERIODS * period_s
        self.counts = RxCounts()
        self.sm = Supervision(supervision) if timeout_s is not None else None
        self.reference = e2e.NO_REFERENCE
        self.last_ok_s: float | None = None
        self.fresh_s: float | None = None  # the watchdog's time of the latest new valid data (e2e.Challenge.fresh_as_of)
        self.last_frame_s: float | None = None  # the latest frame of this ID, whatever its status
        self.last_status = Status.NONEWDATA
        self.latest: Decoded | None = None
        self.gaps: list[Gap] = []

    def timed_out(self, t_s: float) -> bool:
        return self.timeout_s is not None and (self.fresh_s is None or t_s - self.fresh_s > self.timeout_s)


_FAULT_FIELD = {
    Fault.BAD_CRC: "bad_crc",
    Fault.WRONG_LENGTH: "wrong_length",
    Fault.OUT_OF_RANGE: "out_of_range",
    Fault.COUNTER_REPEATED: "counter_repeated",
    Fault.COUNTER_JUMP: "counter_jump",
    Fault.UNKNOWN_ID: "unknown_id",
    Fault.NOT_VALID: "not_valid",
    Fault.STALE_CHALLENGE: "stale_challenge",
}


class RxChecker:
    """Per-frame integrity, sequence and freshness tracker for the frames one node receives."""

    def __init__(self, codec: Codec, receiver: str | None = None, frames: Iterable[str] | None = None, *,
                 timeout_periods: float = 10.0, timeouts_s: Mapping[str, float] | None = None,
                 max_delta_counter: int | None = None, supervision: SupervisionConfig | None = None,
                 rate_scale: float = 1.0, freshness: Mapping[str, e2e.Challenge] | None = None):
        """Track `frames`, or all frames not sent by `receiver`; timeouts_s overrides per frame; `freshness`
        gives frames (with an e2e.CHALLENGE_SIGNAL) the challenge their echo must match.

        `max_delta_counter`, when given, overrides the one in `supervision` (default SupervisionConfig()).
        """
        sup = supervision if supervision is not None else SupervisionConfig()
        if max_delta_counter is not None and max_delta_counter != sup.max_delta_counter:
            sup = replace(sup, max_delta_counter=max_delta_counter)
        if not (timeout_periods > 0 and rate_scale > 0):
            raise ValueError(f"timeout_periods and rate_scale must be > 0, got {timeout_periods!r}, {rate_scale!r}")
        self.codec = codec
        self.supervision = sup
        self.max_delta_counter = sup.max_delta_counter
        names = list(frames) if frames is not None else [s.name for s in codec.specs if s.sender != receiver]
        overrides = dict(timeouts_s or {})
        unknown = [n for n in overrides if n not in names]
        if unknown:
            raise ValueError(f"timeouts_s names frames not tracked: {unknown}; tracked: {names}")
        self._tracks: dict[str, _Track] = {}
        for name in names:
            period = codec.spec(name).period_s
            scaled = None if period is None else period / rate_scale
            default = None if scaled is None else timeout_periods * scaled
            self._tracks[name] = _Track(overrides.get(name, default) if scaled is not None else None, scaled, sup)
        self._unknown = RxCounts()
        self.freshness = dict(freshness or {})
        for name in self.freshness:
            if e2e.CHALLENGE_SIGNAL not in codec.spec(name).signals or name not in self._tracks:
                raise ValueError(f"freshness: {name} is not a tracked frame with a {e2e.CHALLENGE_SIGNAL} signal")

    @property
    def frames(self) -> tuple[str, ...]:
        """Names of the tracked frames."""
        return tuple(self._tracks)

    def timeout_s(self, name: str) -> float | None:
        """Timeout of a tracked frame (None: an event frame, never times out)."""
        return self._track(name).timeout_s

    def check(self, msg: can.Message, t_s: float) -> RxResult:
        """Check one received frame at receiver time t_s, update the tracking, say whether it is new valid data."""
        try:
            decoded = self.codec.decode(msg)
        except FrameError as exc:
            track = self._tracks.get(exc.frame) if exc.frame is not None else None
            if exc.frame is not None and track is None:
                return self._unknown_frame(exc.frame, f"{exc.frame} is not received by this node")
            if track is None:
                self._unknown.unknown_id += 1
                return RxResult(None, exc.fault, str(exc), None)
            self._expire(track, t_s)
            return self._reject(exc.frame, track, exc.fault, str(exc), Status.ERROR, None, t_s)
        track = self._tracks.get(decoded.name)
        if track is None:
            return self._unknown_frame(decoded.name, f"{decoded.name} is not received by this node")
        self._expire(track, t_s)
        challenge = self.freshness.get(decoded.name)
        fresh_s = t_s  # the watchdog's time of this frame: its reception, or when its challenge was superseded
        if challenge is not None and challenge.accepts(int(decoded.values[e2e.CHALLENGE_SIGNAL])):
            fresh_s = challenge.fresh_as_of(int(decoded.values[e2e.CHALLENGE_SIGNAL]), t_s)
        elif challenge is not None:
            return self._reject(decoded.name, track, Fault.STALE_CHALLENGE,
                                f"{decoded.name}: challenge {int(decoded.values[e2e.CHALLENGE_SIGNAL])} is neither "
                                f"the current {challenge.current} nor the previous {challenge.previous}",
                                Status.ERROR, None, t_s)
        status = e2e.counter_status(track.reference, decoded.counter, self.max_delta_counter)
        previous = track.reference
        if status != Status.REPEATED:
            track.reference = decoded.counter
        if status == Status.REPEATED:
            return self._reject(decoded.name, track, Fault.COUNTER_REPEATED,
                                f"{decoded.name}: counter {decoded.counter} repeated", status, decoded, t_s)
        if status == Status.WRONGSEQUENCE and track.sm is not None:
            return self._reject(decoded.name, track, Fault.COUNTER_JUMP,
                                f"{decoded.name}: counter jumped by {e2e.counter_delta(previous, decoded.counter)} "
                                f"to {decoded.counter}, expected at most {self.max_delta_counter}", status, decoded, t_s)
        if track.sm is not None:
            state = self._supervise(track, status, t_s)
            if state != SMState.VALID:
                track.last_status = status
                track.counts.not_valid += 1
                return RxResult(decoded.name, Fault.NOT_VALID, f"{decoded.name}: supervision {state.name}, not "
                                f"VALID", None, status, state, decoded)
            if status == Status.OKSOMELOST:
                track.counts.lost += e2e.counter_delta(previous, decoded.counter) - 1
            if track.last_ok_s is not None and t_s - track.last_ok_s > track.gap_s:
                track.counts.gaps += 1
                if len(track.gaps) < MAX_GAPS:
                    track.gaps.append(Gap(track.last_ok_s, t_s - track.last_ok_s))
        else:
            state = SMState.VALID
            if status == Status.OKSOMELOST:
                track.counts.lost += e2e.counter_delta(previous, decoded.counter) - 1
        track.last_status = status
        track.last_ok_s = t_s
        track.fresh_s = fresh_s
        track.latest = decoded
        track.counts.accepted += 1
        return RxResult(decoded.name, None, "", decoded, status, state, decoded)

    @staticmethod
    def _supervise(track: _Track, status: Status, t_s: float) -> SMState:
        """Feed a status to the frame's supervision (event frames have none: always VALID)."""
        return track.sm.add(status) if track.sm is not None else SMState.VALID

    @staticmethod
    def _expire(track: _Track, t_s: float) -> None:
        """A cyclic frame silent (no frame of its ID at all) for its timeout goes back to NODATA, keeping its
        counter reference; then notes this frame's time."""
        sm = track.sm
        if sm is not None and sm.state != SMState.NODATA and track.last_frame_s is not None \
                and t_s - track.last_frame_s > track.timeout_s:
            sm.reset()
            track.counts.timeouts += 1
        track.last_frame_s = t_s

    def _reject(self, name: str, track: _Track, fault: Fault, detail: str, status: Status,
                intact: Decoded | None, t_s: float) -> RxResult:
        """Count a rejected frame of a tracked frame and feed its status to the supervision."""
        field_name = _FAULT_FIELD[fault]
        setattr(track.counts, field_name, getattr(track.counts, field_name) + 1)
        state = self._supervise(track, status, t_s)
        track.last_status = status
        return RxResult(name, fault, detail, None, status, state, intact)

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
        """Cyclic frame: supervision VALID and new valid data within the timeout. Event frame: latest one ok."""
        track = self._track(name)
        if track.sm is None:
            return track.latest is not None and track.last_status not in (Status.ERROR, Status.REPEATED)
        return track.sm.state == SMState.VALID and not track.timed_out(t_s)

    def timed_out(self, name: str, t_s: float) -> bool:
        """True if no new valid frame `name` arrived within its timeout before t_s (or ever)."""
        return self._track(name).timed_out(t_s)

    def latest(self, name: str) -> Decoded | None:
        """The latest new valid frame `name`, however old."""
        return self._track(name).latest

    def fresh(self, name: str, t_s: float) -> Decoded | None:
        """The latest new valid frame `name` if the frame is valid at t_s, else None."""
        return self._track(name).latest if self.valid(name, t_s) else None

    def state(self, name: str) -> SMState:
        """Supervision state of a cyclic frame (VALID for an event frame)."""
        sm = self._track(name).sm
        return sm.state if sm is not None else SMState.VALID

    def status(self, name: str, t_s: float) -> FrameStatus:
        """Snapshot of a frame's reception at t_s."""
        track = self._track(name)
        age = None if track.last_ok_s is None else t_s - track.last_ok_s
        counts = RxCounts(**{f.name: getattr(track.counts, f.name) for f in fields(RxCounts)})
        timed_out = track.timed_out(t_s)
        last = Status.NONEWDATA if timed_out and track.sm is not None else track.last_status
        return FrameStatus(name, self.valid(name, t_s), track.latest is not None, timed_out, age, counts,
                           self.state(name), last, tuple(track.gaps))

    def totals(self) -> RxCounts:
        """Counts summed over all tracked frames plus frames with unknown or unexpected IDs."""
        total = RxCounts()
        for track in self._tracks.values():
            total.add(track.counts)
        total.add(self._unknown)
        return total
