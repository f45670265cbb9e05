"""``friction-lqr``: a friction-aware finite-time controller, the exact optimum's policy on the
control grid.

The paper's fast SDRE is, for this actuator, the continuous finite-horizon LQR of the linear
part (K2 = 0): it ignores the Coulomb/Stribeck friction and the zero-order hold. This one keeps
the paper's virtues (one Riccati solve at design time, a table by time-to-go, feedback every
period) and removes both gaps:

- **the grid**: the gains ``K_n`` are those of the discrete finite-horizon LQR of cost (7) as
  the run computes it (``Q dt``, ``R dt``, ``S`` on the exact ZOH model), one backward
  recursion for the longest horizon; a move of ``n`` periods uses its last ``n`` rows;
- **the friction**: at each (re-)plan a feedforward ``f_k`` that is the LQR's exact answer to the
  friction of eq. (3) as a known disturbance along the move's predicted closed loop (three
  passes forward and backward, compiled: 0.26 ms for a 3 s move, within one period).

``u_k = -K_{N-k} (x_k - x_ref) - f_k`` during the move; after t_f the discrete LQR of ``Q +
diag(hold_position_weight, 0, 0)`` holds the target. On the true state this is the fixed point
that :mod:`hil.control.optimum` finds for J* (where the supply does not bind).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from drivers.base import ANY_INTERFACE
from drivers.cache import cached
from drivers.plant import Limits, PlantParams, linear_matrices, zoh_matrices
from hil.config import ControllerConfig, Move
from hil.control.base import CONTROLLERS
from hil.control.riccati import check_controllable, check_weights, riccati_gains

#: Forward-backward passes of the feedforward (the friction's fixed point: settled in three).
PASSES = 3


class FrictionLQR:
    """Discrete finite-horizon LQR on the ZOH grid with a friction feedforward.

    Parameters
    ----------
    params : PlantParams
        The model (the controller's: ``[plant]``).
    config : ControllerConfig
        Weights of cost (7) and the holding weight.
    dt : float
        Control period (s).
    horizon : float
        Longest t_f (s) tabulated.
    limits : Limits
        The supply (V), for the predicted closed loop, and the clutch and stroke, for a
        minimum-time plan.
    """

    name = "friction-lqr"

    def __init__(
        self, params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits
    ) -> None:
        from hil.control import compiled  # (numba: paid by the runs that use this controller)

        A1, B = linear_matrices(params)
        check_controllable(A1, B)
        w = config.weights
        check_weights(w.Q, w.R, w.S)
        self._compiled = compiled
        self.dt, self.u_max = dt, limits.supply_voltage
        self.Ad, self.Bd, self.Ed = zoh_matrices(params, dt)
        self.Qd, self.Rd = w.Q * dt, float(w.R[0, 0]) * dt
        self.S = w.S
        self._friction = np.array([params.Fc, params.Fm, params.alpha, params.M])
        self.params = params
        self.limits = limits
        self._rows = 0
        self._table(round(horizon / dt))
        Q_hold = (w.Q + np.diag([w.hold_position_weight, 0.0, 0.0])) * dt
        P = scipy.linalg.solve_discrete_are(self.Ad, self.Bd[:, None], Q_hold, np.array([[self.Rd]]))
        self.hold_gain = (self.Bd @ P @ self.Ad) / (self.Rd + self.Bd @ P @ self.Bd)
        self._move: Move | None = None
        self._nominal: tuple[np.ndarray, np.ndarray] | None = None
        self._f = np.zeros(0)
        self._offset = 0
        self._x_ref = np.zeros(3)

    def _table(self, rows: int) -> None:
        """The gains for moves of up to ``rows`` periods (row k of a move of n: row rows - n + k)."""
        if rows > self._rows:
            self.K, self.H, self.P_next, self.closed = riccati_gains(
                self.Ad, self.Bd, self.Qd, self.Rd, self.S, rows
            )
            self._rows = rows

    def plan(self, move: Move, x_hat: np.ndarray) -> None:
        n = max(1, round(move.tf / self.dt))
        self._table(n)
        self._move = move
        self._x_ref = np.array([move.target, 0.0, 0.0])
        self._offset = self._rows - n
        self._nominal = None
        if move.minimum_time:
            # The fastest move: the least-peak input that arrives at rest in n periods, tracked.
            from hil.control.bound import least_peak_move  # (scipy.optimize: not at start-up)

            x0 = (float(x_hat[0]), float(x_hat[1]), float(x_hat[2]))
            args = (self.params, self.limits, x0, move.target, self.dt, n)
            # (LPs, about 2 s a plan: the run, its nominal twin and a re-run plan it once)
            plan = cached("plans", ("least peak", *args), lambda: least_peak_move(*args))
            if plan is not None:
                self._nominal = plan
                return
        rows = slice(self._offset, self._rows)
        self._f = np.zeros(n)
        e0 = np.asarray(x_hat, dtype=float) - self._x_ref
        self._compiled.friction_feedforward(
            e0, self.Ad, self.Bd, self.Ed, self.K[rows], self.H[rows], self.P_next[rows],
            self.closed[rows], self._friction, self.u_max, PASSES, self._f,
        )  # fmt: skip

    def command(self, t: float, x_hat: np.ndarray) -> float:
        move = self._move
        if move is None:
            return 0.0
        e = np.asarray(x_hat) - self._x_ref
        k = round((t - move.t_start) / self.dt)
        if self._nominal is not None:
            u_star, x_star = self._nominal
            if 0 <= k < len(u_star):
                return float(u_star[k] - self.K[self._offset + k] @ (np.asarray(x_hat) - x_star[k]))
            return float(-(self.hold_gain @ e))
        if 0 <= k < len(self._f):
            return float(-(self.K[self._offset + k] @ e) - self._f[k])
        return float(-(self.hold_gain @ e))


@CONTROLLERS.register(
    "friction-lqr",
    "discrete finite-horizon LQR on the ZOH grid with the friction as feedforward (J/J* ~ 1)",
    ANY_INTERFACE,
)
def friction_lqr(
    params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits
) -> FrictionLQR:
    """The friction-aware LQR on the model ``[plant]``."""
    return FrictionLQR(params, config, dt, horizon, limits)


friction_lqr.plans_minimum_time = True  # type: ignore[attr-defined]
