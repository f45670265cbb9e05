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
from drivers.current_loop import CurrentLoop, DriveConfig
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
    drive : DriveConfig, optional
        With ``interface = "current"`` the drive takes a current set-point (A), limited to
        ``max_current``, and closes a PI current loop on the motor (:class:`CurrentLoop`).
    account_energy : bool
        Keep the energy balance (:meth:`energy`).
    """

    name = "sim"

    def __init__(
        self,
        params: PlantParams,
        limits: Limits,
        sensor: SensorConfig,
        dt: float,
        now: TimeSource,
        x0: tuple[float, float, float] = (0.0, 0.0, 0.0),
        substeps: int = 20,
        drive: DriveConfig | None = None,
        account_energy: bool = True,
    ) -> None:
        super().__init__()
        self.params = params
        self.limits = limits
        self.sensor = sensor
        self.dt = dt
        self._now = now
        self.drive_config = drive or DriveConfig()
        current = self.drive_config.interface == "current"
        self.interface = CommandInterface.CURRENT if current else CommandInterface.VOLTAGE
        steps = CurrentLoop.step_lengths(dt, self.drive_config, substeps) if current else (dt, dt / substeps)
        # The energy balance costs ~5 us a step; an emulator, which reports none, goes without.
        self.ledger: EnergyLedger | None = EnergyLedger(params, x0, steps) if account_energy else None
        self._substeps = substeps
        self._plant = self._stepper()
        if isinstance(self._plant, CurrentLoop):
            self._plant.reset(x0[2], x0[1])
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
        v_max = self.command_limit
        self._u = min(max(voltage, -v_max), v_max) if self._enabled else 0.0

    def _stepper(self) -> PlantIntegrator | CurrentLoop:
        """The plant's integrator, behind the drive's current loop where it closes one; sets
        ``command_limit``, what ``command`` saturates to: the supply (V) or the current limit
        (A). (Kept, not a property: ``command`` runs every period, ``_stepper`` when the plant
        changes.)"""
        current = self.interface is CommandInterface.CURRENT
        self.command_limit = self.drive_config.max_current if current else self.limits.supply_voltage
        if current:
            return CurrentLoop(
                self.params, self.limits, self.dt, self.drive_config, self._substeps, self.ledger
            )
        plant = PlantIntegrator(self.params, self.limits, self.dt, self._substeps)
        plant.ledger = self.ledger
        return plant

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
        old = self._plant
        self._plant = self._stepper()
        if isinstance(old, CurrentLoop) and isinstance(self._plant, CurrentLoop):
            self._plant.integral = old.integral  # the drive's loop goes on; only the motor changed
        if self.ledger is not None:
            self.ledger.replant(self.params)  # from now on the energies are the changed plant's
        v_max = self.command_limit
        self._u = min(max(self._u, -v_max), v_max)

    # Simulation extras -----------------------------------------------------------------
    def true_state(self) -> tuple[float, float, float]:
        self._advance()
        return self._x

    def energy(self) -> dict[str, float]:
        """The energy balance of the run so far (J), exact over every period
        (:class:`~drivers.plant.EnergyLedger`)."""
        self._advance()
        if self.ledger is None:
            raise RuntimeError("this simulated drive keeps no energy balance (account_energy=False)")
        return self.ledger.report(self._x)

    @property
    def applied_voltage(self) -> float:
        """The terminal voltage (V): the command, or the current loop's last output."""
        if isinstance(self._plant, CurrentLoop):
            return self._plant.voltage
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
        setup.params, setup.limits, setup.sensor, setup.dt, setup.now, setup.x0, setup.substeps, setup.drive
    )
    yield DriveHandle(sim, sim)


DRIVES.register("sim", "the simulated actuator: the paper's model integrated between commands")(
    DriveKind(_start, knows_truth=True)
)
