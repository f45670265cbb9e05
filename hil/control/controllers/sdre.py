"""``sdre``: the classic SDRE, an algebraic Riccati equation solved every period (the baseline the
paper's method is fast against)."""

from __future__ import annotations

import numpy as np

from drivers.base import ANY_INTERFACE
from drivers.plant import Limits, PlantParams
from hil.config import ControllerConfig, Move, Weights
from hil.control.base import CONTROLLERS, SDCModel, actuator_sdc
from hil.control.riccati import care, check_controllable


class ClassicSDRE:
    """Classic SDRE: the algebraic Riccati equation of ``A1 + A2(x_hat)`` solved every period.

    It minimises an infinite-horizon cost, so it knows no ``t_f``; it needs a position weight
    in ``Q`` (``sdre_position_weight``), or the integrator is undetectable and it never moves.
    """

    name = "sdre"

    def __init__(self, sdc: SDCModel, weights: Weights, position_weight: float) -> None:
        check_controllable(sdc.A1, sdc.B)
        self.sdc = sdc
        self.R = weights.R
        self.Q = weights.Q + np.diag([position_weight, 0.0, 0.0])
        self.Rinv_BT = np.linalg.solve(weights.R, sdc.B.T)
        self._x_ref = np.zeros(3)

    def plan(self, move: Move, x_hat: np.ndarray) -> None:
        self._x_ref = np.array([move.target, 0.0, 0.0])

    def command(self, t: float, x_hat: np.ndarray) -> float:
        A = self.sdc.A1 + self.sdc.A2(x_hat)
        P = care(A, self.sdc.B, self.Q, self.R)
        return float(-(self.Rinv_BT @ P @ (x_hat - self._x_ref))[0])


@CONTROLLERS.register(
    "sdre", "classic SDRE: the ARE of A1 + A2(x) solved every period (infinite horizon)", ANY_INTERFACE
)
def sdre(
    params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits
) -> ClassicSDRE:
    """The classic SDRE with ``sdre_position_weight`` in ``Q``."""
    return ClassicSDRE(actuator_sdc(params, config.sdc_v_min), config.weights, config.sdre_position_weight)


#: An ARE every period (~0.4 ms): a nominal move costs seconds, a scan of them minutes.
sdre.solves_each_period = True  # type: ignore[attr-defined]
