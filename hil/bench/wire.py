"""A CAN cable that misbehaves on purpose: the bench on one side, the drive on the other, and
faults in between (``hil wire``).

The wire is a process of its own. On the bench's side it is a client of the bench's bus (a
python-can-remote server, or any python-can bus); on the drive's side it serves a bus of its
own, python-can-remote on ``127.0.0.1:PORT``, to which the drive (``hil emulate``, or a
device written elsewhere) connects. Every frame crosses it, each way in a thread of its own,
and each fault of the plan acts on the frames of its direction within its window:

- ``drop``: frames are lost (``every``: one in so many);
- ``delay``: frames arrive ``delay_s`` later (``every``: one in so many), in order;
- ``reorder``: a frame is held back and sent after the next one;
- ``corrupt``: byte ``byte`` of a frame is XORed with ``xor`` (a CRC error, an alive-counter
  skip);
- ``cut``: nothing crosses, either way (a cable pulled), for ``duration_s`` or for ever;
- ``power-cut``: the drive's side goes dark for ever, and the process ``kill_pid`` (the drive),
  if given, is killed with SIGKILL, as a power cut takes the drive's state with it.

A window starts ``after_s`` after the first frame from the bench, or at the ``after_frame``-th
frame of its direction (counted from 1; a cut's, the bench's frames), and lasts ``duration_s``
(``None``: to the end). A plan is a TOML file of ``[[fault]]`` tables, read once, checked,
before the wire serves::

    [[fault]]
    kind = "delay"
    direction = "to-bench"    # to-bench (the drive's frames) | to-drive | both
    after_s = 1.0
    duration_s = 0.5
    delay_s = 0.0015
    ids = [0x181]             # only these frame IDs (default: all)

What crossed and what each fault did is counted, and written as one JSON line to stderr when
the wire stops, with the moment of a power cut on the monotonic clock (the system's, the same
in every process: a test compares it with when the bench stopped).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from drivers.units import FORBID_EXTRA, FieldError, count, quantity
from hil.bench.rig import WIRE_READY

#: Directions: the drive's frames go to the bench, the bench's to the drive.
TO_BENCH, TO_DRIVE = "to-bench", "to-drive"
#: How long a side's receive waits before it looks whether the wire stops (s).
RECV_SLICE = 0.005


@dataclass(frozen=True, slots=True)
class WireFault:
    """One fault of a wire's plan (a ``[[fault]]`` table).

    Attributes
    ----------
    kind : {"drop", "delay", "reorder", "corrupt", "cut", "power-cut"}
        What happens to the frames in the window.
    direction : {"to-bench", "to-drive", "both"}
        Whose frames: the drive's (to the bench), the bench's (to the drive), or both.
    after_s : float or None
        The window opens this long after the first frame from the bench (s).
    after_frame : int or None
        The window opens at this frame of its direction (counted from 1); with ``after_s``
        too, at whichever comes first.
    duration_s : float or None
        How long the window stays open (s); ``None``: to the end.
    every : int
        One frame in so many (``drop``, ``delay``, ``corrupt``, ``reorder``).
    delay_s : float
        ``delay``: how much later the frames arrive (s).
    byte, xor : int
        ``corrupt``: which byte, and the bits flipped in it.
    ids : tuple of int
        Only frames of these arbitration IDs (empty: all).
    kill_pid : int or None
        ``power-cut``: the drive's process, killed with SIGKILL when the power goes.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    kind: Literal["drop", "delay", "reorder", "corrupt", "cut", "power-cut"]
    direction: Literal["to-bench", "to-drive", "both"] = "both"
    after_s: Annotated[float, quantity("s", ge=0, le=3600)] | None = None
    after_frame: Annotated[int, count(ge=1)] | None = None
    duration_s: Annotated[float, quantity("s", gt=0, le=3600)] | None = None
    every: Annotated[int, count(ge=1)] = 1
    delay_s: Annotated[float, quantity("s", ge=0, le=10)] = 0.0
    byte: Annotated[int, count(le=63)] = 0
    xor: Annotated[int, count(ge=1, le=255)] = 0xFF
    ids: tuple[Annotated[int, count(le=0x1FFFFFFF)], ...] = ()
    kill_pid: Annotated[int, count(ge=2)] | None = None

    def __post_init__(self) -> None:
        if self.after_s is None and self.after_frame is None:
            object.__setattr__(self, "after_s", 0.0)
        if self.kind == "delay" and not self.delay_s:
            raise FieldError("delay_s", "a delay needs delay_s > 0")
        if self.kind in ("cut", "power-cut") and self.direction != "both":
            raise FieldError("direction", f"a {self.kind} stops both directions: leave direction out")
        if self.kind == "power-cut" and self.duration_s is not None:
            raise FieldError("duration_s", "a power cut lasts: the drive does not come back by itself")

    def acts_on(self, direction: str) -> bool:
        """Whether the fault touches frames going ``direction``."""
        return self.direction in (direction, "both")


def load_plan(path: Path) -> tuple[WireFault, ...]:
    """The faults of a plan file.

    Raises
    ------
    hil.config.ConfigError
        One line: the file cannot be read, or a fault is not one the wire can do.
    """
    from hil.config.toml import ConfigError, load_toml, validate

    document = load_toml(path)
    unknown = set(document) - {"fault"}
    if unknown:
        raise ConfigError(f"{path}: unknown table {sorted(unknown)[0]!r} (a plan has [[fault]] tables)")
    tables = document.get("fault", [])
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(f"{path}: fault: a list of [[fault]] tables")
    return tuple(validate(WireFault, t, path, f"fault[{n}]") for n, t in enumerate(tables))


class _Window:
    """A fault's window on one direction: open or not, for a frame of that direction."""

    def __init__(self, fault: WireFault) -> None:
        self.fault = fault
        self.opened: float | None = None
        self.matched = 0

    def open_for(self, now: float, origin: float | None, frame: int) -> bool:
        fault = self.fault
        if self.opened is None:
            by_time = fault.after_s is not None and origin is not None and now - origin >= fault.after_s
            by_frame = fault.after_frame is not None and frame >= fault.after_frame
            if not (by_time or by_frame):
                return False
            self.opened = now
        return fault.duration_s is None or now - self.opened < fault.duration_s


class Wire:
    """The two sides and the faults between them.

    Parameters
    ----------
    bench_bus, drive_bus : can.BusABC
        The bench's side and the drive's side.
    faults : tuple of WireFault
        The plan.
    now : callable
        The monotonic clock (s).
    """

    def __init__(
        self,
        bench_bus: Any,
        drive_bus: Any,
        faults: tuple[WireFault, ...],
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.buses = {TO_DRIVE: (bench_bus, drive_bus), TO_BENCH: (drive_bus, bench_bus)}
        self.faults = faults
        self._now = now
        self.origin: float | None = None  # the first frame from the bench
        self.frames: Counter[str] = Counter()  # frames seen, by direction
        self.crossed: Counter[str] = Counter()
        self.done: Counter[str] = Counter()  # what the faults did, "kind direction"
        self.dark = False  # a power cut: the drive's side is gone for ever
        self.cut_at: float | None = None  # when the power went (the clock's s)
        self._windows = {d: [_Window(f) for f in faults if f.acts_on(d)] for d in (TO_DRIVE, TO_BENCH)}
        self._cut = [_Window(f) for f in faults if f.kind in ("cut", "power-cut")]
        self._held: dict[str, Any] = {}  # reorder: the frame held back, by direction
        self._later: dict[str, deque[tuple[float, Any]]] = {TO_DRIVE: deque(), TO_BENCH: deque()}
        self._lock = threading.Lock()

    def _cut_now(self, now: float) -> bool:
        """A cut or a power cut is on (checked on every frame, whichever way it goes)."""
        for window in self._cut:
            # (counted in the bench's frames: a drive may talk before the bench starts)
            if window.open_for(now, self.origin, self.frames[TO_DRIVE]):
                if window.fault.kind == "power-cut" and not self.dark:
                    self.dark = True
                    self.cut_at = now
                    if window.fault.kill_pid is not None:
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(window.fault.kill_pid, signal.SIGKILL)
                return True
        return self.dark

    def carry(self, direction: str, msg: Any) -> None:
        """One frame arriving on its side: apply the plan, send what is left on the other."""
        now = self._now()
        with self._lock:
            if direction == TO_DRIVE and self.origin is None:
                self.origin = now
            self.frames[direction] += 1
            frame = self.frames[direction]
            if self._cut_now(now):
                self.done[f"cut {direction}"] += 1
                return
            delay = 0.0
            for window in self._windows[direction]:
                fault = window.fault
                if fault.kind in ("cut", "power-cut") or (fault.ids and msg.arbitration_id not in fault.ids):
                    continue
                if not window.open_for(now, self.origin, frame):
                    continue
                window.matched += 1
                if (window.matched - 1) % fault.every:
                    continue
                self.done[f"{fault.kind} {direction}"] += 1
                if fault.kind == "drop":
                    return
                if fault.kind == "corrupt" and fault.byte < len(msg.data):
                    data = bytearray(msg.data)
                    data[fault.byte] ^= fault.xor
                    msg.data = data
                elif fault.kind == "delay":
                    delay = max(delay, fault.delay_s)
                elif fault.kind == "reorder" and direction not in self._held:
                    self._held[direction] = msg
                    return
            later = self._later[direction]
            if delay or later:  # (in order: a frame is never sent before one delayed before it)
                due = max(now + delay, later[-1][0] if later else now)
                later.append((due, msg))
                return
        self._send(direction, msg)
        held = self._held.pop(direction, None)
        if held is not None:
            self._send(direction, held)

    def due(self, direction: str) -> None:
        """Send the delayed frames whose time has come."""
        while True:
            with self._lock:
                later = self._later[direction]
                if not later or later[0][0] > self._now():
                    return
                _, msg = later.popleft()
            self._send(direction, msg)

    def _send(self, direction: str, msg: Any) -> None:
        import can

        _, target = self.buses[direction]
        try:
            target.send(msg)
            self.crossed[direction] += 1
        except can.CanError:
            self.done[f"send failed {direction}"] += 1

    def report(self) -> dict[str, Any]:
        """What crossed the wire and what the faults did."""
        return {
            "frames": dict(self.frames),
            "crossed": dict(self.crossed),
            "faults": dict(self.done),
            "power_cut_at": self.cut_at,
        }


def _pump(wire: Wire, direction: str, stop: threading.Event) -> None:
    """One direction: receive on its side, carry across, send the delayed ones when due."""
    source, _ = wire.buses[direction]
    while not stop.is_set():
        try:
            msg = source.recv(RECV_SLICE)
        except Exception as exc:  # the side's bus is gone: the wire ends
            print(f"wire: {direction} side: {type(exc).__name__}: {exc}", file=sys.stderr)
            stop.set()
            return
        if msg is not None:
            wire.carry(direction, _copy(msg))  # (a corruption must not touch the sender's frame)
        wire.due(direction)


def _copy(msg: Any) -> Any:
    import can

    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        dlc=msg.dlc,
        data=bytes(msg.data),
    )


def serve_wire(bench_bus_spec: str, port: int, faults: tuple[WireFault, ...], stop: threading.Event) -> Wire:
    """Run a wire until ``stop`` is set (or a side's bus goes away), then write its report as
    one JSON line to stderr.

    The drive's side is a python-can-remote server on ``127.0.0.1:port`` over a ``virtual``
    channel of this process; the bench's side is a client of ``bench_bus_spec``.
    """
    from can_remote.server import RemoteServer

    from drivers.can_config import CanConfig
    from drivers.can_protocol import open_bus

    channel = f"wire-{os.getpid()}"
    server = RemoteServer("127.0.0.1", port, interface="virtual", channel=channel, preserve_timestamps=True)
    threading.Thread(target=server.serve_forever, name="wire-server", daemon=True).start()
    drive_bus = open_bus(CanConfig(bus=f"virtual:{channel}"), preserve_timestamps=True)
    bench_bus = open_bus(CanConfig(bus=bench_bus_spec))
    wire = Wire(bench_bus, drive_bus, faults)
    pumps = [
        threading.Thread(target=_pump, args=(wire, d, stop), name=f"wire-{d}", daemon=True)
        for d in (TO_DRIVE, TO_BENCH)
    ]
    for pump in pumps:
        pump.start()
    print(
        f"{WIRE_READY}: bench side {bench_bus_spec}, drive side remote:ws://127.0.0.1:{port}/",
        file=sys.stderr,
    )
    try:
        while not stop.wait(0.05):
            pass
    finally:
        stop.set()
        for pump in pumps:
            pump.join(1.0)
        server.shutdown()
        for bus in (bench_bus, drive_bus):
            with contextlib.suppress(Exception):  # a side already gone
                bus.shutdown()
        print(json.dumps({"wire": wire.report()}), file=sys.stderr)  # (however it stopped)
    return wire
