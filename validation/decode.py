"""Vectorised DBC decoding of a whole log, with the E2E checks the rig's receiver applies.

    decoder = LogDecoder(firmware_proto.database())
    decoded = decoder.decode(read_log("frames.log"))
    gyro = decoded["IMU_GYRO"]              # DecodedFrames: t_s, values["gyro_x_radps"], counter
    gyro.dropped                            # {"bad_crc": 3, "counter_repeated": 1, ...}

Each message's signals are extracted from the (N, 8) payload array viewed as one 64-bit word per
frame (little- or big-endian as the signal's byte order says), masked, sign-extended and scaled,
all from the cantools signal definitions. The checks mirror firmware_proto.rx_check.RxChecker:
a frame is dropped for a wrong length, a bad CRC (AUTOSAR CRC-8 over bytes 1..DLC-1 and the
frame's E2EDataID, via a byte table taken from the CRC library cantools uses), an out-of-range
value, a repeated counter or a counter jump beyond `max_delta_counter`; after a jump the check
resynchronises on that frame, and after a gap longer than the frame's timeout any counter is
accepted. Every drop is counted by reason.

Freshness: the car's challenge (firmware_proto.e2e.Challenge) rides in a frame the car sends (IMU_ACCEL,
signal e2e.CHALLENGE_SIGNAL) and every frame the rig sends with that signal (BRAKE_CMD) must echo the
newest challenge the log shows accepted before it, or the one that challenge replaced (the car's own rule:
its current or previous one). A BRAKE_CMD echoing anything else (a replayed or buffered frame, or one sent
before any challenge was heard) is dropped as `stale_challenge`, status ERROR, as the car does; a log
without the challenge frame leaves no BRAKE_CMD verifiable.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import rollover.numba_cache  # noqa: F401  (before numba: keys NUMBA_CACHE_DIR by the sources)
import numba
import numpy as np
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

from firmware_proto import e2e
from firmware_proto.codec import Codec, Fault
from firmware_proto.e2e import SMState, Status, SupervisionConfig
from firmware_proto.rx_check import GAP_PERIODS, Gap

from .logs import CanLog

DROP_REASONS = (Fault.WRONG_LENGTH.value, Fault.BAD_CRC.value, Fault.OUT_OF_RANGE.value,
                Fault.COUNTER_REPEATED.value, Fault.COUNTER_JUMP.value, Fault.NOT_VALID.value,
                Fault.STALE_CHALLENGE.value)


@dataclass(frozen=True)
class SignalLayout:
    """Where one signal sits in the payload and how its raw value becomes physical."""

    name: str
    shift: int  # of the signal's LSB in the 64-bit word of its byte order
    length: int
    big_endian: bool
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None

    @classmethod
    def of(cls, message: DbcMessage, signal) -> SignalLayout:
        """The layout of a cantools signal (plain integer signals; multiplexed or float ones refused)."""
        where = f"{message.name}.{signal.name}"
        if signal.is_float:
            raise ValueError(f"signal {where}: float signals are not supported by the vectorised decoder")
        if signal.is_multiplexer or signal.multiplexer_ids:
            raise ValueError(f"signal {where}: multiplexed signals are not supported by the vectorised decoder")
        if signal.byte_order == "little_endian":
            shift, big = signal.start, False
        else:  # cantools' start is the MSB in sawtooth numbering; bit (byte b, bit k) is 8 (7 - b) + k in the BE word
            msb = 8 * (7 - signal.start // 8) + signal.start % 8
            shift, big = msb - signal.length + 1, True
        if shift < 0 or shift + signal.length > 64:
            raise ValueError(f"signal {where}: does not fit in 8 bytes")
        return cls(signal.name, shift, signal.length, big, bool(signal.is_signed), float(signal.scale),
                   float(signal.offset), signal.minimum, signal.maximum)

    def raw(self, words_le: np.ndarray, words_be: np.ndarray) -> np.ndarray:
        """Raw integer values (int64) from the payload words."""
        words = words_be if self.big_endian else words_le
        mask = np.uint64((1 << self.length) - 1) if self.length < 64 else np.uint64(0xFFFF_FFFF_FFFF_FFFF)
        value = ((words >> np.uint64(self.shift)) & mask).astype(np.int64)
        if self.signed and self.length < 64:
            value -= (value >> (self.length - 1)) << self.length
        return value

    def physical(self, raw: np.ndarray) -> np.ndarray:
        """Scaled values, computed as cantools does: raw * scale + offset."""
        return raw * self.scale + self.offset

    def in_range(self, value: np.ndarray) -> np.ndarray:
        """True where the value lies within the DBC limits (with the codec's tolerance)."""
        ok = np.ones(value.shape, dtype=bool)
        tol = abs(self.scale) * 1e-6
        if self.minimum is not None:
            ok &= value >= self.minimum - tol
        if self.maximum is not None:
            ok &= value <= self.maximum + tol
        return ok


def payload_words(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(little-endian, big-endian) 64-bit words of an (N, 8) uint8 payload array."""
    data = np.ascontiguousarray(data, dtype=np.uint8)
    if data.ndim != 2 or data.shape[1] != 8:
        raise ValueError(f"payload array must be (N, 8) uint8, got shape {data.shape}")
    le = data.view("<u8")[:, 0]
    be = data.view(">u8")[:, 0].astype(np.uint64)
    return le, be


_CRC_TABLE = np.array(e2e.crc8_table(e2e.CRC8_POLY), dtype=np.uint8)  # CRC-8/AUTOSAR from its published parameters


def e2e_crc(data: np.ndarray, length: int, data_id: int) -> np.ndarray:
    """CRC-8 of bytes 1..length-1 and the data ID for every row of an (N, 8) payload array."""
    reg = np.full(data.shape[0], e2e.CRC8_INIT, dtype=np.uint8)
    for col in range(1, length):
        reg = _CRC_TABLE[reg ^ data[:, col]]
    reg = _CRC_TABLE[reg ^ np.uint8(data_id)]
    return reg ^ np.uint8(e2e.CRC8_XOR_OUT)


MAX_GAPS_REPORTED = 10  # per message, longest first, in drop_summary
_OK, _SOMELOST, _REPEATED, _WRONGSEQ, _ERROR = (int(Status.OK), int(Status.OKSOMELOST), int(Status.REPEATED),
                                                int(Status.WRONGSEQUENCE), int(Status.ERROR))
_NODATA, _INIT, _VALID, _INVALID = int(SMState.NODATA), int(SMState.INIT), int(SMState.VALID), int(SMState.INVALID)


@numba.njit(cache=True)
def _e2e_machine(intact, counter, t_s, timeout_s, gap_s, max_delta, window_size, min_ok_init, max_error_init,
                 max_error_valid, min_ok_invalid, max_error_invalid):
    """firmware_proto.rx_check.RxChecker's machine (firmware_proto.e2e: check status, supervision, timeout,
    gaps) over one frame's frames in arrival order, compiled. timeout_s <= 0: an event frame (no supervision).

    Returns per frame (status, ok, state) and (gap starts, gap lengths, lost, timeouts, not_valid)."""
    n = counter.size
    status = np.empty(n, np.int8)
    ok = np.zeros(n, np.bool_)
    state_out = np.empty(n, np.int8)
    gap_start = np.empty(n, np.float64)
    gap_len = np.empty(n, np.float64)
    n_gaps = 0
    window = np.full(window_size, -1, np.int8)
    top = 0
    ok_count = 0
    err_count = 0
    state = _NODATA
    cyclic = timeout_s > 0
    ref = -1
    last_frame = np.nan
    last_ok = np.nan
    lost = 0
    timeouts = 0
    not_valid = 0
    for i in range(n):
        t = t_s[i]
        if cyclic and state != _NODATA and not np.isnan(last_frame) and t - last_frame > timeout_s:
            state = _NODATA
            window[:] = -1
            top = 0
            ok_count = 0
            err_count = 0
            timeouts += 1
        last_frame = t
        delta = 0
        if not intact[i]:
            st = _ERROR
        elif ref < 0:
            st = _OK
        else:
            delta = (counter[i] - ref) % 16
            if delta == 0:
                st = _REPEATED
            elif delta == 1:
                st = _OK
            elif delta <= max_delta:
                st = _SOMELOST
            else:
                st = _WRONGSEQ
        if intact[i] and st != _REPEATED:
            ref = counter[i]
        status[i] = st
        if not cyclic:
            state_out[i] = _VALID
            if st == _OK or st == _SOMELOST or st == _WRONGSEQ:
                ok[i] = True
                if st == _SOMELOST:
                    lost += delta - 1
            continue
        # the supervision state machine (firmware_proto.e2e.Supervision.add)
        if state == _NODATA:
            if st == _OK or st == _SOMELOST or st == _WRONGSEQ:
                state = _INIT
        else:
            old = window[top]
            if old == _OK or old == _SOMELOST:
                ok_count -= 1
            elif old == _ERROR or old == _REPEATED or old == _WRONGSEQ:
                err_count -= 1
            window[top] = st
            top = (top + 1) % window_size
            if st == _OK or st == _SOMELOST:
                ok_count += 1
            elif st == _ERROR or st == _REPEATED or st == _WRONGSEQ:
                err_count += 1
            if state == _INIT:
                if err_count > max_error_init:
                    state = _INVALID
                elif ok_count >= min_ok_init:
                    state = _VALID
            elif state == _VALID:
                if err_count > max_error_valid:
                    state = _INVALID
            elif ok_count >= min_ok_invalid and err_count <= max_error_invalid:
                state = _VALID
        state_out[i] = state
        if st == _OK or st == _SOMELOST:
            if state != _VALID:
                not_valid += 1
                continue
            ok[i] = True
            if st == _SOMELOST:
                lost += delta - 1
            if not np.isnan(last_ok) and t - last_ok > gap_s:
                gap_start[n_gaps] = last_ok
                gap_len[n_gaps] = t - last_ok
                n_gaps += 1
            last_ok = t
    return status, ok, state_out, gap_start[:n_gaps].copy(), gap_len[:n_gaps].copy(), lost, timeouts, not_valid


def run_machine(intact: np.ndarray, counter: np.ndarray, t_s: np.ndarray, timeout_s: float | None,
                gap_s: float | None, supervision: SupervisionConfig):
    """The compiled receive machine over one frame's frames (see _e2e_machine); timeout_s None: an event frame."""
    c = supervision
    return _e2e_machine(np.ascontiguousarray(intact, dtype=np.bool_), np.ascontiguousarray(counter, dtype=np.int64),
                        np.ascontiguousarray(t_s, dtype=np.float64), timeout_s or 0.0, gap_s or 0.0,
                        c.max_delta_counter, c.window_size, c.min_ok_init, c.max_error_init, c.max_error_valid,
                        c.min_ok_invalid, c.max_error_invalid)


@dataclass(frozen=True)
class DecodedFrames:
    """The accepted frames of one message: times, physical signal values, counters, drop counts."""

    name: str
    frame_id: int
    t_s: np.ndarray
    values: Mapping[str, np.ndarray]
    counter: np.ndarray
    is_rx: np.ndarray
    received: int  # frames of this ID in the log
    dropped: Mapping[str, int]  # reason -> count
    lost: int  # frames missing between accepted ones (counter gaps that were accepted)
    gaps: tuple[Gap, ...] = ()  # intervals between accepted frames longer than GAP_PERIODS periods
    status: np.ndarray | None = None  # per received frame of this ID (file order): firmware_proto.e2e.Status
    accepted: np.ndarray | None = None  # per received frame: True where it was new valid data
    timeouts: int = 0

    @property
    def max_gap_s(self) -> float:
        """The longest gap (0 when none)."""
        return max((g.length_s for g in self.gaps), default=0.0)

    def __getitem__(self, signal: str) -> np.ndarray:
        try:
            return self.values[signal]
        except KeyError:
            raise KeyError(f"{self.name} has no signal {signal!r}; signals: {sorted(self.values)}") from None

    @property
    def period_s(self) -> float:
        """Median interval between accepted frames."""
        return float(np.median(np.diff(self.t_s))) if self.t_s.size > 1 else float("nan")


class MessageDecoder:
    """Vectorised decoder of one DBC message."""

    def __init__(self, message: DbcMessage):
        self.message = message
        self.signals = tuple(SignalLayout.of(message, s) for s in message.signals)

    def decode_raw(self, data: np.ndarray) -> dict[str, np.ndarray]:
        """Raw integer values of every signal for an (N, 8) payload array."""
        le, be = payload_words(data)
        return {s.name: s.raw(le, be) for s in self.signals}

    def decode(self, data: np.ndarray) -> dict[str, np.ndarray]:
        """Physical values of every signal for an (N, 8) payload array (no checks)."""
        le, be = payload_words(data)
        return {s.name: s.physical(s.raw(le, be)) for s in self.signals}


class LogDecoder:
    """Decodes and checks a CanLog with one DBC (E2E layout as firmware_proto.codec requires)."""

    def __init__(self, db: Database, *, max_delta_counter: int = 1, timeout_periods: float = 10.0,
                 supervision: SupervisionConfig | None = None, rate_scale: float = 1.0):
        """The rig's receiver settings by default (RxChecker's); rate_scale: the run's (periods / rate_scale)."""
        sup = supervision if supervision is not None else SupervisionConfig()
        self.supervision = dataclasses.replace(sup, max_delta_counter=max_delta_counter)
        if not (timeout_periods > 0 and 0 < rate_scale <= 1):
            raise ValueError(f"timeout_periods must be > 0 and rate_scale in (0, 1], got {timeout_periods!r}, "
                             f"{rate_scale!r}")
        self.codec = Codec(db)
        self.max_delta_counter = max_delta_counter
        self.timeout_periods = timeout_periods
        self.rate_scale = rate_scale
        self._by_id = {m.frame_id: (m, MessageDecoder(m)) for m in db.messages}

    def decode(self, log: CanLog, check_e2e: bool = True) -> DecodedLog:
        """Every DBC message found in the log, checked (unless check_e2e is False) and decoded; the frames that
        echo the car's challenge after the frame that carries it."""
        out = {}
        unknown = {}
        echoing = []
        for fid, frames in log.frames.items():
            entry = self._by_id.get(fid)
            if entry is None:
                unknown[fid] = len(frames)
                continue
            message, decoder = entry
            if check_e2e and self._echoes(message):
                echoing.append((message, decoder, frames))
                continue
            out[message.name] = self._decode_one(message, decoder, frames, check_e2e)
        source = next((m for m in out.values() if self._carries(m.name)), None)
        for message, decoder, frames in echoing:
            out[message.name] = self._decode_one(message, decoder, frames, check_e2e, live_challenges(source))
        return DecodedLog(MappingProxyType(out), MappingProxyType(unknown), log)

    def _echoes(self, message) -> bool:
        """A frame the rig sends that must echo the car's challenge (BRAKE_CMD)."""
        spec = self.codec.spec(message.name)
        return spec.sender == "RIG" and e2e.CHALLENGE_SIGNAL in spec.signals

    def _carries(self, name: str) -> bool:
        """The frame the car sends its challenge in (IMU_ACCEL)."""
        spec = self.codec.spec(name)
        return spec.sender == "CAR" and e2e.CHALLENGE_SIGNAL in spec.signals

    def _decode_one(self, message, decoder: MessageDecoder, frames, check_e2e: bool,
                    challenges: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> DecodedFrames:
        spec = self.codec.spec(message.name)
        n = len(frames)
        dropped = dict.fromkeys(DROP_REASONS, 0)
        keep = frames.dlc == spec.length
        dropped[Fault.WRONG_LENGTH.value] = int(n - keep.sum())
        if check_e2e:
            crc_ok = e2e_crc(frames.data, spec.length, spec.data_id) == frames.data[:, e2e.CRC_BYTE]
            dropped[Fault.BAD_CRC.value] = int((keep & ~crc_ok).sum())
            keep &= crc_ok
        values = decoder.decode(frames.data)
        if check_e2e:
            in_range = np.ones(n, dtype=bool)
            for layout in decoder.signals:
                in_range &= layout.in_range(values[layout.name])
            dropped[Fault.OUT_OF_RANGE.value] = int((keep & ~in_range).sum())
            keep &= in_range
            if challenges is not None:
                fresh = echoes_live_challenge(frames.t_s, values[e2e.CHALLENGE_SIGNAL], *challenges)
                dropped[Fault.STALE_CHALLENGE.value] = int((keep & ~fresh).sum())
                keep &= fresh
        counter = (frames.data[:, e2e.COUNTER_BYTE] & 0x0F).astype(np.int64)
        if not check_e2e:
            signal_values = {name: v[keep] for name, v in values.items() if name not in ("crc", "counter")}
            return DecodedFrames(message.name, message.frame_id, frames.t_s[keep], MappingProxyType(signal_values),
                                 counter[keep], frames.is_rx[keep], n, MappingProxyType(dropped), 0)
        period = spec.period_s / self.rate_scale if spec.period_s else None
        timeout = self.timeout_periods * period if period else None
        gap = GAP_PERIODS * period if period else None
        status, accepted, _state, g0, g1, lost, timeouts, not_valid = run_machine(
            keep, counter, frames.t_s, timeout, gap, self.supervision)
        dropped[Fault.COUNTER_REPEATED.value] = int((status == _REPEATED).sum())
        dropped[Fault.COUNTER_JUMP.value] = int((status == _WRONGSEQ).sum()) if timeout else 0
        dropped[Fault.NOT_VALID.value] = int(not_valid)
        keep = accepted
        signal_values = {name: v[keep] for name, v in values.items() if name not in ("crc", "counter")}
        gaps = tuple(Gap(float(a), float(b)) for a, b in zip(g0, g1))
        return DecodedFrames(message.name, message.frame_id, frames.t_s[keep], MappingProxyType(signal_values),
                             counter[keep], frames.is_rx[keep], n, MappingProxyType(dropped), int(lost), gaps,
                             status, accepted, int(timeouts))


def live_challenges(source: DecodedFrames | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, current, previous) of the car's challenge from its accepted challenge frames: at each, the value it
    carried and the distinct value before it (itself before any change); empty without a source."""
    if source is None or source.t_s.size == 0:
        empty = np.zeros(0)
        return empty, empty.astype(np.int64), empty.astype(np.int64)
    current = np.asarray(source[e2e.CHALLENGE_SIGNAL]).astype(np.int64)
    index = np.arange(current.size)
    run_start = np.maximum.accumulate(np.where(np.r_[True, current[1:] != current[:-1]], index, 0))
    previous = np.where(run_start > 0, current[np.maximum(run_start - 1, 0)], current)
    return np.asarray(source.t_s, dtype=np.float64), current, previous


def echoes_live_challenge(t_s: np.ndarray, echo: np.ndarray, t_source: np.ndarray, current: np.ndarray,
                          previous: np.ndarray) -> np.ndarray:
    """True where a frame at t_s echoes the newest challenge accepted at or before it, or the one before that
    (e2e.Challenge.accepts, with the log's view of the car's challenge)."""
    i = np.searchsorted(t_source, t_s, side="right") - 1
    seen = i >= 0
    j = np.maximum(i, 0)
    echo = np.asarray(echo).astype(np.int64)
    if current.size == 0:
        return np.zeros(t_s.shape, dtype=bool)
    return seen & ((echo == current[j]) | (echo == previous[j]))


@dataclass(frozen=True)
class DecodedLog:
    """All decoded messages of a log, with the IDs the DBC does not know."""

    messages: Mapping[str, DecodedFrames]
    unknown_ids: Mapping[int, int]  # frame ID -> count
    log: CanLog

    def __getitem__(self, name: str) -> DecodedFrames:
        try:
            return self.messages[name]
        except KeyError:
            raise KeyError(f"no valid {name} frames in {self.log.path}; found {sorted(self.messages)}") from None

    def __contains__(self, name: str) -> bool:
        return name in self.messages

    def drop_summary(self) -> dict:
        """Received and dropped counts per message and in total, for reports."""
        per = {name: {"received": m.received, "accepted": int(m.t_s.size), "lost": m.lost,
                      **{k: v for k, v in m.dropped.items()}, "timeouts": m.timeouts, "gaps": len(m.gaps),
                      "max_gap_s": m.max_gap_s,
                      "longest_gaps": [{"start_s": g.start_s, "length_s": g.length_s}
                                       for g in sorted(m.gaps, key=lambda g: -g.length_s)[:MAX_GAPS_REPORTED]]}
               for name, m in self.messages.items()}
        total = {k: sum(p[k] for p in per.values())
                 for k in ("received", "accepted", "lost", *DROP_REASONS, "timeouts", "gaps")}
        total["unknown_id"] = sum(self.unknown_ids.values())
        return {"per_message": per, "total": total, "log_skipped": dict(self.log.skipped)}
