"""Controllers on one interface: the paper's fast finite-time SDRE and its baselines.

All regulate the error ``e = x - x_ref`` with ``x_ref = [target, 0, 0]`` (at rest at the
target the stroke needs no current: static friction holds it). Because the first column of
``A1`` is zero and ``A2(x)`` acts on the speed only, ``A1 x = A1 e`` and ``A2(x) x = A2(x) e``:
the SDC form (11) holds unchanged in error coordinates.

Split of the work (what makes the paper's method fast): ``plan(move)`` once per move, where
the backward Riccati solve lives, and ``command(t, x_hat)`` every period, which is a table
look-up and a dot product.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.plant import Limits, PlantParams, friction_sdc, linear_matrices
from drivers.registry import Registry
from hil.config import Bench, ControllerConfig, Move
from hil.control.riccati import DesignError, check_controllable, check_weights, input_gain_matrix


class Controller(Protocol):
    """Computes the terminal voltage from the state estimate.

    Attributes
    ----------
    name : str
        The registered name (``fast-sdre``).
    """

    name: str

    def plan(self, move: Move, x_hat: np.ndarray) -> None:
        """Start (or re-plan) ``move`` from the estimate ``x_hat``; cheap enough for one period."""

    def command(self, t: float, x_hat: np.ndarray) -> float:
        """Voltage (V) to apply from ``t`` (s) for one period, unclamped."""


@dataclass(frozen=True)
class SDCModel:
    """A plant in the separated SDC form (11): ``x' = (A1 + A2(x)) x + B u``.

    ``a2_rows`` lists the rows in which ``A2`` may be non-zero; when ``K2 = G^+ A2`` has no
    support on them, ``K2`` is identically zero and is not evaluated in the loop.
    """

    A1: np.ndarray
    B: np.ndarray
    A2: Callable[[np.ndarray], np.ndarray]
    a2_rows: tuple[int, ...]


def actuator_sdc(params: PlantParams, v_min: float = 1e-3) -> SDCModel:
    """The paper's actuator (5) in SDC form; friction in the speed row (row 1, from 0)."""
    A1, B = linear_matrices(params)
    return SDCModel(A1, B, lambda x: friction_sdc(params, x, v_min), a2_rows=(1,))


def linear_sdc(params: PlantParams) -> SDCModel:
    """The linear part alone (``A2 = 0``): finite-horizon LQR on ``A1``."""
    A1, B = linear_matrices(params)
    return SDCModel(A1, B, lambda x: np.zeros((3, 3)), a2_rows=())


class ControllerFactory(Protocol):
    """Builds a controller for a plant and its ``[controller]`` settings.

    Parameters
    ----------
    params : PlantParams
        The plant.
    config : ControllerConfig
        Weights and gains.
    dt : float
        Control period (s).
    horizon : float
        Longest t_f (s) the run will ask for (finite-horizon designs tabulate up to it).
    limits : Limits
        The actuator's envelope: supply (V), clutch (A), stroke (m).
    """

    def __call__(
        self, params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits
    ) -> Controller: ...


class BatchController(Protocol):
    """A controller for ``N`` runs at once (a sweep's batch path), arrays of length ``N``.

    Built from each run's own :class:`Controller` (its design, its tables), so the batch form
    computes what the run's controller would. ``unsupported`` marks runs it cannot reproduce
    exactly (they are run again on the protocol loop).
    """

    unsupported: np.ndarray

    def plan(self, run: int, move: Move, x_hat: np.ndarray) -> None:
        """:meth:`Controller.plan` for run ``run`` (moves start in a few periods of a run)."""

    def command(self, t: float, x: np.ndarray, v: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Every run's voltage (V) from ``t`` (s), unclamped, from the estimates ``x, v, i``."""


class BatchControllerFactory(Protocol):
    """Builds the batch form from the runs' controllers (one per run, shared where equal)."""

    def __call__(self, controllers: list[Controller]) -> BatchController: ...


#: Controllers by ``--controller`` name: one module each in :mod:`hil.control.controllers`.
CONTROLLERS: Registry[ControllerFactory] = Registry("controller", discover=("hil.control.controllers",))
#: The controllers that have a batch form, by the same names (registered in the same module).
BATCH_CONTROLLERS: Registry[BatchControllerFactory] = Registry(
    "batch controller", discover=("hil.control.controllers",)
)


def plans_minimum_time(name: str) -> bool:
    """Whether controller ``name`` plans a ``tf = "min"`` move (its factory says
    ``plans_minimum_time = True``); the others track a fixed-t_f design and miss it."""
    return bool(getattr(CONTROLLERS.get(name), "plans_minimum_time", False))


def solves_each_period(name: str) -> bool:
    """Whether controller ``name`` solves an equation each period (its factory says
    ``solves_each_period = True``): its nominal moves cost seconds, so feasibility judges the
    run's own t_f and does not scan for the fastest."""
    return bool(getattr(CONTROLLERS.get(name), "solves_each_period", False))


def make_controller(
    name: str, params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits
) -> Controller:
    """Build the controller registered as ``name`` (see :class:`ControllerFactory`).

    Raises
    ------
    drivers.registry.UnknownNameError
        No controller of that name.
    """
    return CONTROLLERS.get(name)(params, config, dt, horizon, limits)


def check_design(bench: Bench) -> list[str]:
    """Design-time checks of a bench: (12) controllability of ``(A1, B)``, ``R`` positive
    definite; returns warnings (an indefinite ``Q`` or ``S``).

    Raises
    ------
    DesignError
        ``FILE: controller: MESSAGE``.
    """
    A1, B = linear_matrices(bench.plant)
    c = bench.controller
    try:
        check_controllable(A1, B)
        warnings = check_weights(c.Q, c.R, c.S)
        input_gain_matrix(B, c.R)
    except DesignError as exc:
        raise DesignError(f"{bench.source}: controller: {exc}") from None
    return warnings
