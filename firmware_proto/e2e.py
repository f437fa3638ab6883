"""Frame protection in the manner of AUTOSAR E2E profile 2: CRC-8 in byte 0, 4-bit counter in byte 1.

The CRC is AUTOSAR's CRC-8 (polynomial 0x2F, init and final XOR 0xFF) over payload bytes
1..DLC-1 followed by the frame's 8-bit data ID (the DBC attribute `E2EDataID`), computed by
`cantools.autosar.end_to_end`. Unlike profile 2 proper, each frame has one data ID rather than
a list indexed by the counter. The counter occupies the low nibble of byte 1; it is packed by
cantools like any other signal (signal `counter` in the DBC), this module only reads it. Because
the data ID is the CRC's last input and the CRC-8 byte table is a permutation, the same bytes under
two data IDs always have two different CRCs: a frame of one ID never passes as another.

The receive side is defined here once: `counter_status` gives each intact frame a check status in
the spirit of profile 2/22 (OK, OKSOMELOST, REPEATED, WRONGSEQUENCE; ERROR for a failed integrity
check, NONEWDATA for silence), and `Supervision` is the E2E supervision state machine (NODATA,
INIT, VALID, INVALID) over a window of those statuses. rx_check.RxChecker runs them per frame for
the rig and the car firmware; validation.decode runs a compiled twin over logs (a differential test
ties the two). `crc8_table` builds the CRC from its published parameters for vectorised use.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from cantools.autosar.end_to_end import compute_profile2_crc

from rollover.settings import require

COUNTER_MODULO = 16
CRC_BYTE = 0
COUNTER_BYTE = 1
MIN_LENGTH = 2


def crc(payload: bytes, data_id: int) -> int:
    """CRC-8 of payload bytes 1.. and the data ID (byte 0 is ignored: that is where the CRC goes)."""
    if len(payload) < MIN_LENGTH:
        raise ValueError(f"E2E needs a payload of at least {MIN_LENGTH} bytes, got {len(payload)}")
    if not 0 <= data_id <= 0xFF:
        raise ValueError(f"E2E data ID must be 0..255, got {data_id}")
    value = compute_profile2_crc(bytes(payload), data_id)
    assert value is not None  # only None for short payloads, excluded above
    return value


def apply_crc(payload: bytes, data_id: int) -> bytes:
    """The payload with its CRC written into byte 0."""
    out = bytearray(payload)
    out[CRC_BYTE] = crc(payload, data_id)
    return bytes(out)


def crc_ok(payload: bytes, data_id: int) -> bool:
    """True if byte 0 holds the CRC of the rest of the payload and the data ID."""
    return len(payload) >= MIN_LENGTH and payload[CRC_BYTE] == crc(payload, data_id)


def counter(payload: bytes) -> int:
    """The 4-bit rolling counter of a protected payload."""
    return payload[COUNTER_BYTE] & 0x0F


def next_counter(value: int) -> int:
    """The counter that follows `value`."""
    return (value + 1) % COUNTER_MODULO


def counter_delta(previous: int, current: int) -> int:
    """Frames advanced from `previous` to `current`, modulo 16 (0 = repeated, 1 = in sequence)."""
    return (current - previous) % COUNTER_MODULO


# ---- the receive side: per-frame check status and the supervision state machine --------------------------
#
# One definition, used by rx_check.RxChecker (rig and car firmware) and, compiled, by validation.decode
# (the log decoder; a differential test ties the two). The integer codes below are that contract.

CRC8_POLY = 0x2F  # CRC-8/AUTOSAR (AUTOSAR SWS CRC Library, "CRC8H2F"): not reflected
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF


def crc8_table(poly: int = CRC8_POLY) -> tuple[int, ...]:
    """The 256-entry byte table of a non-reflected CRC-8 (register in, register out), from its polynomial."""
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


class Status(enum.IntEnum):
    """Check status of one received frame, in the spirit of AUTOSAR E2E profile 2/22 (E2E_PCheckStatusType)."""

    OK = 0  # integrity good, counter in sequence (delta 1), or the first frame this receiver ever saw
    OKSOMELOST = 1  # integrity good, 1 < delta <= max_delta_counter: frames lost in between, data new
    REPEATED = 2  # integrity good, delta 0: the same counter again; never new data (also after a timeout)
    WRONGSEQUENCE = 3  # integrity good, delta > max_delta_counter (a jump, reordering, a new sender)
    NONEWDATA = 4  # no frame within the timeout (reported by RxChecker.status, never by a frame)
    ERROR = 5  # wrong length, CRC or a value out of its DBC range


class SMState(enum.IntEnum):
    """State of the E2E supervision state machine of one frame (AUTOSAR E2E_SMStateType)."""

    NODATA = 0  # nothing usable yet, or reset by a timeout
    INIT = 1  # data arriving, not yet min_ok_init good statuses
    VALID = 2  # data may be used
    INVALID = 3  # too many errors in the window


NEW_DATA = (Status.OK, Status.OKSOMELOST)  # the statuses whose data is new
ERRORS = (Status.ERROR, Status.REPEATED, Status.WRONGSEQUENCE)  # what the window counts as errors
NO_REFERENCE = -1  # counter reference of a receiver that has seen no frame


def counter_status(reference: int, counter: int, max_delta_counter: int) -> Status:
    """Status of a frame whose integrity is good, from its counter and the previous one (NO_REFERENCE: none)."""
    if reference == NO_REFERENCE:
        return Status.OK
    delta = counter_delta(reference, counter)
    if delta == 0:
        return Status.REPEATED
    if delta == 1:
        return Status.OK
    return Status.OKSOMELOST if delta <= max_delta_counter else Status.WRONGSEQUENCE


@dataclass(frozen=True)
class SupervisionConfig:
    """Counter tolerance and the state machine's window: MinOk and MaxError counts per state (AUTOSAR E2E_SMConfigType).

    Stricter than AUTOSAR, whose window counts only ERROR as an error: here REPEATED and WRONGSEQUENCE count too,
    so a stuck or replaying sender drives the machine INVALID rather than merely going unused.
    """

    max_delta_counter: int = 1  # largest counter step still new data (OKSOMELOST above 1)
    window_size: int = 20  # statuses remembered (20 ms of BRAKE_CMD at 1 kHz)
    min_ok_init: int = 2  # INIT -> VALID needs this many new-data statuses ...
    max_error_init: int = 0  # ... and at most this many errors; more errors -> INVALID
    max_error_valid: int = 4  # VALID -> INVALID above this many errors in the window (the error budget)
    min_ok_invalid: int = 10  # INVALID -> VALID needs this many new-data statuses ...
    max_error_invalid: int = 1  # ... and at most this many errors in the window

    def __post_init__(self):
        w = self.window_size
        require(isinstance(w, int) and 2 <= w <= 100, "window_size", "2..100 frames", w)
        require(1 <= self.max_delta_counter <= 7, "max_delta_counter",
                "1..7 (beyond half the 4-bit range a jump is as likely a replay as lost frames)",
                self.max_delta_counter)
        require(0 <= self.max_error_valid < w / 2, "max_error_valid", f"0..{(w - 1) // 2} (under half the window "
                f"of {w}: a sender alternating two frames makes every other status an error)", self.max_error_valid)
        require(0 <= self.max_error_init <= self.max_error_valid, "max_error_init",
                f"0..max_error_valid = {self.max_error_valid}", self.max_error_init)
        require(0 <= self.max_error_invalid <= self.max_error_valid, "max_error_invalid",
                f"0..max_error_valid = {self.max_error_valid}", self.max_error_invalid)
        require(1 <= self.min_ok_init <= w, "min_ok_init", f"1..window_size = {w}", self.min_ok_init)
        require(1 <= self.min_ok_invalid <= w, "min_ok_invalid", f"1..window_size = {w}", self.min_ok_invalid)


class Supervision:
    """The E2E supervision state machine of one frame over a window of its latest check statuses.

    NODATA -> INIT on a frame whose status is new data or WRONGSEQUENCE (that status is not counted: it only
    establishes the counter reference); INIT -> VALID at min_ok_init new-data statuses with at most
    max_error_init errors, INIT -> INVALID above max_error_init errors; VALID -> INVALID above max_error_valid
    errors; INVALID -> VALID at min_ok_invalid new-data statuses with at most max_error_invalid errors.
    `reset()` (a timeout) returns to NODATA with an empty window.
    """

    def __init__(self, config: SupervisionConfig = SupervisionConfig()):
        self.config = config
        self._window = [-1] * config.window_size
        self.reset()

    def reset(self) -> None:
        self.state = SMState.NODATA
        self._window[:] = [-1] * self.config.window_size
        self._top = 0
        self.ok_count = 0
        self.error_count = 0

    def add(self, status: Status) -> SMState:
        """Feed one frame's status; returns the new state."""
        c = self.config
        if self.state == SMState.NODATA:
            if status in NEW_DATA or status == Status.WRONGSEQUENCE:
                self.state = SMState.INIT
            return self.state
        old = self._window[self._top]
        if old in (Status.OK, Status.OKSOMELOST):
            self.ok_count -= 1
        elif old in (Status.ERROR, Status.REPEATED, Status.WRONGSEQUENCE):
            self.error_count -= 1
        self._window[self._top] = int(status)
        self._top = (self._top + 1) % c.window_size
        if status in NEW_DATA:
            self.ok_count += 1
        elif status in ERRORS:
            self.error_count += 1
        if self.state == SMState.INIT:
            if self.error_count > c.max_error_init:
                self.state = SMState.INVALID
            elif self.ok_count >= c.min_ok_init:
                self.state = SMState.VALID
        elif self.state == SMState.VALID:
            if self.error_count > c.max_error_valid:
                self.state = SMState.INVALID
        elif self.ok_count >= c.min_ok_invalid and self.error_count <= c.max_error_invalid:
            self.state = SMState.VALID
        return self.state


# ---- freshness: the car's challenge, echoed by every BRAKE_CMD ------------------------------------------------
#
# A 4-bit counter and a CRC cannot tell a live sender from a recording of one: a replayed cycle of 16 recorded
# frames is byte for byte a live sender. Freshness therefore comes from the receiver: the car sends a challenge
# (IMU_ACCEL.challenge, every 1 ms), draws a new one every challenge period, and takes a frame carrying
# CHALLENGE_SIGNAL (BRAKE_CMD) as new data only if it echoes the current challenge or the one before it (the
# frames in flight when it changed; such a frame is fresh for the watchdog only as of the moment its challenge was
# superseded, so a replay holds the brakes at most watchdog + one period). A recording made before the live
# sender stopped echoes challenges that the
# car has retired; the car never redraws one of its last CHALLENGE_HISTORY, so a recording spanning less than
# that never matches again (docs/safety.md, Freshness). C twin: car_fw.c (challenge_issue), tied by the
# differential test.

CHALLENGE_SIGNAL = "challenge"  # the DBC signal of the challenge in IMU_ACCEL and its echo in BRAKE_CMD
CHALLENGE_NONE = 0  # never issued: what the rig echoes before it has heard a challenge
CHALLENGE_VALUES = 255  # challenges are 1..255
CHALLENGE_HISTORY = 64  # a new challenge is never one of the previous 64 issued


class Challenge:
    """The car's freshness challenge: current and previous value, and the history a new draw avoids.

    `draw` returns a random integer 1..65535 (the session token's source: os.urandom on the host, a hardware
    RNG on a board, a seeded PRNG only in tests). A new challenge is the (draw mod free)-th value of 1..255
    not among the last CHALLENGE_HISTORY issued: uniform over the free values (bias under 0.3 %), no retry
    loop, and never a recently retired value.
    """

    def __init__(self, draw, t_s: float = 0.0):
        self._draw = draw
        self._ring = [CHALLENGE_NONE] * CHALLENGE_HISTORY
        self._used = [False] * (CHALLENGE_VALUES + 1)
        self._count = 0
        self._top = 0
        self.current = CHALLENGE_NONE
        self.issued_s = t_s  # when the current challenge was issued (the previous one stopped being current)
        self.issue(t_s)
        self.previous = self.current

    def issue(self, t_s: float = 0.0) -> int:
        """Draw and return the next challenge at time t_s; the current one becomes the previous one."""
        free = CHALLENGE_VALUES - self._count
        k = self._draw() % free
        value = 0
        for v in range(1, CHALLENGE_VALUES + 1):
            if not self._used[v]:
                if k == 0:
                    value = v
                    break
                k -= 1
        if self._count == CHALLENGE_HISTORY:
            self._used[self._ring[self._top]] = False
        else:
            self._count += 1
        self._ring[self._top] = value
        self._used[value] = True
        self._top = (self._top + 1) % CHALLENGE_HISTORY
        self.previous, self.current = self.current, value
        self.issued_s = t_s
        return value

    def accepts(self, echo: int) -> bool:
        """True if `echo` is the current challenge or the previous one."""
        return echo == self.current or echo == self.previous

    def fresh_as_of(self, echo: int, t_s: float) -> float:
        """How fresh an accepted frame received at t_s with this echo is, for the watchdog: t_s if it echoes the
        current challenge; if it echoes only the previous one, no later than when that one stopped being
        current (issued_s). A frame can so never be fresher than the moment its challenge was superseded: the
        newest challenge any recording holds is superseded at most one period after the live sender stops,
        which bounds a replay's hold on the brakes to watchdog + one period (docs/safety.md, Freshness)."""
        return t_s if echo == self.current else min(t_s, self.issued_s)
