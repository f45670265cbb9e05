"""Fault injection: time-triggered (or position-triggered) events from a scenario's ``[[faults]]``.

They are applied by the bench between the drive and the loop (:class:`FaultyDrive`), so the
same scenario runs on the simulated and on the CAN drive:

- sensor (on every measurement): ``sensor-noise`` (``std``, m), ``sensor-quantisation``
  (``step``, m), ``sensor-bias`` (``value``, m), ``sensor-drift`` (``rate``, m/s),
  ``sensor-stuck``, ``sensor-dropout`` (no new samples), ``sensor-spikes`` (``amplitude`` m,
  ``probability`` per sample);
- measurement timing: ``measurement-delay`` (``delay``, s), ``measurement-jitter`` (``jitter``,
  s, uniform), ``status-loss`` (``probability`` of a lost status frame), ``status-late``
  (``probability``, ``delay``);
- plant (need the simulated plant: ``--drive sim``, or the in-process emulator of a
  ``virtual`` bus): ``load-step`` (``force``, N, opposing +x), ``friction-increase``
  (``factor`` on Fc, Fm, beta), ``end-stop-early`` (``position``, m: an obstruction),
  ``clutch-release`` (``current``, A), ``supply-sag`` (``voltage``, V);
- software: ``controller-nan``, ``estimator-nan`` (NaN out of the controller or estimator).

Each event has ``t`` (start, s; default 0) and ``duration`` (s; default: to the end), or a
trigger ``when_position_below`` / ``when_position_above`` (m, on the true position where the
drive knows it, else the measured one) instead of ``t``.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from drivers.base import Drive, Measurement
from drivers.plant import Limits, PlantParams
from hil.tomlcheck import Table

SENSOR = (
    "sensor-noise",
    "sensor-quantisation",
    "sensor-bias",
    "sensor-drift",
    "sensor-stuck",
    "sensor-dropout",
    "sensor-spikes",
)
TIMING = ("measurement-delay", "measurement-jitter", "status-loss", "status-late")
PLANT = ("load-step", "friction-increase", "end-stop-early", "clutch-release", "supply-sag")
SOFTWARE = ("controller-nan", "estimator-nan")
KINDS = SENSOR + TIMING + PLANT + SOFTWARE
#: Parameters of each kind (name -> default; None: required).
PARAMETERS: dict[str, dict[str, float | None]] = {
    "sensor-noise": {"std": None},
    "sensor-quantisation": {"step": None},
    "sensor-bias": {"value": None},
    "sensor-drift": {"rate": None},
    "sensor-stuck": {},
    "sensor-dropout": {},
    "sensor-spikes": {"amplitude": None, "probability": 0.05},
    "measurement-delay": {"delay": None},
    "measurement-jitter": {"jitter": None},
    "status-loss": {"probability": None},
    "status-late": {"probability": None, "delay": None},
    "load-step": {"force": None},
    "friction-increase": {"factor": None},
    "end-stop-early": {"position": None},
    "clutch-release": {"current": None},
    "supply-sag": {"voltage": None},
    "controller-nan": {},
    "estimator-nan": {},
}


@dataclass(frozen=True, slots=True)
class FaultEvent:
    """One injected fault (SI units)."""

    kind: str
    t: float = 0.0
    duration: float = math.inf
    params: dict[str, float] = field(default_factory=dict)
    when_position_below: float | None = None
    when_position_above: float | None = None

    @property
    def triggered_by_position(self) -> bool:
        return self.when_position_below is not None or self.when_position_above is not None


def parse_faults(tables: list[Table]) -> tuple[FaultEvent, ...]:
    events = []
    for t in tables:
        kind = t.string("kind", choices=KINDS)
        params = {}
        for name, default in PARAMETERS[kind].items():
            params[name] = t.number(
                name,
                default,
                nonnegative=name
                in (
                    "std",
                    "step",
                    "probability",
                    "delay",
                    "jitter",
                    "amplitude",
                    "factor",
                    "current",
                    "voltage",
                ),
            )
        if "probability" in params and params["probability"] > 1.0:
            raise t.error(t.key_name("probability"), "must be at most 1")
        below = t.number("when_position_below") if t.has("when_position_below") else None
        above = t.number("when_position_above") if t.has("when_position_above") else None
        if (below is not None or above is not None) and t.has("t"):
            raise t.error(t.key_name("t"), "give t or a when_position_* trigger, not both")
        event = FaultEvent(
            kind=kind,
            t=t.number("t", 0.0, nonnegative=True),
            duration=t.number("duration", math.inf, positive=True) if t.has("duration") else math.inf,
            params=params,
            when_position_below=below,
            when_position_above=above,
        )
        t.done()
        events.append(event)
    return tuple(events)


class PlantHandle(Protocol):
    """What plant faults need of a simulated plant."""

    params: PlantParams
    limits: Limits
    load_force: float

    def set_plant(self, params: PlantParams | None = None, limits: Limits | None = None) -> None: ...

    def true_state(self) -> tuple[float, float, float]: ...


@dataclass
class _Active:
    event: FaultEvent
    started: float | None = None
    ended: bool = False
    anchor: float = 0.0  # the stuck value


class FaultInjector:
    """Turns fault events on and off by time (or position) and applies their effects."""

    def __init__(self, events: tuple[FaultEvent, ...], plant: PlantHandle | None, seed: int = 7) -> None:
        if plant is None and any(e.kind in PLANT for e in events):
            raise ValueError(
                "plant faults need the simulated plant (--drive sim, or --drive can on a virtual bus)"
            )
        self.events = [_Active(e) for e in events]
        self.plant = plant
        self._nominal = (plant.params, plant.limits) if plant is not None else None
        self.rng = np.random.default_rng(seed)
        self.log: list[tuple[float, str, str]] = []  # (t, kind, "start" | "end")

    def active(self, kind: str) -> _Active | None:
        for a in self.events:
            if a.event.kind == kind and a.started is not None and not a.ended:
                return a
        return None

    def update(self, t: float, position: float) -> None:
        """Start and end events at time ``t`` (position: for triggers)."""
        changed = False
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
                    self.log.append((t, e.kind, "start"))
                    changed |= e.kind in PLANT
            elif not a.ended and t >= a.started + e.duration - 1e-12:
                a.ended = True
                self.log.append((t, e.kind, "end"))
                changed |= e.kind in PLANT
        if changed:
            self._apply_plant()

    def _apply_plant(self) -> None:
        assert self.plant is not None and self._nominal is not None
        params, limits = self._nominal
        load = 0.0
        for a in self.events:
            if a.started is None or a.ended:
                continue
            e, p = a.event, a.event.params
            if e.kind == "load-step":
                load += p["force"]
            elif e.kind == "friction-increase":
                params = dataclasses.replace(
                    params,
                    Fc=params.Fc * p["factor"],
                    Fm=params.Fm * p["factor"],
                    beta=params.beta * p["factor"],
                )
            elif e.kind == "end-stop-early":
                limits = (
                    dataclasses.replace(limits, stroke_min=p["position"])
                    if p["position"] < self.plant.true_state()[0]
                    else dataclasses.replace(limits, stroke_max=p["position"])
                )
            elif e.kind == "clutch-release":
                limits = dataclasses.replace(limits, clutch_current=p["current"])
            elif e.kind == "supply-sag":
                limits = dataclasses.replace(limits, supply_voltage=p["voltage"])
        self.plant.load_force = load
        self.plant.set_plant(params, limits)


class FaultyDrive:
    """A :class:`~drivers.base.Drive` with the scenario's faults between it and the loop."""

    def __init__(self, drive: Drive, injector: FaultInjector, now: object) -> None:
        self.inner = drive
        self.injector = injector
        self.name = drive.name
        self._now = now
        self._history: collections.deque[Measurement] = collections.deque(maxlen=2000)
        self._last: Measurement | None = None

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def enable(self) -> None:
        self.inner.enable()

    def disable(self) -> None:
        self.inner.disable()

    def command(self, voltage: float) -> None:
        self.inner.command(voltage)

    def true_state(self) -> tuple[float, float, float]:
        return self.inner.true_state()  # type: ignore[attr-defined]

    def read(self) -> Measurement:
        m = self.inner.read()
        inj = self.injector
        truth = getattr(self.inner, "true_state", None)
        inj.update(self._now(), truth()[0] if truth is not None else m.position)  # type: ignore[operator]
        self._history.append(m)
        m = self._timing(m)
        m = self._sensor(m)
        self._last = m
        return m

    def _timing(self, m: Measurement) -> Measurement:
        inj = self.injector
        delay = 0.0
        if a := inj.active("measurement-delay"):
            delay += a.event.params["delay"]
        if a := inj.active("measurement-jitter"):
            delay += float(inj.rng.uniform(0.0, a.event.params["jitter"]))
        if (a := inj.active("status-late")) and inj.rng.random() < a.event.params["probability"]:
            delay += a.event.params["delay"]
        if delay > 0.0:
            m = self._sample_before(m.t - delay)
        if (
            (a := inj.active("status-loss"))
            and self._last is not None
            and inj.rng.random() < a.event.params["probability"]
        ):
            return self._last
        if inj.active("sensor-dropout") and self._last is not None:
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
        if a := inj.active("sensor-stuck"):
            z = a.anchor
        if a := inj.active("sensor-bias"):
            z += a.event.params["value"]
        if a := inj.active("sensor-drift"):
            z += a.event.params["rate"] * (m.t - (a.started or 0.0))
        if a := inj.active("sensor-noise"):
            z += a.event.params["std"] * float(inj.rng.standard_normal())
        if (a := inj.active("sensor-spikes")) and inj.rng.random() < a.event.params["probability"]:
            z += a.event.params["amplitude"] * (1.0 if inj.rng.random() < 0.5 else -1.0)
        if a := inj.active("sensor-quantisation"):
            step = a.event.params["step"]
            z = round(z / step) * step if step else z
        return m._replace(position=z)


class FaultyController:
    """Wraps a controller; NaN out while ``controller-nan`` is active."""

    def __init__(self, inner: object, injector: FaultInjector) -> None:
        self.inner = inner
        self.injector = injector
        self.name = inner.name  # type: ignore[attr-defined]

    def plan(self, move: object, x_hat: np.ndarray) -> None:
        self.inner.plan(move, x_hat)  # type: ignore[attr-defined]

    def command(self, t: float, x_hat: np.ndarray) -> float:
        u = self.inner.command(t, x_hat)  # type: ignore[attr-defined]
        return math.nan if self.injector.active("controller-nan") else u


class FaultyEstimator:
    """Wraps an estimator; a NaN state while ``estimator-nan`` is active."""

    def __init__(self, inner: object, injector: FaultInjector) -> None:
        self.inner = inner
        self.injector = injector
        self.name = inner.name  # type: ignore[attr-defined]

    def predict(self, u: float) -> None:
        self.inner.predict(u)  # type: ignore[attr-defined]

    def update(self, z: float) -> None:
        self.inner.update(z)  # type: ignore[attr-defined]

    @property
    def state(self) -> np.ndarray:
        x = self.inner.state  # type: ignore[attr-defined]
        return np.full(3, math.nan) if self.injector.active("estimator-nan") else x
