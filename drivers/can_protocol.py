"""A CAN drive's protocol: a DBC read by cantools through a signal map, plus the checks a
receiver makes.

The drive's DBC and which of its signals carry what are a signal map
(:mod:`drivers.signal_map`, ``[can] map``). The packaged ``actuator`` map is the bench's own
protocol, ``actuator.dbc``:

- ``BENCH_COMMAND`` (bench -> drive, ID ``command_base_id + node_id``): voltage set-point,
  enable, clear-faults, rolling counter.
- ``DRIVE_STATUS`` (drive -> bench, ID ``status_base_id + node_id``): position, current, fault
  bits by name, enabled, rolling counter, and the counter of the last command applied.

A receiver accepts a frame only if it is its own (ID; for J1939 the PGN and the source
address), its length is the DBC's, every signal is within the DBC's range, its checksum is
right and its counter is the previous one + 1 (modulo the counter's width). Anything else is
counted by reason and never applied; after a skipped counter the receiver re-synchronises on
the frame it rejected, so one lost frame costs one frame, not the link.
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, Protocol, cast

import can
import cantools
import cantools.database
import numpy as np

from drivers.base import Fault
from drivers.can_config import CanConfig, split_bus_spec
from drivers.map_files import MapError, resolve_map
from drivers.signal_map import MessageMap, SignalMap, load_signal_map

#: How long a ``Notifier``'s receive waits before it looks whether it was stopped (s): a
#: close waits that long for it. (canopen's network waits 1 s, ``NOTIFIER_CYCLE``: a CiA 402
#: drive's close and its emulator's took 1 s each.)
NOTIFIER_TIMEOUT = 0.005
#: The two parts of a drive's protocol.
COMMAND = "command"
STATUS = "status"


def dbc_path() -> Path:
    """The packaged ``actuator.dbc``."""
    return Path(str(resources.files("drivers").joinpath("actuator.dbc")))


def decode(message: cantools.database.can.Message, data: bytes) -> dict[str, float]:
    """The signals of one frame as numbers (choices not applied).

    :raises cantools.database.errors.DecodeError: the bytes are not this message.
    """
    return cast(dict[str, float], message.decode(data, decode_choices=False))


def node_database(config: CanConfig) -> cantools.database.can.Database:
    """The map's DBC with the frame IDs of ``config``'s node, as they appear on the bus: a
    capture decodes with it in cantools, CANalyzer, SavvyCAN or ``can.viewer`` as is. (The
    packaged ``actuator.dbc`` carries the base IDs, node 0.)"""
    smap = signal_map_of(config)
    db = cast(cantools.database.can.Database, cantools.database.load_file(smap.database_file))
    for part, frame_id in ((smap.command, config.command_id), (smap.status, config.status_id)):
        message = db.get_message_by_name(part.message.name)
        message.frame_id = frame_id
        message.comment = f"{message.comment or ''} This file: node {config.node_id}.".strip()
    db.refresh()
    return db


def signal_map_of(config: CanConfig) -> SignalMap:
    """The signal map ``config`` names (parsed once per file).

    :raises drivers.map_files.MapError: the map or its DBC cannot be used.
    """
    return _map_named(_map_key(config))


@cache
def _map_named(name: str) -> SignalMap:
    return load_signal_map(resolve_map(name))


def _map_key(config: CanConfig) -> str:
    if not isinstance(config.map, str):
        raise MapError("[can] map: an inline table is resolved by the bench file's parser first")
    return config.map


def parse_bus_spec(spec: str) -> tuple[str, str]:
    """``INTERFACE:CHANNEL`` -> ``(interface, channel)``, of an interface python-can knows."""
    interface, channel = split_bus_spec(spec)
    if interface not in can.VALID_INTERFACES:
        raise ValueError(f"bus {spec!r}: unknown python-can interface {interface!r}")
    return interface, channel


def open_bus(config: CanConfig, **extra: Any) -> can.BusABC:
    """A python-can bus for ``config.bus``; failures become ``can.CanError``.

    A received frame's ``timestamp`` is when it was put on the bus (wall clock), as a CAN
    controller's would be: a ``virtual`` bus stamps it as it is sent; python-can-remote's
    server would stamp it as it relays it, perhaps a stall later, so its bus keeps the stamp
    the sender gave (:func:`send_frame`).
    """
    try:
        interface, channel = parse_bus_spec(config.bus)
    except ValueError as exc:
        raise can.CanError(str(exc)) from None
    kwargs = {**dict(config.options), **extra}
    if interface == "virtual":
        kwargs.setdefault("preserve_timestamps", False)
    elif interface == "remote":
        kwargs.setdefault("preserve_timestamps", True)  # (a request to the server's own bus)
    try:
        bus = can.Bus(interface=interface, channel=channel, **kwargs)
    except Exception as exc:
        raise can.CanError(f"cannot open bus {config.bus}: {exc}") from exc
    sock = getattr(bus, "socket", None)
    if interface == "remote" and sock is not None:
        # python-can-remote leaves Nagle on: a frame would wait for the last one's ACK.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return bus


def shutdown_bus(bus: can.BusABC) -> None:
    """Shut ``bus`` down, even where its far end is gone (python-can-remote's client raises
    ``OSError`` on a socket its server closed, then again from ``__del__``)."""
    with contextlib.suppress(OSError, can.CanError):
        bus.shutdown()
    bus._is_shutdown = True  # (python-can's own flag: its __del__ does not try again)


class BusGoneError(can.CanError):
    """The bus went away under a running drive or emulator (its server stopped, a cable)."""


class _BusWatch(can.Listener):
    """Stops a ``Notifier`` whose bus failed: python-can's receiving thread would otherwise
    print its traceback and end, or, with the error handled, spin on it. Why it failed stays
    in the notifier's ``exception`` (:func:`bus_gone`)."""

    def __init__(self, notifier: can.Notifier) -> None:
        self._notifier = notifier

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        self._notifier._stopped = True  # (from its own thread: stop() would join itself)


def watch_bus(notifier: can.Notifier) -> can.Notifier:
    """``notifier``, stopped quietly if its bus fails (see :func:`bus_gone`)."""
    notifier.add_listener(_BusWatch(notifier))
    return notifier


def bus_gone(notifier: can.Notifier | None) -> str | None:
    """Why a bus's ``Notifier`` stopped receiving (its far end went away), else ``None``."""
    exc = notifier.exception if notifier is not None else None
    return None if exc is None else f"{type(exc).__name__}: {exc}".rstrip(": ")


def send_frame(bus: can.BusABC, msg: can.Message) -> None:
    """Send ``msg`` stamped with the wall-clock time it goes on the bus (see :func:`open_bus`).

    :raises can.CanError: it cannot be sent.
    """
    msg.timestamp = time.time()
    try:
        bus.send(msg)
    except OSError as exc:  # (python-can-remote: its server gone)
        raise can.CanError(f"the bus is gone: {exc}") from None


#: A frame's stamp further than this (s) from now is not believed (a sender that does not stamp).
_STAMP_PLAUSIBLE = 1.0


def arrival(stamp: float) -> float:
    """When a frame stamped ``stamp`` (a ``can.Message.timestamp``) was put on the bus, on the
    monotonic clock (s): from the stamp where it is plausible, else now."""
    now = time.monotonic()
    delay = time.time() - stamp
    return now - delay if 0.0 <= delay < _STAMP_PLAUSIBLE else now


class CanLog(can.Listener):
    """Every frame a drive sends and receives, to a python-can log file (``.asc``, ``.blf``),
    stamped on the monotonic clock from the epoch at start: two threads write (the loop's sends,
    the notifier's receptions), and a ``time.time()`` taken before the lock could go backwards.

    Parameters
    ----------
    path : Path
        The log file.
    """

    def __init__(self, path: Path) -> None:
        self._writer = can.Logger(str(path))
        self._lock = threading.Lock()
        self._epoch = time.time() - time.monotonic()

    def write(self, msg: can.Message, rx: bool) -> None:
        """Log ``msg`` as received (``rx``) or sent."""
        with self._lock:
            stamped = can.Message(
                timestamp=self._epoch + time.monotonic(),
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_rx=rx,
                dlc=msg.dlc,
                data=msg.data,
            )
            self._writer.on_message_received(stamped)

    def on_message_received(self, msg: can.Message) -> None:
        """As a bus listener: what it hears is received."""
        self.write(msg, rx=True)

    def stop(self) -> None:
        with self._lock:
            self._writer.stop()


def latency_figures(seconds: list[float]) -> dict[str, float | None]:
    """``p50``, ``p99`` and ``max`` of latencies given in s, in us (``None`` without any)."""
    lat = np.asarray(seconds) * 1e6
    if not lat.size:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(lat, [50, 99]).tolist()
    return {"p50": p50, "p99": p99, "max": float(lat.max())}


class Serving(Protocol):
    """An emulator: serves a bus until ``stop`` is set, calling ``on_ready`` once it does."""

    def serve(
        self, stop: threading.Event, duration: float | None = None, on_ready: Callable[[], None] | None = None
    ) -> None: ...


@contextmanager
def serving(emulator: Serving, name: str) -> Iterator[None]:
    """``emulator`` serving in a thread of this process (a ``virtual`` bus is one process's)
    for the block; stopped and joined on leaving it."""
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(target=emulator.serve, args=(stop, None, ready.set), name=name, daemon=True)
    thread.start()
    ready.wait(5.0)
    try:
        yield
    finally:
        stop.set()
        thread.join(5.0)


def frame_bits(data_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Bits on the wire of a classic CAN frame: (no stuffing, worst case).

    47 bits of framing (67 with a 29-bit ID) + 8 per data byte; worst-case bit stuffing adds
    one bit per four of the 34 + 8n stuffable bits (54 + 8n with a 29-bit ID; ISO 11898-1).
    """
    framing, stuffable = (67, 54) if extended else (47, 34)
    bare = framing + 8 * data_bytes
    return bare, bare + (stuffable + 8 * data_bytes - 1) // 4


def bus_load(config: CanConfig, command_rate_hz: float) -> dict[str, float]:
    """Bus load (%) of one command and one status stream at their rates."""
    smap = signal_map_of(config)
    streams = [
        (smap.command.message.length, command_rate_hz),
        (smap.status.message.length, 1.0 / config.status_period),
    ]
    best = sum(frame_bits(n, smap.extended)[0] * rate for n, rate in streams)
    worst = sum(frame_bits(n, smap.extended)[1] * rate for n, rate in streams)
    return {
        "frames_per_s": sum(rate for _, rate in streams),
        "load_percent_min": 100.0 * best / config.bitrate,
        "load_percent_worst": 100.0 * worst / config.bitrate,
    }


@dataclass
class Receiver:
    """Validates frames of one part (``"command"`` or ``"status"``) of a signal map: ID (for
    J1939: PGN and source address), length, ranges, checksum, rolling counter.

    ``rejected`` counts refusals by reason; ``lost`` counts frames missing between counters.
    """

    part_name: str
    frame_id: int
    signal_map: SignalMap | None = None  # default: the actuator map
    rejected: Counter[str] = field(default_factory=Counter)
    accepted: int = 0
    lost: int = 0
    _last_counter: int | None = None

    def __post_init__(self) -> None:
        if self.signal_map is None:
            self.signal_map = signal_map_of(CanConfig())
        self.part: MessageMap = getattr(self.signal_map, self.part_name)
        self.message = self.part.message
        # Ranges as the DBC states them (a field's bits may hold more): out of range is refused.
        self._ranges = [(s.name, *_stated_range(s)) for s in self.message.signals]
        self._modulus = self.part.counter_modulus if self.part.counter is not None else 0

    def accept(self, msg: can.Message) -> dict[str, float] | None:
        """The decoded signals of a valid frame, else ``None`` (and the reason counted)."""
        assert self.signal_map is not None
        if (
            msg.is_remote_frame
            or msg.is_error_frame
            or not self.signal_map.matches(self.part_name, msg, self.frame_id)  # type: ignore[arg-type]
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
        checksum = self.part.checksum
        if checksum is not None and msg.data[checksum.byte] != checksum.compute(bytes(msg.data)):
            self.rejected["checksum"] += 1
            return None
        for name, low, high in self._ranges:
            v = values[name]
            if v < low or v > high:
                self.rejected["range"] += 1
                return None
        if self.part.counter is not None:
            counter = int(values[self.part.counter])
            last = self._last_counter
            self._last_counter = counter
            if last is not None:
                if counter == last:
                    self.rejected["repeated_counter"] += 1
                    return None
                gap = (counter - last) % self._modulus - 1
                if gap:
                    self.lost += gap
                    self.rejected["skipped_counter"] += 1
                    return None
        self.accepted += 1
        return values

    def reset(self) -> None:
        self._last_counter = None


def _stated_range(sig: Any) -> tuple[float, float]:
    return (
        -math.inf if sig.minimum is None else float(sig.minimum),
        math.inf if sig.maximum is None else float(sig.maximum),
    )


def encode_command(
    config: CanConfig, voltage: float, enable: bool, clear_faults: bool, counter: int
) -> can.Message:
    """A command frame of ``config``'s map; the voltage is limited to the DBC's range first."""
    return signal_map_of(config).encode_command(voltage, enable, clear_faults, counter, config.command_id)


def encode_status(
    config: CanConfig,
    position: float,
    current: float,
    faults: Fault,
    enabled: bool,
    counter: int,
    command_counter: int,
) -> can.Message:
    """A status frame of ``config``'s map; position and current limited to the DBC's ranges."""
    return signal_map_of(config).encode_status(
        position, current, faults, enabled, counter, command_counter, config.status_id
    )
