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
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import crccheck.crc
import numba
import numpy as np
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

from firmware_proto import e2e
from firmware_proto.codec import Codec, Fault

from .logs import CanLog

DROP_REASONS = (Fault.WRONG_LENGTH.value, Fault.BAD_CRC.value, Fault.OUT_OF_RANGE.value,
                Fault.COUNTER_REPEATED.value, Fault.COUNTER_JUMP.value)
_OK, _REPEATED, _JUMP = 0, 1, 2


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


def _crc_table() -> np.ndarray:
    """One-byte update table of the AUTOSAR CRC-8 (register in, register out), from crccheck."""
    crc = crccheck.crc.Crc8Autosar
    # calc(x) with init 0 is reg_out ^ xor_output for a single byte x: undo the output XOR
    return np.array([crc.calc(bytes([v]), initvalue=0) ^ crc._xor_output for v in range(256)], dtype=np.uint8)


_CRC_TABLE = _crc_table()


def e2e_crc(data: np.ndarray, length: int, data_id: int) -> np.ndarray:
    """CRC-8 of bytes 1..length-1 and the data ID for every row of an (N, 8) payload array."""
    reg = np.full(data.shape[0], crccheck.crc.Crc8Autosar._initvalue, dtype=np.uint8)
    for col in range(1, length):
        reg = _CRC_TABLE[reg ^ data[:, col]]
    reg = _CRC_TABLE[reg ^ np.uint8(data_id)]
    return reg ^ np.uint8(crccheck.crc.Crc8Autosar._xor_output)


@numba.njit(cache=True)
def _counter_codes(counter, t_s, timeout_s, max_delta, modulo):
    """RxChecker's counter rule over one frame's checked frames: 0 ok, 1 repeated, 2 jump."""
    n = counter.size
    codes = np.zeros(n, np.int8)
    last = -1
    last_ok_t = np.nan
    lost = 0
    for i in range(n):
        if last >= 0 and timeout_s > 0 and t_s[i] - last_ok_t > timeout_s:
            last = -1
        if last >= 0:
            delta = (counter[i] - last) % modulo
            if delta == 0:
                codes[i] = _REPEATED
                continue
            if delta > max_delta:
                last = counter[i]
                codes[i] = _JUMP
                continue
            lost += delta - 1
        last = counter[i]
        last_ok_t = t_s[i]
    return codes, lost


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

    def __init__(self, db: Database, *, max_delta_counter: int = 1, timeout_periods: float = 10.0):
        if not 1 <= max_delta_counter < e2e.COUNTER_MODULO:
            raise ValueError(f"max_delta_counter must be 1..15, got {max_delta_counter}")
        self.codec = Codec(db)
        self.max_delta_counter = max_delta_counter
        self.timeout_periods = timeout_periods
        self._by_id = {m.frame_id: (m, MessageDecoder(m)) for m in db.messages}

    def decode(self, log: CanLog, check_e2e: bool = True) -> DecodedLog:
        """Every DBC message found in the log, checked (unless check_e2e is False) and decoded."""
        out = {}
        unknown = {}
        for fid, frames in log.frames.items():
            entry = self._by_id.get(fid)
            if entry is None:
                unknown[fid] = len(frames)
                continue
            message, decoder = entry
            out[message.name] = self._decode_one(message, decoder, frames, check_e2e)
        return DecodedLog(MappingProxyType(out), MappingProxyType(unknown), log)

    def _decode_one(self, message, decoder: MessageDecoder, frames, check_e2e: bool) -> DecodedFrames:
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
        counter = (frames.data[:, e2e.COUNTER_BYTE] & 0x0F).astype(np.int64)
        lost = 0
        if check_e2e:
            idx = np.flatnonzero(keep)
            timeout = self.timeout_periods * spec.period_s if spec.period_s else 0.0
            codes, lost = _counter_codes(counter[idx], frames.t_s[idx], timeout, self.max_delta_counter,
                                         e2e.COUNTER_MODULO)
            dropped[Fault.COUNTER_REPEATED.value] = int((codes == _REPEATED).sum())
            dropped[Fault.COUNTER_JUMP.value] = int((codes == _JUMP).sum())
            keep[idx[codes != _OK]] = False
        signal_values = {name: v[keep] for name, v in values.items() if name not in ("crc", "counter")}
        return DecodedFrames(message.name, message.frame_id, frames.t_s[keep], MappingProxyType(signal_values),
                             counter[keep], frames.is_rx[keep], n, MappingProxyType(dropped), int(lost))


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
                      **{k: v for k, v in m.dropped.items()}} for name, m in self.messages.items()}
        total = {k: sum(p[k] for p in per.values()) for k in ("received", "accepted", "lost", *DROP_REASONS)}
        total["unknown_id"] = sum(self.unknown_ids.values())
        return {"per_message": per, "total": total, "log_skipped": dict(self.log.skipped)}
