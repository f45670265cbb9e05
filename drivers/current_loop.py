"""Drives that close their own current loop: the ``[drive]`` table, the controller's model of
such a drive, and the inner PI loop that the simulated drive and the CiA 402 emulator run.

A servo drive in torque mode (CiA 402 CST) takes a current set-point ``i*`` (A) and closes the
current loop itself, many times per control period. The controller's plant is then the
mechanics with the current as input. The drive's current loop is modelled as a first-order lag
of the bench's bandwidth ``f_c`` (Hz), ``i' = w_c (i* - i)`` with ``w_c = 2 pi f_c``::

    x1' = x2
    M x2' = kf x3 - Ffric(x2) - F_load
    x3' = w_c (i* - x3)

This is eq. (1)-(5) with ``L = 1 / w_c``, ``R = 1`` and ``ke = 0`` (:func:`current_model`), so
every design of the voltage plant (the SDRE's tables, LQR, the KF, the physical bound, J*)
applies to it unchanged, with the drive's current limit in place of the supply
(:func:`current_limits`).

The simulated drive behind it is still the paper's motor: a discrete PI current loop at
``current_loop_rate`` drives the terminal voltage, saturated at the supply, with the gains that
cancel the winding's pole (``Kp = L w_c``, ``Ki = R w_c``) and back-EMF feed-forward ``ke v``;
unsaturated, the closed loop is the lag above (:class:`CurrentLoop`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

from drivers.plant import EnergyLedger, Limits, PlantIntegrator, PlantParams
from drivers.units import FORBID_EXTRA, FieldError, quantity

#: The largest share of the drive's peak current that the bench may command.
PEAK_MARGIN = 0.9


@dataclass(frozen=True, slots=True)
class DriveConfig:
    """``[drive]``: what the drive's command is, and its current loop where it closes one.

    Attributes
    ----------
    interface : {"voltage", "current"}
        What ``--drive sim`` takes: the terminal voltage (the paper's drive) or a current
        set-point to a current loop of its own. A CiA 402 drive always takes current; a mapped
        CAN drive takes what its map's set-point signal is.
    current_bandwidth : float
        Bandwidth of the drive's current loop (Hz): the controller's first-order lag.
    current_loop_rate : float
        Rate of the simulated drive's PI current loop (Hz).
    rated_current : float
        The motor's rated current (A): the unit (per mille) of CiA 402's torque and current
        objects (6071, 6073, 6077, 6078; written to 6075).
    max_current : float
        The current the bench may command (A), at most the clutch current: the controller's
        input limit of a current-commanded plant, in place of the supply.
    peak_current : float or None
        The drive's own peak current (A), where it limits or trips: written to 6073 (max
        current) and 6072 (max torque). ``max_current`` must stay at most
        :data:`PEAK_MARGIN` of it, so that a saturated command does not sit at the drive's
        trip point. ``None``: ``max_current / PEAK_MARGIN``.
    rated_torque : float
        The motor's rated torque (N m), written to 6076; torque and current are proportional,
        so 6071 per mille of it is the same per mille of the rated current.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    interface: Literal["voltage", "current"] = "voltage"
    current_bandwidth: Annotated[float, quantity("Hz", gt=0, le=20e3)] = 500.0
    current_loop_rate: Annotated[float, quantity("Hz", ge=100.0, le=200e3)] = 10e3
    rated_current: Annotated[float, quantity("A", gt=0, le=1000.0)] = 5.0
    max_current: Annotated[float, quantity("A", gt=0, le=1000.0)] = 10.0
    peak_current: Annotated[float, quantity("A", gt=0, le=1000.0)] | None = None
    rated_torque: Annotated[float, quantity("N m", gt=0, le=1e4)] = 0.1

    def __post_init__(self) -> None:
        if self.current_loop_rate < 2 * self.current_bandwidth:
            raise FieldError(
                "current_loop_rate",
                f"must be at least twice current_bandwidth ({2 * self.current_bandwidth:g} Hz)",
            )
        peak = self.drive_peak_current
        if self.peak_current is not None and self.max_current > PEAK_MARGIN * peak + 1e-12:
            raise FieldError(
                "max_current",
                f"{self.max_current:g} A leaves no margin below the drive's peak_current {peak:g} A: at "
                f"most {PEAK_MARGIN:.0%} of it ({PEAK_MARGIN * peak:g} A), or the saturated command "
                "sits at the drive's trip point",
            )
        if peak > 65.535 * self.rated_current:
            # 6073 is UNSIGNED16 per mille of 6075.
            key = "peak_current" if self.peak_current is not None else "max_current"
            raise FieldError(
                key, "the drive's peak must be at most 65.535 x rated_current (6073 is per mille)"
            )

    @property
    def drive_peak_current(self) -> float:
        """The drive's peak current (A): ``peak_current``, or ``max_current`` over the margin."""
        return self.peak_current if self.peak_current is not None else self.max_current / PEAK_MARGIN

    @property
    def omega_c(self) -> float:
        """The current loop's bandwidth (rad/s)."""
        return 2.0 * math.pi * self.current_bandwidth


def current_model(params: PlantParams, config: DriveConfig) -> PlantParams:
    """The controller's plant of a current-commanded drive: the mechanics of ``params`` with
    the current loop as a first-order lag (``L = 1/w_c``, ``R = 1``, ``ke = 0``), input ``i*`` (A).
    """
    return dataclasses.replace(params, L=1.0 / config.omega_c, R=1.0, ke=0.0)


def current_limits(limits: Limits, config: DriveConfig) -> Limits:
    """``limits`` with the drive's current limit as the input limit (``supply_voltage`` holds
    the input's bound, here in A)."""
    return dataclasses.replace(limits, supply_voltage=config.max_current)


class CurrentLoop:
    """The paper's motor behind a discrete PI current loop: steps of one control period under a
    current set-point, with the same signature as :meth:`PlantIntegrator.step`.

    Parameters
    ----------
    params, limits : PlantParams, Limits
        The physical plant; the loop's voltage saturates at ``limits.supply_voltage``.
    dt : float
        Control period (s).
    config : DriveConfig
        Bandwidth and rate of the loop.
    substeps : int
        Sub-steps per period around events (shared among the loop's own steps).
    ledger : EnergyLedger or None
        Energy accounting of the physical plant, or ``None``.
    """

    def __init__(
        self,
        params: PlantParams,
        limits: Limits,
        dt: float,
        config: DriveConfig,
        substeps: int = 20,
        ledger: EnergyLedger | None = None,
    ) -> None:
        self.h, sub_h = self.step_lengths(dt, config, substeps)
        self.steps = round(dt / self.h)
        self._plant = PlantIntegrator(params, limits, self.h, round(self.h / sub_h))
        self._plant.ledger = ledger
        self.kp = params.L * config.omega_c
        self.ki = params.R * config.omega_c
        self.ke = params.ke
        self.v_max = limits.supply_voltage
        self.integral = 0.0  # the PI's integral term (V)
        self.voltage = 0.0  # the last terminal voltage applied (V)

    @staticmethod
    def step_lengths(dt: float, config: DriveConfig, substeps: int) -> tuple[float, float]:
        """The (sub-)step lengths (s) the loop integrates with, for an :class:`EnergyLedger`."""
        steps = max(1, math.ceil(dt * config.current_loop_rate - 1e-9))
        h = dt / steps
        return h, h / max(1, math.ceil(substeps / steps))

    def reset(self, current: float = 0.0, speed: float = 0.0) -> None:
        """Start the integral where it holds ``current`` (A) at ``speed`` (m/s) in steady state."""
        self.integral = current * self._plant.p.R  # u = R i + ke v with no error
        self.voltage = self.integral + self.ke * speed

    def step(
        self,
        x: tuple[float, float, float],
        i_ref: float,
        *,
        load_force: float = 0.0,
        braked: bool = False,
    ) -> tuple[float, float, float]:
        """Advance ``(x, v, i)`` by one control period under the set-point ``i_ref`` (A)."""
        kp, ki, ke, v_max, h = self.kp, self.ki, self.ke, self.v_max, self.h
        step = self._plant.step
        for _ in range(self.steps):
            error = i_ref - x[2]
            u = kp * error + self.integral + ke * x[1]
            if u > v_max:
                u = v_max
            elif u < -v_max:
                u = -v_max
            else:
                # Conditional integration: no wind-up while the supply saturates the loop.
                self.integral += ki * h * error
            self.voltage = u
            x = step(x, u, load_force=load_force, braked=braked)
        return x
