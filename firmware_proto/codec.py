"""Encode and decode the car's CAN frames by name, with clamping, rolling counter and CRC.

    from firmware_proto.codec import Codec, Transmitter, FrameError

    codec = Codec()                                   # the packaged car.dbc
    tx = Transmitter(codec)                           # one rolling counter per frame
    msg = tx.message("BRAKE_CMD", {"brake_duty_fl": 0.3, "brake_duty_fr": 0.0,
                                   "brake_duty_rl": 0.0, "brake_duty_rr": 0.0, "challenge": 17})
    bus.send(msg)                                     # an 11-bit standard frame
    try:
        frame = codec.decode(received)                # -> Decoded(name, values, counter)
    except FrameError as exc:                         # exc.fault says why (a Fault)
        ...

`encode` takes physical values (SI units, as in the DBC) for every application signal of the
frame (all signals but `crc` and `counter`), clamps them to the DBC limits, rounds them to the
signal's resolution half away from zero (as the generated C code does with `--use-round`) and
packs them with cantools. `decode` checks the ID, length, CRC and signal ranges and raises a
`FrameError` naming the fault; it does not track counters, `rx_check.RxChecker` does that.
Enumerated signals travel as integers; `CarState`, `RigCommand` and `RigState` are IntEnums
built from the DBC's value tables.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import can
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

import sim
from firmware_proto import database, e2e

E2E_SIGNALS = ("crc", "counter")


class Fault(str, enum.Enum):
    """Why a received frame was rejected."""

    UNKNOWN_ID = "unknown_id"
    WRONG_LENGTH = "wrong_length"
    BAD_CRC = "bad_crc"
    OUT_OF_RANGE = "out_of_range"
    COUNTER_REPEATED = "counter_repeated"
    COUNTER_JUMP = "counter_jump"
    NOT_VALID = "not_valid"  # intact and in sequence, but the frame's supervision is not VALID (rx_check)
    STALE_CHALLENGE = "stale_challenge"  # intact, but it echoes none of the receiver's live challenges (rx_check)


class FrameError(sim.InputError, ValueError):
    """A received frame that must not be acted on; `fault` says why, `frame` names it if known."""

    def __init__(self, fault: Fault, detail: str, frame: str | None = None, frame_id: int | None = None):
        self.fault = fault
        self.frame = frame
        self.frame_id = frame_id
        where = frame if frame is not None else (f"ID 0x{frame_id:03X}" if frame_id is not None else "frame")
        super().__init__(f"{where}: {fault.value}: {detail}")


@dataclass(frozen=True)
class FrameSpec:
    """What the DBC says about one frame."""

    name: str
    frame_id: int
    length: int
    period_s: float | None  # cyclic frames; None for event frames
    min_interval_s: float | None  # event frames: the shortest allowed gap (GenMsgDelayTime)
    data_id: int
    sender: str
    signals: tuple[str, ...]  # application signals, without crc and counter

    @property
    def max_rate_hz(self) -> float:
        """The highest rate the frame can appear at on the bus."""
        interval = self.period_s if self.period_s is not None else self.min_interval_s
        if not interval:
            raise ValueError(f"frame {self.name} has neither GenMsgCycleTime nor GenMsgDelayTime")
        return 1.0 / interval


@dataclass(frozen=True)
class Decoded:
    """A received frame that passed ID, length, CRC and range checks."""

    name: str
    values: Mapping[str, float]  # physical values of the application signals
    counter: int


def _attribute(message: DbcMessage, name: str) -> int | None:
    """A DBC message attribute's value, or None if the message does not set it."""
    attributes = message.dbc.attributes if message.dbc is not None else {}
    attr = attributes.get(name)
    return None if attr is None else attr.value


def _spec_of(message: DbcMessage) -> FrameSpec:
    """The FrameSpec of a cantools message, checking the E2E layout the codec relies on."""
    names = [s.name for s in message.signals]
    crc_sig, counter_sig = (message.get_signal_by_name(n) if n in names else None for n in E2E_SIGNALS)
    if crc_sig is None or counter_sig is None or (crc_sig.start, crc_sig.length) != (0, 8) \
            or (counter_sig.start, counter_sig.length) != (8, 4):
        raise ValueError(f"frame {message.name}: expected signals crc at bit 0 (8 bits) and counter "
                         f"at bit 8 (4 bits) for E2E protection")
    data_id = _attribute(message, "E2EDataID")
    if data_id is None:
        raise ValueError(f"frame {message.name}: missing DBC attribute E2EDataID")
    if message.is_extended_frame:
        raise ValueError(f"frame {message.name}: expected an 11-bit standard ID")
    delay_ms = _attribute(message, "GenMsgDelayTime")
    return FrameSpec(
        name=message.name,
        frame_id=message.frame_id,
        length=message.length,
        period_s=message.cycle_time / 1000.0 if message.cycle_time else None,
        min_interval_s=delay_ms / 1000.0 if delay_ms else None,
        data_id=int(data_id),
        sender=message.senders[0] if message.senders else "",
        signals=tuple(n for n in names if n not in E2E_SIGNALS),
    )


def round_half_away(x: float) -> float:
    """x rounded to an integer, halves away from zero: exactly C's round() (Python's round() goes to even)."""
    magnitude = abs(x)
    whole = math.floor(magnitude)
    if magnitude - whole >= 0.5:
        whole += 1
    return math.copysign(whole, x)


def quantise(value: float, scale: float, offset: float) -> float:
    """`value` on the signal's resolution grid, rounded as the generated C code rounds."""
    return round_half_away((value - offset) / scale) * scale + offset


_CRC8_TABLE = e2e.crc8_table()  # the one table, from the published CRC-8/AUTOSAR parameters


def fast_crc(payload: bytes, data_id: int) -> int:
    """e2e.crc (AUTOSAR CRC-8 0x2F, init and final XOR 0xFF, over bytes 1.. and the data ID), table-driven:
    cantools' crccheck costs ~10 us a frame in Python. tests/firmware_proto/test_codec_fast.py ties it to e2e.crc."""
    c = 0xFF
    t = _CRC8_TABLE
    for b in payload[1:]:
        c = t[c ^ b]
    return t[c ^ data_id] ^ 0xFF


class _Layout:
    """One frame's signals as (bit position, width, sign, scale, offset, limits) for packing and unpacking
    integers directly; built only for frames cantools would pack the same way (little-endian integer
    signals, no multiplexing). tests/firmware_proto/test_codec_fast.py ties both directions to cantools."""

    __slots__ = ("signals", "app", "length", "frame_id", "data_id", "counter_shift")

    def __init__(self, message: DbcMessage, spec: FrameSpec):
        self.length, self.frame_id, self.data_id = spec.length, spec.frame_id, spec.data_id
        self.signals = tuple((sig.name, sig.start, (1 << sig.length) - 1, sig.length, sig.is_signed, sig.scale,
                              sig.offset, sig.minimum, sig.maximum, abs(sig.scale) * 1e-6,
                              sig.scale == 1 and sig.offset == 0 and isinstance(sig.scale, int)
                              and isinstance(sig.offset, int))
                             for sig in message.signals)
        self.app = tuple(x for x in self.signals if x[0] not in E2E_SIGNALS)
        self.counter_shift = message.get_signal_by_name("counter").start

    @staticmethod
    def supports(message: DbcMessage) -> bool:
        return not message.is_multiplexed() and all(
            sig.byte_order == "little_endian" and not sig.is_float and sig.minimum is not None
            and sig.maximum is not None for sig in message.signals)


def _pack(layout: _Layout, values) -> int | None:
    """The application signals (physical values in the layout's order) clamped, rounded half away from
    zero as the generated C code rounds, and packed into the frame's integer, without counter and CRC;
    None for a NaN (Codec.encode_reference names it). The one packing rule of Codec.encode and
    FrameWriter; tests/firmware_proto/test_codec_fast.py ties it to cantools."""
    raw = 0
    for (_, start, mask, _, _, scale, offset, minimum, maximum, _, _), value in zip(layout.app, values):
        value = float(value)
        if value != value:
            return None
        value = minimum if value < minimum else maximum if value > maximum else value
        x = (value - offset) / scale
        whole = math.floor(x) if x >= 0 else -math.floor(-x)
        if abs(x - whole) >= 0.5:
            whole += 1 if x >= 0 else -1
        raw |= (int(whole) & mask) << start
    return raw


class Codec:
    """Frame encoder and decoder over one cantools database (the packaged car.dbc by default)."""

    def __init__(self, db: Database | None = None):
        self.db = db if db is not None else database()
        self._messages = {m.name: m for m in self.db.messages}
        self._specs = {m.name: _spec_of(m) for m in self.db.messages}
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._layouts = {m.name: tuple((sig.name, float(sig.minimum), float(sig.maximum), sig.scale, sig.offset)
                                       for sig in m.signals if sig.name not in E2E_SIGNALS)
                         for m in self.db.messages}
        data_ids = [s.data_id for s in self._specs.values()]
        if len(set(data_ids)) != len(data_ids):
            raise ValueError("every frame needs its own E2EDataID")
        self._fast = {m.name: _Layout(m, self._specs[m.name]) for m in self.db.messages if _Layout.supports(m)}
        self._fast_by_id = {lay.frame_id: lay for lay in self._fast.values()}
        self._names_by_id = {m.frame_id: m.name for m in self.db.messages}

    @property
    def specs(self) -> tuple[FrameSpec, ...]:
        """All frames, in DBC order."""
        return tuple(self._specs.values())

    def spec(self, name: str) -> FrameSpec:
        """The FrameSpec of the frame `name`."""
        try:
            return self._specs[name]
        except KeyError:
            raise KeyError(f"unknown frame {name!r}; expected one of {sorted(self._specs)}") from None

    def sent_by(self, node: str) -> tuple[FrameSpec, ...]:
        """The frames that node `node` ("RIG" or "CAR") transmits."""
        return tuple(s for s in self._specs.values() if s.sender == node)

    def limits(self, name: str, signal: str) -> tuple[float, float]:
        """(minimum, maximum) of a signal, from the DBC."""
        sig = self._messages[self.spec(name).name].get_signal_by_name(signal)
        return float(sig.minimum), float(sig.maximum)

    def clamp(self, name: str, values: Mapping[str, float]) -> dict[str, float]:
        """Every application signal of the frame clamped to its DBC limits and quantised."""
        spec = self.spec(name)
        missing = [s for s in spec.signals if s not in values]
        extra = [s for s in values if s not in spec.signals]
        if missing or extra:
            raise ValueError(f"frame {name}: missing signals {missing}, unknown signals {extra}; "
                             f"expected exactly {list(spec.signals)}")
        out = {}
        for sig_name, minimum, maximum, scale, offset in self._layouts[name]:
            value = float(values[sig_name])
            if math.isnan(value):
                raise ValueError(f"frame {name}: signal {sig_name} is NaN")
            out[sig_name] = quantise(min(max(value, minimum), maximum), scale, offset)
        return out

    def encode(self, name: str, values: Mapping[str, float], counter: int) -> can.Message:
        """A protected standard CAN frame from physical values (clamped) and a 4-bit counter."""
        layout = self._fast.get(name)
        if layout is None or not 0 <= counter < e2e.COUNTER_MODULO or len(values) != len(layout.app):
            return self.encode_reference(name, values, counter)
        try:
            raw = _pack(layout, [values[sig[0]] for sig in layout.app])
        except KeyError:
            raw = None
        if raw is None:
            return self.encode_reference(name, values, counter)  # its error message
        data = bytearray((raw | counter << layout.counter_shift).to_bytes(layout.length, "little"))
        data[0] = fast_crc(data, layout.data_id)
        return can.Message(arbitration_id=layout.frame_id, is_extended_id=False, dlc=layout.length, data=data,
                           check=False)

    def writer(self, name: str) -> FrameWriter:
        """A FrameWriter for frame `name` (its own rolling counter and reused message)."""
        return FrameWriter(self, name)

    def encode_reference(self, name: str, values: Mapping[str, float], counter: int) -> can.Message:
        """`encode` through cantools and e2e (the reference the fast path is tested against)."""
        spec = self.spec(name)
        if not 0 <= counter < e2e.COUNTER_MODULO:
            raise ValueError(f"frame {name}: counter must be 0..15, got {counter}")
        signals = self.clamp(name, values)
        signals.update(crc=0, counter=counter)
        # clamp() has checked the signal set and ranges, which is all strict mode would add
        data = self._messages[name].encode(signals, scaling=True, strict=False)
        data = e2e.apply_crc(data, spec.data_id)
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, dlc=spec.length, data=data)

    def decode(self, msg: can.Message) -> Decoded:
        """Check and decode a received frame; raises FrameError on any fault but the counter's."""
        layout = self._fast_by_id.get(msg.arbitration_id)
        if layout is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            return self.decode_reference(msg)
        data = msg.data
        if len(data) != layout.length or msg.dlc != layout.length or data[0] != fast_crc(data, layout.data_id):
            return self.decode_reference(msg)  # the reference names the fault
        raw = int.from_bytes(data, "little")
        values = {}
        counter = 0
        for sig_name, start, mask, length, signed, scale, offset, minimum, maximum, tol, as_int in layout.signals:
            r = (raw >> start) & mask
            if signed and r >> (length - 1):
                r -= 1 << length
            value = r if as_int else r * scale + offset
            if not minimum - tol <= value <= maximum + tol:
                return self.decode_reference(msg)
            if sig_name == "counter":
                counter = r
            elif sig_name != "crc":
                values[sig_name] = value
        return Decoded(self._names_by_id[msg.arbitration_id], MappingProxyType(values), counter)

    def decode_reference(self, msg: can.Message) -> Decoded:
        """`decode` through cantools and e2e (the reference the fast path is tested against)."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            kind = "extended" if msg.is_extended_id else "error/remote/FD"
            raise FrameError(Fault.UNKNOWN_ID, f"expected a classic 11-bit data frame, got {kind}",
                             frame_id=msg.arbitration_id)
        message = self._by_id.get(msg.arbitration_id)
        if message is None:
            raise FrameError(Fault.UNKNOWN_ID, "not in the DBC", frame_id=msg.arbitration_id)
        spec = self._specs[message.name]
        data = bytes(msg.data)
        if len(data) != spec.length or msg.dlc != spec.length:
            raise FrameError(Fault.WRONG_LENGTH, f"expected {spec.length} bytes, got dlc {msg.dlc} "
                             f"with {len(data)} bytes", spec.name, spec.frame_id)
        if not e2e.crc_ok(data, spec.data_id):
            raise FrameError(Fault.BAD_CRC, f"CRC 0x{data[0]:02X}, expected "
                             f"0x{e2e.crc(data, spec.data_id):02X}", spec.name, spec.frame_id)
        decoded = message.decode(data, decode_choices=False, scaling=True)
        for sig in message.signals:
            value = decoded[sig.name]
            tolerance = abs(sig.scale) * 1e-6
            if not sig.minimum - tolerance <= value <= sig.maximum + tolerance:
                raise FrameError(Fault.OUT_OF_RANGE, f"signal {sig.name} = {value}, expected "
                                 f"{sig.minimum}..{sig.maximum}", spec.name, spec.frame_id)
        values = {n: decoded[n] for n in spec.signals}
        return Decoded(spec.name, MappingProxyType(values), int(decoded["counter"]))

    def choices(self, name: str, signal: str) -> dict[str, int]:
        """Value table of an enumerated signal: {choice name: number}."""
        sig = self._messages[self.spec(name).name].get_signal_by_name(signal)
        if not sig.choices:
            raise ValueError(f"signal {name}.{signal} has no value table")
        return {str(label): int(number) for number, label in sig.choices.items()}


class Transmitter:
    """Encodes frames for one sending node, keeping each frame's rolling counter."""

    def __init__(self, codec: Codec):
        self.codec = codec
        self._counters: dict[str, int] = {}

    def message(self, name: str, values: Mapping[str, float]) -> can.Message:
        """The next protected frame `name` (counter advances by one per call)."""
        counter = self._counters.get(name, 0)
        msg = self.codec.encode(name, values, counter)
        self._counters[name] = e2e.next_counter(counter)
        return msg

    def send(self, bus: can.BusABC, name: str, values: Mapping[str, float]) -> can.Message:
        """Encode the next frame `name` and send it on `bus`."""
        msg = self.message(name, values)
        bus.send(msg)
        return msg


class FrameWriter:
    """One frame of one sending node, written into one reused can.Message: the transmit hot path.

        brake = codec.writer("BRAKE_CMD")
        bus.send(brake.write((0.3, 0.0, 0.0, 0.0)))   # application signals in DBC order; counter advances

    The same bytes as `Transmitter.message` (Codec.encode's packing, `_pack`, then counter and CRC), but
    the packed signals and the 16 frames (one per counter value) are kept while the values repeat (a
    released brake sends zeros for seconds), and the message object and its data are reused: the caller must be done with the returned message (sent, and
    logged) before the next `write`. ~2 us a frame here against ~8 us for Transmitter.message.
    tests/firmware_proto/test_codec_fast.py ties it to Codec.encode.
    """

    __slots__ = ("codec", "name", "signals", "counter", "msg", "_layout", "_key", "_raw", "_bytes", "_shift",
                 "_length", "_data_id")

    def __init__(self, codec: Codec, name: str):
        spec = codec.spec(name)
        self.codec, self.name, self.signals = codec, name, spec.signals
        self._layout = codec._fast.get(name)
        if self._layout is None:
            raise ValueError(f"frame {name}: no fast layout (multiplexed, big-endian or float signals)")
        self._shift, self._length, self._data_id = self._layout.counter_shift, spec.length, spec.data_id
        self.counter = 0
        self._key: tuple | None = None
        self._raw = 0
        self._bytes: list[bytes | None] = [None] * e2e.COUNTER_MODULO  # the frame per counter, for these values
        self.msg = can.Message(arbitration_id=spec.frame_id, is_extended_id=False, dlc=spec.length,
                               data=bytearray(spec.length), check=False)

    def write(self, values: tuple) -> can.Message:
        """The next frame with these application-signal values (DBC order), in the reused message."""
        if values != self._key:
            if len(values) != len(self.signals):
                raise ValueError(f"frame {self.name}: expected {len(self.signals)} values {self.signals}, "
                                 f"got {len(values)}")
            raw = _pack(self._layout, values)
            if raw is None:  # a NaN: the reference names it
                self.codec.encode_reference(self.name, dict(zip(self.signals, values)), self.counter)
                raise ValueError(f"frame {self.name}: a signal is NaN")
            self._key, self._raw = values, raw
            self._bytes = [None] * e2e.COUNTER_MODULO
        counter = self.counter
        data = self._bytes[counter]
        if data is None:
            frame = bytearray((self._raw | counter << self._shift).to_bytes(self._length, "little"))
            frame[0] = fast_crc(frame, self._data_id)
            data = self._bytes[counter] = bytes(frame)
        msg = self.msg
        msg.data[:] = data
        msg.timestamp = 0.0  # a frames.log line stamps the message; the wire format carries it
        self.counter = counter + 1 if counter < e2e.COUNTER_MODULO - 1 else 0
        return msg


def _dbc_enum(cls_name: str, frame: str, signal: str) -> type[enum.IntEnum]:
    """An IntEnum made from a DBC value table, so the names live in the DBC only."""
    return enum.IntEnum(cls_name, Codec().choices(frame, signal), module=__name__)


CarState = _dbc_enum("CarState", "CAR_STATUS", "state")
RigCommand = _dbc_enum("RigCommand", "RIG_COMMAND", "command")
RigState = _dbc_enum("RigState", "RIG_HEARTBEAT", "rig_state")
