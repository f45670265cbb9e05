"""The device-abstraction layer: what the loop may ask of a drive, and nothing more.

Life cycle, as ros2_control's hardware interface: ``open`` -> ``enable`` -> (``command`` /
``read``)* -> ``disable`` -> ``close``. A drive that is disabled applies no voltage and its
brake holds the stroke.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import NamedTuple, Protocol, runtime_checkable


class Fault(enum.IntFlag):
    """Faults a drive reports, as bits (the CAN status frame carries the same bits)."""

    NONE = 0
    OVERCURRENT = 1  # the slip clutch released: current beyond its limit
    END_STOP = 2  # the stroke is at an end stop
    WATCHDOG = 4  # no valid command in time: the drive stopped itself
    UNDERVOLTAGE = 8
    COMMAND_REJECTED = 16  # a command out of range or with a bad counter
    STATUS_TIMEOUT = 32  # bench side: no fresh status from the drive
    BUS_ERROR = 64  # bench side: the bus reported an error


class Measurement(NamedTuple):
    """What a drive reports.

    Attributes
    ----------
    t : when the position was sampled, on the loop's clock (s).
    position : measured stroke position (m).
    current : measured motor current (A), or ``None`` where the drive does not measure it.
    faults : active faults.
    age : how old the sample is when read (s).
    """

    t: float
    position: float
    current: float | None
    faults: Fault = Fault.NONE
    age: float = 0.0


class DriveError(RuntimeError):
    """A drive cannot go on (lost, bus-off, stale status): the run stops safely."""


@runtime_checkable
class Drive(Protocol):
    """A voltage-commanded actuator drive."""

    name: str

    def open(self) -> None: ...

    def close(self) -> None: ...

    def enable(self) -> None: ...

    def disable(self) -> None: ...

    def command(self, voltage: float) -> None:
        """Apply ``voltage`` (V) from now until the next command (zero-order hold)."""

    def read(self) -> Measurement:
        """The latest measurement."""


@runtime_checkable
class TrueStateSource(Protocol):
    """A drive that knows the true plant state (simulation): for ``--estimator none`` and for
    reporting estimation errors."""

    def true_state(self) -> tuple[float, float, float]: ...


TimeSource = Callable[[], float]
