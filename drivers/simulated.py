"""The simulated drive: the paper's actuator model integrated between commands."""

from __future__ import annotations

import collections
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np
from pydantic import Field

from drivers.base import (
    DRIVES,
    CommandInterface,
    DriveBase,
    DriveHandle,
    DriveKind,
    DriveSetup,
    Fault,
    Measurement,
    TimeSource,
)
from drivers.plant import EnergyLedger, Limits, PlantIntegrator, PlantParams
from drivers.units import FORBID_EXTRA, count, quantity

#: The drive reports undervoltage below this fraction of its nominal supply.
UNDERVOLTAGE_FRACTION = 0.6


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """The position sensor (and current sense) of the simulated drive (``[sensor]``).

    Attributes
    ----------
    noise_std : float
        White position noise, standard deviation (m).
    resolution : float
        Position quantisation step (m); 0 for none.
    latency : float
        Age of a sample when it is read (s).
    current_noise_std : float
        Current-sense noise (A).
    measure_current : bool
        Whether the drive reports its current.
    seed : int
        Random seed, so simulated runs repeat exactly.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    noise_std: Annotated[float, quantity("m", ge=0, le=0.1)] = 10e-6
    resolution: Annotated[float, quantity("m", ge=0, le=0.1)] = 1e-6
    latency: Annotated[float, quantity("s", ge=0, le=0.5)] = 0.0
    current_noise_std: Annotated[float, quantity("A", ge=0, le=10.0)] = 0.01
    measure_current: Annotated[bool, Field(strict=True)] = True
    seed: Annotated[int, count()] = 1


class SimulatedDrive(DriveBase):
    """A drive whose actuator is :class:`~drivers.plant.PlantIntegrator`.

    The plant advances in whole control periods to the time source's ``now`` whenever the
    drive is read or commanded, so the same drive serves virtual time (the loop's clock
    jumps) and real time (the plant follows the wall clock).

    Parameters
    ----------
    params, limits : PlantParams, Limits
        The plant and its envelope; the drive saturates ``u`` to ``+-limits.supply_voltage``.
    sensor : SensorConfig
        Noise, quantisation, latency and current sensing.
    dt : float
        Integration period (s), normally the loop period.
    now : TimeSource
        The clock's time source (s).
    x0 : (float, float, float)
        Initial true state ``(x, v, i)`` (m, m/s, A).
    substeps : int
        Sub-steps around non-smooth events.
    """

    name = "sim"
    interface = CommandInterface.VOLTAGE

    def __init__(
        self,
        params: PlantParams,
        limits: Limits,
        sensor: SensorConfig,
        dt: float,
        now: TimeSource,
        x0: tuple[float, float, float] = (0.0, 0.0, 0.0),
        substeps: int = 20,
    ) -> None:
        super().__init__()
        self.params = params
        self.limits = limits
        self.sensor = sensor
        self.dt = dt
        self._now = now
        self._plant = PlantIntegrator(params, limits, dt, substeps)
        self._plant.ledger = self.ledger = EnergyLedger(params, x0, (dt, dt / substeps))
        self._substeps = substeps
        self.nominal_supply = limits.supply_voltage
        self._x = x0
        self._k = 0  # periods integrated; the plant's time is k dt
        self._u = 0.0
        self._enabled = False
        self._rng = np.random.default_rng(sensor.seed)
        self._noise: list[float] = []
        self.load_force = 0.0
        # Samples (t, x, i) kept for the sensor's latency.
        depth = max(2, math.ceil(sensor.latency / dt) + 2)
        self._history: collections.deque[tuple[float, float, float]] = collections.deque(
            [(0.0, x0[0], x0[2])], maxlen=depth
        )

    # Drive protocol --------------------------------------------------------------------
    def _open(self) -> None:
        self._k = round(self._now() / self.dt)

    def _enable(self) -> None:
        self._advance()
        self._enabled = True

    def _disable(self) -> None:
        self._advance()
        self._u = 0.0
        self._enabled = False

    def command(self, voltage: float) -> None:
        if not self._ready:
            raise self._not_ready("command")
        self._advance()
        v_max = self.limits.supply_voltage
        self._u = min(max(voltage, -v_max), v_max) if self._enabled else 0.0

    def read(self) -> Measurement:
        if not self._ready:
            raise self._not_ready("read")
        self._advance()
        t_now = self._k * self.dt
        t_sample = t_now - self.sensor.latency
        sample = self._history[-1]
        if self.sensor.latency:
            for entry in reversed(self._history):
                sample = entry
                if entry[0] <= t_sample + 1e-12:
                    break
        if not self._noise:
            # Drawn in blocks: one numpy call per 1000 reads instead of two per read.
            self._noise = self._rng.standard_normal(2000).tolist()
        position = sample[1]
        s = self.sensor
        if s.noise_std:
            position += s.noise_std * self._noise.pop()
        if s.resolution:
            position = round(position / s.resolution) * s.resolution
        current = None
        if s.measure_current:
            current = sample[2] + s.current_noise_std * self._noise.pop()
        return Measurement(sample[0], position, current, self.faults(), t_now - sample[0])

    @property
    def enabled(self) -> bool:
        return self._enabled

    def set_plant(self, params: PlantParams | None = None, limits: Limits | None = None) -> None:
        """Change the plant from now on (fault injection: friction, end stops, clutch, supply)."""
        self._advance()
        self.params = params or self.params
        self.limits = limits or self.limits
        self._plant = PlantIntegrator(self.params, self.limits, self.dt, self._substeps)
        self._plant.ledger = self.ledger
        self.ledger.replant(self.params)  # from now on the energies are the changed plant's
        v_max = self.limits.supply_voltage
        self._u = min(max(self._u, -v_max), v_max)

    # Simulation extras -----------------------------------------------------------------
    def true_state(self) -> tuple[float, float, float]:
        self._advance()
        return self._x

    def energy(self) -> dict[str, float]:
        """The energy balance of the run so far (J), exact over every period
        (:class:`~drivers.plant.EnergyLedger`)."""
        self._advance()
        return self.ledger.report(self._x)

    @property
    def applied_voltage(self) -> float:
        return self._u

    def faults(self) -> Fault:
        x, _, i = self._x
        limits = self.limits
        bits = 0  # plain ints: IntFlag's own "|" costs microseconds, and this runs every read
        if abs(i) > limits.clutch_current:
            bits |= Fault.OVERCURRENT.value
        if x <= limits.stroke_min or x >= limits.stroke_max:
            bits |= Fault.END_STOP.value
        if limits.supply_voltage < UNDERVOLTAGE_FRACTION * self.nominal_supply:
            bits |= Fault.UNDERVOLTAGE.value
        return Fault(bits) if bits else Fault.NONE

    def _advance(self) -> None:
        now = self._now()
        # Whole periods only: the plant is integrated on the loop's grid.
        while (self._k + 0.5) * self.dt <= now:
            self._x = self._plant.step(self._x, self._u, load_force=self.load_force, braked=not self._enabled)
            self._k += 1
            self._history.append((self._k * self.dt, self._x[0], self._x[2]))


@contextmanager
def _start(setup: DriveSetup) -> Iterator[DriveHandle]:
    sim = SimulatedDrive(
        setup.params, setup.limits, setup.sensor, setup.dt, setup.now, setup.x0, setup.substeps
    )
    yield DriveHandle(sim, sim)


DRIVES.register("sim", "the simulated actuator: the paper's model integrated between commands")(
    DriveKind(_start)
)
