"""The drive's CAN protocol: ``actuator.dbc`` read by cantools, plus the checks a receiver makes.

Two frames (see the DBC for bit layout, scaling, ranges and cycle times):

- ``BENCH_COMMAND`` (bench -> drive, ID ``command_base_id + node_id``): voltage set-point,
  enable, clear-faults, rolling counter.
- ``DRIVE_STATUS`` (drive -> bench, ID ``status_base_id + node_id``): position, current, fault
  bits by name, enabled, rolling counter, and the counter of the last command applied.

A receiver accepts a frame only if its ID is its own, its length is the DBC's, every signal is
within the DBC's range and its counter is the previous one + 1 (mod 256). Anything else is
counted by reason and never applied; after a skipped counter the receiver re-synchronises on
the frame it rejected, so one lost frame costs one frame, not the link.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar, cast

import can
import cantools
import cantools.database
from pydantic import BeforeValidator, Field

from drivers.base import Fault
from drivers.units import FORBID_EXTRA, FieldError, count, quantity

COMMAND = "BENCH_COMMAND"
STATUS = "DRIVE_STATUS"
#: Fault bits carried in the status frame, by DBC signal name.
FAULT_SIGNALS = {
    "fault_overcurrent": Fault.OVERCURRENT,
    "fault_end_stop": Fault.END_STOP,
    "fault_watchdog": Fault.WATCHDOG,
    "fault_undervoltage": Fault.UNDERVOLTAGE,
    "fault_command_rejected": Fault.COMMAND_REJECTED,
}


def _options(value: Any) -> Any:
    """``[can.options]`` as a table, kept as sorted pairs (hashable, in a frozen dataclass)."""
    return tuple(sorted(value.items())) if isinstance(value, dict) else value


def dbc_path() -> Path:
    """The packaged ``actuator.dbc``."""
    return Path(str(resources.files("drivers").joinpath("actuator.dbc")))


def decode(message: cantools.database.can.Message, data: bytes) -> dict[str, float]:
    """The signals of one frame as numbers (choices not applied).

    :raises cantools.database.errors.DecodeError: the bytes are not this message.
    """
    return cast(dict[str, float], message.decode(data, decode_choices=False))


def signal_range(message: cantools.database.can.Message, name: str) -> tuple[float, float]:
    """The DBC's ``[minimum, maximum]`` of a signal (unbounded where the DBC gives none)."""
    sig = message.get_signal_by_name(name)
    low = -math.inf if sig.minimum is None else float(sig.minimum)
    return low, math.inf if sig.maximum is None else float(sig.maximum)


def node_database(config: CanConfig) -> cantools.database.can.Database:
    """The DBC with the frame IDs of ``config``'s node (base + ``node_id``), as they appear on
    the bus: a capture decodes with it in cantools, CANalyzer, SavvyCAN or ``can.viewer`` as is.
    The packaged ``actuator.dbc`` carries the base IDs (node 0)."""
    db = _load()  # a copy of its own: the shared one keeps its IDs
    for name, frame_id in ((COMMAND, config.command_id), (STATUS, config.status_id)):
        message = db.get_message_by_name(name)
        message.frame_id = frame_id
        message.comment = f"{message.comment or ''} This file: node {config.node_id}.".strip()
    db.refresh()
    return db


@cache
def database() -> cantools.database.can.Database:
    """The protocol, parsed once (shared: do not modify it)."""
    return _load()


def _load() -> cantools.database.can.Database:
    return cast(cantools.database.can.Database, cantools.database.load_file(dbc_path()))


@dataclass(frozen=True, slots=True)
class CanConfig:
    """``[can]`` of ``bench.toml``.

    Attributes
    ----------
    bus : str
        ``INTERFACE:CHANNEL``, split at the first colon (``virtual:bench``,
        ``remote:ws://127.0.0.1:54701/``, ``socketcan:vcan0``).
    options : tuple of (str, value)
        Further python-can arguments (``[can.options]``: ``bitrate``, ...).
    node_id : int
        Added to both base IDs.
    command_base_id, status_base_id : int
        Arbitration IDs before the node ID.
    status_period : float
        The drive's status period (s).
    watchdog_timeout : float
        Drive side: no valid command for this long -> 0 V, brake, fault (s).
    status_timeout : float
        Bench side: no fresh status for this long stops the run (s).
    bitrate : int
        For the bus-load figure (bit/s).
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    bus: Annotated[str, Field(strict=True)] = "virtual:bench"
    options: Annotated[tuple[tuple[str, Any], ...], BeforeValidator(_options)] = ()
    node_id: Annotated[int, count(ge=1, le=127)] = 1
    command_base_id: Annotated[int, count(le=0x7FF)] = 0x200
    status_base_id: Annotated[int, count(le=0x7FF)] = 0x180
    status_period: Annotated[float, quantity("s", gt=0, le=1.0)] = 1e-3
    watchdog_timeout: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.02
    status_timeout: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.02
    bitrate: Annotated[int, count(ge=10_000, le=8_000_000)] = 500_000

    def __post_init__(self) -> None:
        try:
            parse_bus_spec(self.bus)
        except ValueError as exc:
            raise FieldError("bus", str(exc)) from None
        for key, can_id in (("command_base_id", self.command_id), ("status_base_id", self.status_id)):
            if can_id > 0x7FF:
                raise FieldError(key, f"ID {can_id:#x} (base + node_id) exceeds 11 bits")
        if self.command_id == self.status_id:
            raise FieldError("status_base_id", "command and status frames need different IDs")

    @property
    def command_id(self) -> int:
        return self.command_base_id + self.node_id

    @property
    def status_id(self) -> int:
        return self.status_base_id + self.node_id

    def with_bus(self, bus: str | None) -> CanConfig:
        return self if bus is None else dataclasses.replace(self, bus=bus)


def parse_bus_spec(spec: str) -> tuple[str, str]:
    """``INTERFACE:CHANNEL`` -> ``(interface, channel)``, split at the first colon."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise ValueError(
            f"bus {spec!r} is not INTERFACE:CHANNEL (e.g. virtual:bench, remote:ws://127.0.0.1:54701/)"
        )
    if interface not in can.VALID_INTERFACES:
        raise ValueError(f"bus {spec!r}: unknown python-can interface {interface!r}")
    return interface, channel


def open_bus(config: CanConfig, **extra: Any) -> can.BusABC:
    """A python-can bus for ``config.bus``; failures become ``can.CanError``."""
    interface, channel = parse_bus_spec(config.bus)
    kwargs = {**dict(config.options), **extra}
    if interface == "virtual":
        kwargs.setdefault("preserve_timestamps", False)
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except Exception as exc:
        raise can.CanError(f"cannot open bus {config.bus}: {exc}") from exc


def frame_bits(data_bytes: int) -> tuple[int, int]:
    """Bits on the wire of a classic CAN frame with an 11-bit ID: (no stuffing, worst case).

    47 bits of framing + 8 per data byte; worst-case bit stuffing adds one bit per four of the
    34 + 8n stuffable bits (ISO 11898-1).
    """
    bare = 47 + 8 * data_bytes
    return bare, bare + (34 + 8 * data_bytes - 1) // 4


def bus_load(config: CanConfig, command_rate_hz: float) -> dict[str, float]:
    """Bus load (%) of one command and one status stream at their rates."""
    db = database()
    streams = [
        (db.get_message_by_name(COMMAND).length, command_rate_hz),
        (db.get_message_by_name(STATUS).length, 1.0 / config.status_period),
    ]
    best = sum(frame_bits(n)[0] * rate for n, rate in streams)
    worst = sum(frame_bits(n)[1] * rate for n, rate in streams)
    return {
        "frames_per_s": sum(rate for _, rate in streams),
        "load_percent_min": 100.0 * best / config.bitrate,
        "load_percent_worst": 100.0 * worst / config.bitrate,
    }


@dataclass
class Receiver:
    """Validates frames of one message: ID, length, ranges, rolling counter.

    ``rejected`` counts refusals by reason; ``lost`` counts frames missing between counters.
    """

    message_name: str
    frame_id: int
    rejected: Counter[str] = field(default_factory=Counter)
    accepted: int = 0
    lost: int = 0
    _last_counter: int | None = None

    def __post_init__(self) -> None:
        self.message = database().get_message_by_name(self.message_name)
        self._ranges = [(s.name, *signal_range(self.message, s.name)) for s in self.message.signals]

    def accept(self, msg: can.Message) -> dict[str, float] | None:
        """The decoded signals of a valid frame, else ``None`` (and the reason counted)."""
        if (
            msg.arbitration_id != self.frame_id
            or msg.is_extended_id
            or msg.is_remote_frame
            or msg.is_error_frame
        ):
            return None  # not ours: ignored, not counted
        if len(msg.data) != self.message.length or msg.dlc != self.message.length:
            self.rejected["length"] += 1
            return None
        try:
            values = decode(self.message, bytes(msg.data))
        except (cantools.database.errors.DecodeError, ValueError):
            self.rejected["undecodable"] += 1
            return None
        for name, low, high in self._ranges:
            v = values[name]
            if v < low or v > high:
                self.rejected["range"] += 1
                return None
        counter = int(values["counter"])
        last = self._last_counter
        self._last_counter = counter
        if last is not None:
            if counter == last:
                self.rejected["repeated_counter"] += 1
                return None
            gap = (counter - last) % 256 - 1
            if gap:
                self.lost += gap
                self.rejected["skipped_counter"] += 1
                return None
        self.accepted += 1
        return values

    def reset(self) -> None:
        self._last_counter = None


def encode_command(
    config: CanConfig, voltage: float, enable: bool, clear_faults: bool, counter: int
) -> can.Message:
    """A ``BENCH_COMMAND`` frame; the voltage is limited to the DBC's range first."""
    msg = database().get_message_by_name(COMMAND)
    low, high = signal_range(msg, "voltage_setpoint")
    volts = min(max(voltage, low), high)
    data = msg.encode(
        {
            "voltage_setpoint": volts,
            "enable": int(enable),
            "clear_faults": int(clear_faults),
            "counter": counter % 256,
        }
    )
    return can.Message(arbitration_id=config.command_id, data=data, is_extended_id=False)


def encode_status(
    config: CanConfig,
    position: float,
    current: float,
    faults: Fault,
    enabled: bool,
    counter: int,
    command_counter: int,
) -> can.Message:
    """A ``DRIVE_STATUS`` frame; position and current are limited to the DBC's ranges."""
    msg = database().get_message_by_name(STATUS)
    values: dict[str, float] = {name: int(bool(faults & bit)) for name, bit in FAULT_SIGNALS.items()}
    for name, value in (("position", position), ("current", current)):
        low, high = signal_range(msg, name)
        values[name] = min(max(value, low), high)
    values.update(enabled=int(enabled), counter=counter % 256, command_counter=command_counter % 256)
    return can.Message(arbitration_id=config.status_id, data=msg.encode(values), is_extended_id=False)


def faults_of(values: dict[str, float]) -> Fault:
    """The fault bits of a decoded status frame."""
    f = Fault.NONE
    for name, bit in FAULT_SIGNALS.items():
        if values[name]:
            f |= bit
    return f
