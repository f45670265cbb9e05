"""The device-abstraction layer: the drive contract every backend meets, and the backends' registry.

Life cycle, as ros2_control's hardware components and CiA 402's state machine, written as a
table (:data:`TRANSITIONS`, in the manner of canopen's ``State402.TRANSITIONTABLE``)::

    UNCONFIGURED --open--> INACTIVE --enable--> ACTIVE --disable--> INACTIVE --close--> FINALIZED

``INACTIVE`` and ``ACTIVE`` are the states in which ``read`` and ``command`` may be called. A
drive that is not ``ACTIVE`` applies no voltage and its brake holds the stroke; ``close`` from
``ACTIVE`` disables first. A call in a state that does not allow it raises
:class:`DriveStateError`. As a context manager a drive opens on entry and on exit, whatever
ended the block, commands 0, disables and closes.

Command interfaces (:class:`CommandInterface`): what the value of ``command`` means. The
paper's drive takes the terminal voltage; a drive that closes its own current loop (a CiA 402
drive in torque mode) takes a current.
"""

from __future__ import annotations

import contextlib
import enum
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

from drivers.registry import Registry

if TYPE_CHECKING:
    from drivers.can_config import CanConfig
    from drivers.cia402_config import Cia402Config
    from drivers.current_loop import DriveConfig
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig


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
    DRIVE_FAULT = 128  # the drive reports a fault state of its own (a mapped drive's state signal)

    def describe(self) -> str:
        """The set bits in words (``"overcurrent, end stop"``; ``"none"``)."""
        words = [f.name.lower().replace("_", " ") for f in Fault if f and f in self and f.name]
        return ", ".join(words) or "none"


class Measurement(NamedTuple):
    """What a drive reports.

    Attributes
    ----------
    t : float
        When the position was sampled, on the loop's clock (s).
    position : float
        Measured stroke position (m).
    current : float or None
        Measured motor current (A), or ``None`` where the drive does not measure it.
    faults : Fault
        Active faults.
    age : float
        How old the sample is when read (s).
    codes : str
        The drive's own names of its active faults, as its DBC or EDS gives them
        (``"CHECKSUM_ERROR"``), beside the bench's fault bits; ``""`` for none.
    """

    t: float
    position: float
    current: float | None
    faults: Fault = Fault.NONE
    age: float = 0.0
    codes: str = ""


class DriveState(enum.Enum):
    """The life-cycle states of a drive (ros2_control's lifecycle)."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


class CommandInterface(enum.Enum):
    """What a drive's ``command(value)`` sets: the terminal voltage (V) or the current (A)."""

    VOLTAGE = "voltage"
    CURRENT = "current"


#: The ``interfaces`` of a controller or estimator that works on either kind of drive.
ANY_INTERFACE = tuple(i.value for i in CommandInterface)

S = DriveState
#: (state, call) -> the state after it. A pair that is not here raises DriveStateError.
TRANSITIONS: dict[tuple[DriveState, str], DriveState] = {
    (S.UNCONFIGURED, "open"): S.INACTIVE,
    (S.UNCONFIGURED, "close"): S.FINALIZED,
    (S.INACTIVE, "enable"): S.ACTIVE,
    (S.INACTIVE, "disable"): S.INACTIVE,
    (S.INACTIVE, "close"): S.FINALIZED,
    (S.ACTIVE, "enable"): S.ACTIVE,
    (S.ACTIVE, "disable"): S.INACTIVE,
    (S.ACTIVE, "close"): S.FINALIZED,
    (S.FINALIZED, "close"): S.FINALIZED,
}
#: The states in which ``read`` and ``command`` may be called.
READY = frozenset({S.INACTIVE, S.ACTIVE})


class DriveError(RuntimeError):
    """A drive cannot go on (lost, bus-off, stale status): the run stops safely."""


class DriveStateError(DriveError):
    """A call the drive's life-cycle state does not allow (``command`` before ``open``)."""


class DriveConnectionError(DriveError):
    """The drive cannot be reached: the bus does not open, or a frame cannot be sent."""


class DriveTimeoutError(DriveError):
    """The drive's status is older than its timeout (or never came)."""


class DriveLostError(DriveTimeoutError):
    """The drive answered, then stopped answering (a power cut, an emergency stop, a cable
    pulled): a run that fails, not a set-up to correct. Its message says when, on the loop's
    clock: ``the drive stopped answering at t = ... s: ...``."""


def lost_message(t: float | None, detail: str) -> str:
    """The line of a :class:`DriveLostError`: when the drive last answered, on the loop's clock
    (s; ``None``: before the loop's clock started, during the start-up), and how that shows."""
    when = f"at t = {t:.3f} s" if t is not None else "during the start-up"
    return f"the drive stopped answering {when}: {detail}"


@runtime_checkable
class Drive(Protocol):
    """An actuator drive, as the loop sees it.

    Attributes
    ----------
    name : str
        The registered backend name (``sim``, ``can``).
    interface : CommandInterface
        What ``command``'s value is.
    state : DriveState
        The life-cycle state.
    """

    name: str
    interface: CommandInterface

    @property
    def state(self) -> DriveState: ...

    def open(self) -> None:
        """Configure: connect, and read a first status. UNCONFIGURED -> INACTIVE.

        :raises DriveStateError: not UNCONFIGURED.
        :raises DriveConnectionError: the drive cannot be reached.
        :raises DriveTimeoutError: no first status in time.
        """

    def close(self) -> None:
        """Disable if active, then release the connection. Any state -> FINALIZED (idempotent).

        :raises DriveError: never for an already closed drive.
        """

    def enable(self) -> None:
        """Release the brake and apply commands from now on. INACTIVE -> ACTIVE.

        :raises DriveStateError: not INACTIVE or ACTIVE.
        """

    def disable(self) -> None:
        """Apply 0 and engage the brake. ACTIVE -> INACTIVE (idempotent while INACTIVE).

        :raises DriveStateError: not INACTIVE or ACTIVE.
        """

    def command(self, value: float) -> None:
        """Apply ``value`` (V, or A for a current interface) from now until the next command
        (zero-order hold); ignored (0 applied) while INACTIVE.

        :raises DriveStateError: not INACTIVE or ACTIVE.
        :raises DriveConnectionError: the command cannot be sent.
        """

    def read(self) -> Measurement:
        """The latest measurement.

        :raises DriveStateError: not INACTIVE or ACTIVE.
        :raises DriveTimeoutError: the latest status is older than the drive's timeout.
        """


class DriveBase:
    """The life cycle of :data:`TRANSITIONS` for a backend, and the context manager.

    A backend subclasses it and implements ``_open``, ``_close``, ``_enable``, ``_disable``,
    ``command`` and ``read`` (which raise :meth:`_not_ready` unless ``self._ready``).
    """

    name = "drive"
    interface = CommandInterface.VOLTAGE

    def __init__(self) -> None:
        self._state = DriveState.UNCONFIGURED
        self._ready = False  # state in READY, kept as a bool: read and command check it every period

    @property
    def state(self) -> DriveState:
        return self._state

    def _set_state(self, state: DriveState) -> None:
        self._state = state
        self._ready = state in READY

    def _transition(self, call: str) -> DriveState:
        after = TRANSITIONS.get((self._state, call))
        if after is None:
            raise self._not_ready(call)
        return after

    def _not_ready(self, call: str) -> DriveStateError:
        return DriveStateError(f"{self.name} drive: cannot {call} while {self._state.value}")

    def _run(self, call: str, action: Callable[[], None]) -> None:
        """Check ``call`` against the table, do it, then enter the state it leads to."""
        after = self._transition(call)
        action()
        self._set_state(after)

    def open(self) -> None:
        self._run("open", self._open)

    def close(self) -> None:
        after = self._transition("close")
        if self._state is DriveState.ACTIVE:
            self.disable()
        if self._state is not DriveState.FINALIZED:
            was_open = self._ready
            self._set_state(after)
            if was_open:
                self._close()

    def enable(self) -> None:
        self._run("enable", self._enable)

    def disable(self) -> None:
        self._run("disable", self._disable)

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _enable(self) -> None:
        pass

    def _disable(self) -> None:
        pass

    def __enter__(self) -> DriveBase:
        self.open()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._ready:
            with contextlib.suppress(DriveError):
                self.command(0.0)
        with contextlib.suppress(DriveError):
            self.close()

    def command(self, value: float) -> None:  # pragma: no cover - every backend overrides it
        raise NotImplementedError

    def read(self) -> Measurement:  # pragma: no cover - every backend overrides it
        raise NotImplementedError


@runtime_checkable
class TrueStateSource(Protocol):
    """A drive that knows the true plant state (simulation): for ``--estimator none`` and for
    reporting estimation errors."""

    def true_state(self) -> tuple[float, float, float]: ...


@runtime_checkable
class BusFigures(Protocol):
    """A drive on a bus: its figures and events, for ``metrics.json``'s ``can``."""

    def can_metrics(self) -> dict[str, Any]: ...


TimeSource = Callable[[], float]


@dataclass(frozen=True)
class DriveSetup:
    """What a backend may need to start: the plant (for simulated backends), the bus settings,
    the loop's period and clock, and where to put its logs.

    Attributes
    ----------
    params, limits, sensor : PlantParams, Limits, SensorConfig
        The simulated actuator.
    can : CanConfig
        The ``[can]`` settings, with the run's ``--bus``.
    dt : float
        The control period (s).
    now : TimeSource
        The loop's clock (s).
    x0 : (float, float, float)
        The simulated plant's initial state.
    substeps : int
        Plant sub-steps around events.
    log_dir : Path or None
        Where a backend writes its logs (``can.asc``).
    drive : DriveConfig or None
        The ``[drive]`` table (``None``: its defaults): the interface of a simulated drive,
        the current loop and limit.
    cia402 : Cia402Config or None
        The ``[cia402]`` table (``None``: its defaults).
    spin_s : float
        The loop's busy-wait before each tick (s): a period's work ends before it.
    """

    params: PlantParams
    limits: Limits
    sensor: SensorConfig
    can: CanConfig
    dt: float
    now: TimeSource
    x0: tuple[float, float, float]
    substeps: int
    log_dir: Path | None = None
    drive: DriveConfig | None = None
    cia402: Cia402Config | None = None
    spin_s: float = 0.0


class PlantHandle(Protocol):
    """A simulated plant that faults may change (friction, end stops, clutch, supply, load)."""

    params: PlantParams
    limits: Limits
    load_force: float

    def set_plant(self, params: PlantParams | None = None, limits: Limits | None = None) -> None: ...

    def true_state(self) -> tuple[float, float, float]: ...


class DriveHandle(NamedTuple):
    """A started backend: the drive, and the simulated plant behind it where there is one
    (for plant faults), else ``None``."""

    drive: Drive
    plant: PlantHandle | None


@dataclass(frozen=True)
class DriveKind:
    """A registered backend.

    Attributes
    ----------
    start : callable
        ``start(setup)`` -> a context manager of a :class:`DriveHandle`; leaving it stops
        what the backend started (an emulator thread).
    realtime : bool
        The backend runs on its own time, so the loop must run in real time.
    uses_bus : bool
        It talks over ``--bus``.
    check : callable or None
        ``check(can, limits, drive, cia402)``: what the backend refuses of the bench's tables
        before a bus opens (a map too narrow for the limits, a stroke beyond a position's
        bits); raises ``ValueError`` (one line).
    knows_truth : bool
        Its runs record the true state (``x``, ``v``, ``i``): a simulation.
    """

    start: Callable[[DriveSetup], AbstractContextManager[DriveHandle]]
    realtime: bool = False
    uses_bus: bool = False
    check: Callable[[CanConfig, Limits, DriveConfig | None, Cia402Config | None], None] | None = None
    knows_truth: bool = False


#: Drive backends by ``--drive`` name, found in the modules of ``drivers``; the built-in ones'
#: modules are named, so that ``--drive sim`` imports neither python-can nor canopen.
DRIVES: Registry[DriveKind] = Registry(
    "drive",
    discover=("drivers",),
    where={"sim": "drivers.simulated", "can": "drivers.can_drive", "cia402": "drivers.cia402"},
)
