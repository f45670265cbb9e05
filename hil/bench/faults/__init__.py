"""Fault injection: a scenario's ``[[faults]]`` applied between the drive and the loop.

The bench applies them between the drive and the loop (:class:`FaultyDrive`), so the same
scenario runs on the simulated and on the CAN drive. Each fault kind is one class in a module
of this package (``sensor``, ``timing``, ``plant``, ``software``), registered in
:data:`~hil.config.faults.FAULT_KINDS` with its parameters (a dataclass) and its effect (the
hooks of :class:`FaultKind` it overrides). Adding a kind is one class and one registration.

Each event has ``t`` (start, s; default 0) and ``duration`` (s; default: to the end), or a
trigger ``when_position_below`` / ``when_position_above`` (m, on the true position where the
drive knows it, else the measured one) instead of ``t``.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np

from drivers.base import Drive, DriveState, Measurement, PlantHandle, TrueStateSource
from drivers.plant import Limits, PlantParams
from drivers.units import FORBID_EXTRA
from estimators.base import Estimator
from hil.bench.clock import Clock
from hil.config import FAULT_KINDS, FaultEvent, Move
from hil.control import Controller

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


@dataclass
class PlantChange:
    """The plant as the active plant faults leave it: parameters, limits, load force (N)."""

    params: PlantParams
    limits: Limits
    load_force: float
    position: float  # the true position now (m), for faults that depend on the side


@dataclass
class Active:
    """One event's state: when it started, whether it ended, the value a stuck sensor holds."""

    event: FaultEvent
    started: float | None = None
    ended: bool = False
    anchor: float = 0.0


class FaultKind:
    """A fault kind: its parameters and the hooks through which it acts (all no-ops here).

    Subclasses set ``category`` and ``Params`` and override the hooks they need. Hooks of the
    same stage run in registration order, the first active event of each kind.
    """

    category: ClassVar[str] = ""
    Params: ClassVar[type[DataclassInstance]]

    @staticmethod
    def delay(params: dict[str, float], rng: np.random.Generator) -> float:
        """Extra age (s) of the sample the loop gets."""
        return 0.0

    @staticmethod
    def drops(params: dict[str, float], rng: np.random.Generator) -> bool:
        """``True``: the loop gets the previous sample again (nothing new arrived)."""
        return False

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        """The position the sensor reports (m), given what it would report, ``z``."""
        return z

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        """Change the plant (``change`` is modified in place)."""

    @staticmethod
    def command(u: float) -> float:
        """What the controller's output becomes (V)."""
        return u

    @staticmethod
    def estimate(x: np.ndarray) -> np.ndarray:
        """What the estimator's state becomes."""
        return x

    @staticmethod
    def stall(params: dict[str, float]) -> float:
        """Time (s) the loop loses when the event starts (a blocking call)."""
        return 0.0


def parameters(kind: str, **fields: Any) -> type[DataclassInstance]:
    """A fault kind's parameters as a frozen, validated dataclass.

    Parameters
    ----------
    kind : str
        The kind's name (names the class).
    **fields : Any
        ``name=annotation`` (required) or ``name=(annotation, default)``.
    """
    specs: list[Any] = []
    for name, spec in fields.items():
        specs.append(
            (name, spec[0], dataclasses.field(default=spec[1])) if isinstance(spec, tuple) else (name, spec)
        )
    title = "".join(part.title() for part in kind.split("-")) + "Params"
    return dataclasses.make_dataclass(
        title, specs, frozen=True, namespace={"__pydantic_config__": FORBID_EXTRA}
    )


NO_PARAMETERS = parameters("no")


def _overrides(kind: type[FaultKind], hook: str) -> bool:
    return getattr(kind, hook) is not getattr(FaultKind, hook)


class FaultInjector:
    """Turns fault events on and off by time (or position) and applies their effects.

    Parameters
    ----------
    events : tuple of FaultEvent
        The scenario's faults.
    plant : PlantHandle or None
        The simulated plant, for plant faults.
    seed : int
        Seed of the faults' random draws.
    end : float
        The run's end (s): an injected stall lasts at most until then.

    Raises
    ------
    ValueError
        Plant faults without a simulated plant.
    """

    def __init__(
        self,
        events: tuple[FaultEvent, ...],
        plant: PlantHandle | None,
        seed: int = 7,
        end: float = math.inf,
    ) -> None:
        self.kinds = {e.kind: cast(type[FaultKind], FAULT_KINDS.get(e.kind)) for e in events}
        if plant is None and any(k.category == "plant" for k in self.kinds.values()):
            raise ValueError(
                "plant faults need the simulated plant (--drive sim, or --drive can on a virtual bus)"
            )
        self.events = [Active(e) for e in events]
        self.end = end
        self.plant = plant
        self._nominal = (plant.params, plant.limits) if plant is not None else None
        self.rng = np.random.default_rng(seed)
        self.log: list[tuple[float, str, str]] = []  # (t, kind, "start" | "end")
        order = [n for n in FAULT_KINDS.names() if n in self.kinds]

        def having(hook: str) -> list[tuple[str, type[FaultKind]]]:
            return [(n, self.kinds[n]) for n in order if _overrides(self.kinds[n], hook)]

        self.delays, self.drops, self.positions = having("delay"), having("drops"), having("position")
        self.commands, self.estimates = having("command"), having("estimate")

    def active(self, kind: str) -> Active | None:
        """The first active event of ``kind``, or ``None``."""
        for a in self.events:
            if a.event.kind == kind and a.started is not None and not a.ended:
                return a
        return None

    def update(self, t: float, position: float) -> list[Active]:
        """Start and end events at time ``t`` (position: for triggers); returns those started."""
        changed = False
        started = []
        for a in self.events:
            e = a.event
            if a.started is None:
                if e.triggered_by_position:
                    hit = (e.when_position_below is not None and position < e.when_position_below) or (
                        e.when_position_above is not None and position > e.when_position_above
                    )
                else:
                    hit = t >= e.t - 1e-12
                if hit:
                    a.started = t
                    a.anchor = position
                    started.append(a)
                    self.log.append((t, e.kind, "start"))
                    changed |= self.kinds[e.kind].category == "plant"
            elif not a.ended and t >= a.started + e.duration - 1e-12:
                a.ended = True
                self.log.append((t, e.kind, "end"))
                changed |= self.kinds[e.kind].category == "plant"
        if changed:
            self._apply_plant()
        return started

    def _apply_plant(self) -> None:
        assert self.plant is not None and self._nominal is not None
        params, limits = self._nominal
        change = PlantChange(params, limits, 0.0, self.plant.true_state()[0])
        for a in self.events:
            if a.started is not None and not a.ended:
                self.kinds[a.event.kind].plant(a.event.params, change)
        self.plant.load_force = change.load_force
        self.plant.set_plant(change.params, change.limits)


class FaultyDrive:
    """A :class:`~drivers.base.Drive` with the scenario's faults between it and the loop."""

    def __init__(self, drive: Drive, injector: FaultInjector, clock: Clock) -> None:
        self.inner = drive
        self.injector = injector
        self.name = drive.name
        self.interface = drive.interface
        self._clock = clock
        self._truth = drive if isinstance(drive, TrueStateSource) else None
        self._history: collections.deque[Measurement] = collections.deque(maxlen=2000)
        self._last: Measurement | None = None

    @property
    def state(self) -> DriveState:
        return self.inner.state

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def enable(self) -> None:
        self.inner.enable()

    def disable(self) -> None:
        self.inner.disable()

    def command(self, value: float) -> None:
        self.inner.command(value)

    def read(self) -> Measurement:
        m = self.inner.read()
        inj = self.injector
        position = self._truth.true_state()[0] if self._truth is not None else m.position
        now = self._clock.now()
        for a in inj.update(now, position):
            # Bounded by the run: the simulated plant is integrated through the lost time.
            lost = min(inj.kinds[a.event.kind].stall(a.event.params), max(inj.end - now, 0.0))
            if lost:
                self._clock.sleep(lost)  # the read blocks: the loop stalls
        self._history.append(m)
        m = self._timing(m)
        m = self._sensor(m)
        self._last = m
        return m

    def _timing(self, m: Measurement) -> Measurement:
        inj = self.injector
        delay = 0.0
        for kind, spec in inj.delays:
            if a := inj.active(kind):
                delay += spec.delay(a.event.params, inj.rng)
        if delay > 0.0:
            m = self._sample_before(m.t - delay)
        if self._last is not None:
            for kind, spec in inj.drops:
                if (a := inj.active(kind)) and spec.drops(a.event.params, inj.rng):
                    return self._last
        return m

    def _sample_before(self, t: float) -> Measurement:
        for sample in reversed(self._history):
            if sample.t <= t + 1e-12:
                return sample
        return self._history[0]

    def _sensor(self, m: Measurement) -> Measurement:
        if self._last is not None and m is self._last:
            return m  # a stale sample stays what it was
        inj = self.injector
        z = m.position
        for kind, spec in inj.positions:
            if a := inj.active(kind):
                z = spec.position(z, a, m, inj.rng)
        return m._replace(position=z)


class FaultyController:
    """Wraps a controller; software faults act on its output."""

    def __init__(self, inner: Controller, injector: FaultInjector) -> None:
        self.inner = inner
        self.injector = injector
        self.name = inner.name

    def plan(self, move: Move, x_hat: np.ndarray) -> None:
        self.inner.plan(move, x_hat)

    def command(self, t: float, x_hat: np.ndarray) -> float:
        u = self.inner.command(t, x_hat)
        for kind, spec in self.injector.commands:
            if self.injector.active(kind):
                u = spec.command(u)
        return u


class FaultyEstimator:
    """Wraps an estimator; software faults act on its state."""

    def __init__(self, inner: Estimator, injector: FaultInjector) -> None:
        self.inner = inner
        self.injector = injector
        self.name = inner.name

    def predict(self, u: float) -> None:
        self.inner.predict(u)

    def update(self, z: float) -> None:
        self.inner.update(z)

    def brake(self) -> None:
        self.inner.brake()

    def reset(self, z: float) -> None:
        self.inner.reset(z)

    @property
    def state(self) -> np.ndarray:
        x = self.inner.state
        for kind, spec in self.injector.estimates:
            if self.injector.active(kind):
                x = spec.estimate(x)
        return x
