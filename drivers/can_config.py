"""``[can]`` of a bench file: the bus, the drive's node and timing, its signal map.

Apart from the protocol (:mod:`drivers.can_protocol`) so that parsing a bench file imports
neither python-can nor cantools (python-can's own import, with asammdf, costs about 0.5 s that a
simulated run does not need). The bus's interface is checked against python-can's when a bus
opens (:func:`drivers.can_protocol.open_bus`); here only its form is.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

from pydantic import BeforeValidator, Field

from drivers.units import FORBID_EXTRA, FieldError, count, quantity


def _options(value: Any) -> Any:
    """``[can.options]`` as a table, kept as sorted pairs (hashable, in a frozen dataclass)."""
    return tuple(sorted(value.items())) if isinstance(value, dict) else value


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
        The drive's node: added to both base IDs (the ``actuator`` map), or its J1939
        source address (a ``j1939`` map; up to 253).
    command_base_id, status_base_id : int
        Arbitration IDs before the node ID.
    status_period : float
        The drive's status period (s).
    watchdog_timeout : float
        Drive side: no valid command for this long -> 0 V, brake, fault (s).
    status_timeout : float
        Bench side: no fresh status for this long stops the run (s).
    enable_timeout : float
        Bench side: the drive's state must show enabled this long after enable, or the run
        does not start (s).
    bitrate : int
        For the bus-load figure (bit/s).
    map : str
        The signal map: a packaged one (``actuator``, ``spreader-ecu``), a map file (a bench
        file's relative path is resolved beside it), or an inline ``[can.map]`` table, which
        the bench resolves to :func:`drivers.map_files.inline_map_name`.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    bus: Annotated[str, Field(strict=True)] = "virtual:bench"
    options: Annotated[tuple[tuple[str, Any], ...], BeforeValidator(_options)] = ()
    node_id: Annotated[int, count(ge=1, le=253)] = 1
    command_base_id: Annotated[int, count(le=0x7FF)] = 0x200
    status_base_id: Annotated[int, count(le=0x7FF)] = 0x180
    status_period: Annotated[float, quantity("s", gt=0, le=1.0)] = 1e-3
    watchdog_timeout: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.02
    status_timeout: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.02
    enable_timeout: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.5
    bitrate: Annotated[int, count(ge=10_000, le=8_000_000)] = 500_000
    # A name or file, or (as a bench file gives it, before the bench resolves it) a table.
    map: Annotated[str, Field(strict=True, min_length=1)] | dict[str, Any] = "actuator"

    def __post_init__(self) -> None:
        try:
            split_bus_spec(self.bus)
        except ValueError as exc:
            raise FieldError("bus", str(exc)) from None
        bases = (("command_base_id", self.command_base_id), ("status_base_id", self.status_base_id))
        for key, can_id in bases:
            if can_id + self.node_id > 0x7FF:
                raise FieldError(key, f"ID {can_id + self.node_id:#x} (base + node_id) exceeds 11 bits")
        if self.command_base_id == self.status_base_id:
            raise FieldError("status_base_id", "command and status frames need different IDs")

    @property
    def command_id(self) -> int:
        """The command frame's ID on the bus (the map's rule: base + node, the DBC's, J1939)."""
        from drivers.can_protocol import signal_map_of  # (cantools: only where frames are)

        return signal_map_of(self).frame_id("command", self.node_id, self.command_base_id)

    @property
    def status_id(self) -> int:
        """The status frame's ID on the bus."""
        from drivers.can_protocol import signal_map_of

        return signal_map_of(self).frame_id("status", self.node_id, self.status_base_id)

    def with_bus(self, bus: str | None) -> CanConfig:
        return self if bus is None else dataclasses.replace(self, bus=bus)


def split_bus_spec(spec: str) -> tuple[str, str]:
    """``INTERFACE:CHANNEL`` -> ``(interface, channel)``, split at the first colon (the form
    only: :func:`drivers.can_protocol.parse_bus_spec` also checks the interface)."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise ValueError(
            f"bus {spec!r} is not INTERFACE:CHANNEL (e.g. virtual:bench, remote:ws://127.0.0.1:54701/)"
        )
    return interface, channel
