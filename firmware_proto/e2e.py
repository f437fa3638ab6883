"""Frame protection in the manner of AUTOSAR E2E profile 2: CRC-8 in byte 0, 4-bit counter in byte 1.

The CRC is AUTOSAR's CRC-8 (polynomial 0x2F, init and final XOR 0xFF) over payload bytes
1..DLC-1 followed by the frame's 8-bit data ID (the DBC attribute `E2EDataID`), computed by
`cantools.autosar.end_to_end`. Unlike profile 2 proper, each frame has one data ID rather than
a list indexed by the counter. The counter occupies the low nibble of byte 1; it is packed by
cantools like any other signal (signal `counter` in the DBC), this module only reads it.
"""
from __future__ import annotations

from cantools.autosar.end_to_end import compute_profile2_crc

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
