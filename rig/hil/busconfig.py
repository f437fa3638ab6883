"""Which CAN bus the rig talks on: a frozen BusConfig from the command line or TOML, opened with clear errors.

    cfg = BusConfig.parse("socketcan:can0", bitrate=1_000_000)     # or BusConfig.from_mapping(toml["bus"])
    bus = cfg.open()                                               # BusOpenError names interface and channel

Interfaces: any python-can interface by name (`socketcan` can0/vcan0, `slcan` over pyserial with the
channel "PORT@BAUD", e.g. "/dev/ttyACM0@115200", `virtual` as the embedded default, ...). Filters are
(can_id, can_mask) pairs for standard 11-bit IDs; `options` passes further keyword arguments to the
interface (e.g. slcan's sleep_after_open).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from rollover.errors import InputError

DEFAULT_INTERFACE = "virtual"
DEFAULT_CHANNEL = "rig"
MIN_BITRATE, MAX_BITRATE = 10_000, 1_000_000  # classic CAN


class BusConfigError(InputError, ValueError):
    """A bus configuration that cannot be used; the message names the field and what was expected."""


class BusOpenError(InputError, OSError):
    """A bus that could not be opened; the message names the interface and channel."""


@dataclass(frozen=True)
class BusConfig:
    """python-can interface, channel, bit rate, receive filters and extra interface options."""

    interface: str = DEFAULT_INTERFACE
    channel: str = DEFAULT_CHANNEL
    bitrate: int | None = None  # None: leave the interface's bit rate as it is (socketcan: set by `ip link`)
    filters: tuple[tuple[int, int], ...] = ()
    options: tuple[tuple[str, Any], ...] = field(default=())

    def __post_init__(self) -> None:
        if self.interface not in can.VALID_INTERFACES:
            raise BusConfigError(f"bus.interface: unknown CAN interface {self.interface!r}; expected one of "
                                 f"{', '.join(sorted(can.VALID_INTERFACES))}")
        if not isinstance(self.channel, str) or not self.channel:
            raise BusConfigError(f"bus.channel: expected a non-empty channel name, got {self.channel!r}")
        if self.interface == "slcan":
            port, sep, baud = self.channel.partition("@")
            if not port or (sep and not baud.isdigit()):
                raise BusConfigError(f"bus.channel: slcan expects PORT or PORT@BAUD (e.g. /dev/ttyACM0@115200), "
                                     f"got {self.channel!r}")
        if self.bitrate is not None and (isinstance(self.bitrate, bool) or not isinstance(self.bitrate, int)
                                         or not MIN_BITRATE <= self.bitrate <= MAX_BITRATE):
            raise BusConfigError(f"bus.bitrate: expected an integer in [{MIN_BITRATE}, {MAX_BITRATE}] bit/s (classic "
                                 f"CAN's bit rates), got {self.bitrate!r}")
        for i, item in enumerate(self.filters):
            if (len(item) != 2 or not all(isinstance(v, int) and 0 <= v <= 0x7FF for v in item)):
                raise BusConfigError(f"bus.filters[{i}]: expected (can_id, can_mask), both 0..0x7FF, got {item!r}")
        reserved = {"interface", "channel", "bitrate", "can_filters"} & {k for k, _ in self.options}
        if reserved:
            raise BusConfigError(f"bus.options: {sorted(reserved)} must be given as their own fields")

    @classmethod
    def parse(cls, spec: str, *, bitrate: int | None = None, filters=(), options: Mapping[str, Any] | None = None,
              ) -> BusConfig:
        """From "INTERFACE:CHANNEL" (e.g. "socketcan:vcan0", "slcan:/dev/ttyACM0@115200", "virtual:rig")."""
        interface, sep, channel = spec.partition(":")
        if not sep or not interface or not channel:
            raise BusConfigError(f"--bus: expected INTERFACE:CHANNEL (e.g. socketcan:can0, virtual:rig), got {spec!r}")
        return cls(interface=interface, channel=channel, bitrate=bitrate, filters=tuple(tuple(f) for f in filters),
                   options=tuple(sorted((options or {}).items())))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "bus") -> BusConfig:
        """From a TOML table {interface, channel, bitrate, filters = [[id, mask], ...], options = {...}}."""
        known = {"interface", "channel", "bitrate", "filters", "options"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise BusConfigError(f"{source}: unknown key(s) {unknown}; expected some of {sorted(known)}")
        options = data.get("options", {})
        if not isinstance(options, Mapping):
            raise BusConfigError(f"{source}.options: expected a table, got {options!r}")
        filters = data.get("filters", ())
        if not isinstance(filters, (list, tuple)) or not all(isinstance(f, (list, tuple)) for f in filters):
            raise BusConfigError(f"{source}.filters: expected an array of [can_id, can_mask], got {filters!r}")
        try:
            return cls(interface=data.get("interface", DEFAULT_INTERFACE),
                       channel=data.get("channel", DEFAULT_CHANNEL), bitrate=data.get("bitrate"),
                       filters=tuple(tuple(f) for f in filters), options=tuple(sorted(options.items())))
        except BusConfigError as exc:
            raise BusConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> BusConfig:
        """From the [bus] table of a TOML file (or the whole file if it has no [bus] table)."""
        import tomllib
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise BusConfigError(f"{path}: no such bus configuration file") from None
        except tomllib.TOMLDecodeError as exc:
            raise BusConfigError(f"{path}: not valid TOML ({exc})") from None
        return cls.from_mapping(data.get("bus", data), f"{path}: bus")

    @property
    def name(self) -> str:
        """"interface:channel", for messages and logs."""
        return f"{self.interface}:{self.channel}"

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments of can.Bus for this configuration."""
        kw: dict[str, Any] = {"interface": self.interface, "channel": self.channel, **dict(self.options)}
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        if self.filters:
            kw["can_filters"] = [{"can_id": i, "can_mask": m, "extended": False} for i, m in self.filters]
        return kw

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description for run.json."""
        return {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate,
                "filters": [list(f) for f in self.filters], "options": dict(self.options)}

    def open(self) -> can.BusABC:
        """Open the bus; any failure is a BusOpenError naming the interface and channel."""
        try:
            return can.Bus(**self.kwargs())
        except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
            raise BusOpenError(f"cannot open CAN bus interface={self.interface!r} channel={self.channel!r}: "
                               f"{type(exc).__name__}: {exc}") from exc


def has_fileno(bus: can.BusABC) -> bool:
    """True if the bus exposes a file descriptor that select() can wait on (socketcan, slcan on a tty)."""
    try:
        fd = bus.fileno()
    except (NotImplementedError, can.CanOperationError, AttributeError):
        return False
    return isinstance(fd, int) and fd >= 0

