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

from typing import Any

import numpy as np
import scipy.linalg

from drivers.base import ANY_INTERFACE
from drivers.cache import cached
from drivers.plant import Limits, PlantParams, linear_matrices, zoh_matrices
from hil.config import ControllerConfig, Move
from hil.control.base import BATCH_CONTROLLERS, CONTROLLERS, Controller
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
        # Written out, term by term: the batch form (hil.control.compiled.friction_lqr_command)
        # computes the same expressions in the same order, so the two agree to the last bit.
        x, v, i = float(x_hat[0]), float(x_hat[1]), float(x_hat[2])
        e0, e1, e2 = x - self._x_ref[0], v - 0.0, i - 0.0
        k = round((t - move.t_start) / self.dt)
        if 0 <= k < self.length:
            g = self.K[self._offset + k]
            if self._nominal is not None:
                u_star, x_star = self._nominal
                d0, d1, d2 = x - x_star[k, 0], v - x_star[k, 1], i - x_star[k, 2]
                return float(u_star[k] - (g[0] * d0 + g[1] * d1 + g[2] * d2))
            return float(-(g[0] * e0 + g[1] * e1 + g[2] * e2) - self._f[k])
        h = self.hold_gain
        return float(-(h[0] * e0 + h[1] * e1 + h[2] * e2))

    @property
    def length(self) -> int:
        """Periods of the planned move (its table's rows; 0 before the first plan)."""
        return len(self._nominal[0]) if self._nominal is not None else len(self._f)


class FrictionLQRBatch:
    """:class:`FrictionLQR` for ``N`` runs: each run plans with its own controller, and the
    batch keeps what the plan made (the gains' rows, the feedforward or the minimum-time path)
    for :func:`hil.control.compiled.friction_lqr_command`, the same expressions as
    :meth:`FrictionLQR.command`."""

    def __init__(self, controllers: list[Controller]) -> None:
        self.controllers = [c for c in controllers if isinstance(c, FrictionLQR)]
        assert len(self.controllers) == len(controllers), (
            "friction-lqr's batch form needs FrictionLQR controllers"
        )
        from hil.control import compiled

        self._compiled = compiled
        n = len(controllers)
        self.dt = self.controllers[0].dt
        self.unsupported = np.zeros(n, dtype=bool)
        # The gains' rows of each distinct plan (a design's table, from an offset), stacked; the
        # table is kept with its key, so that its id is never reused while the batch lives.
        self._blocks: dict[tuple[int, int, int], tuple[int, np.ndarray]] = {}
        self._rows: list[np.ndarray] = []
        self._gains = np.zeros((1, 3))
        self._gain_row = np.zeros(n, dtype=int)
        self._length = np.zeros(n, dtype=int)
        self._active = np.zeros(n, dtype=bool)
        self._nominal = np.zeros(n, dtype=bool)
        self._t_start = np.zeros(n)
        self._target = np.zeros(n)
        self._hold = np.array([c.hold_gain for c in self.controllers]).reshape(n, 3)
        self._feed = np.zeros((n, 1))  # f, or u* along a minimum-time plan (V), by period of the move
        self._path = np.zeros((n, 1, 3))  # x* along a minimum-time plan (allocated when one is)
        compiled.register_command(*self.compiled_command())

    def plan(self, run: int, move: Move, x_hat: np.ndarray) -> None:
        c = self.controllers[run]
        c.plan(move, x_hat)  # (a controller may be shared by runs: what it made is copied out)
        n = c.length
        key = (id(c.K), c._offset, n)
        if key not in self._blocks:
            self._blocks[key] = (sum(len(r) for r in self._rows), c.K)
            self._rows.append(c.K[c._offset : c._offset + n])
            self._gains = np.concatenate(self._rows)
        self._gain_row[run] = self._blocks[key][0]
        self._length[run] = n
        self._grow(n, path=c._nominal is not None)
        if c._nominal is not None:
            u_star, x_star = c._nominal
            self._feed[run, :n] = u_star
            self._path[run, :n] = x_star[:n]
        else:
            self._feed[run, :n] = c._f
        self._nominal[run] = c._nominal is not None
        self._t_start[run] = move.t_start
        self._target[run] = c._x_ref[0]
        self._active[run] = True

    def _grow(self, periods: int, path: bool) -> None:
        """Room for a move of ``periods`` in every run's feedforward (and path)."""
        n = len(self.controllers)
        if self._feed.shape[1] < periods:
            feed = np.zeros((n, periods))
            feed[:, : self._feed.shape[1]] = self._feed
            self._feed = feed
        if path and self._path.shape[1] < self._feed.shape[1]:
            grown = np.zeros((n, self._feed.shape[1], 3))
            grown[:, : self._path.shape[1]] = self._path
            self._path = grown

    def command(self, t: float, x: np.ndarray, v: np.ndarray, i: np.ndarray) -> np.ndarray:
        u = np.empty(len(x))
        kernel, tables = self.compiled_command()
        kernel(t, self.dt, *tables, x, v, i, u)
        return u

    def compiled_command(self) -> tuple[Any, tuple[np.ndarray, ...]]:
        """The command's kernel, ``kernel(t, dt, *tables, x, v, i, out)``, and its tables now
        (registered for :func:`hil.control.compiled.run_command`)."""
        tables = (
            self._active, self._nominal, self._t_start, self._length, self._gain_row, self._gains,
            self._hold, self._target, self._feed, self._path,
        )  # fmt: skip
        return self._compiled.friction_lqr_command, tables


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
BATCH_CONTROLLERS.register("friction-lqr", "the friction-aware LQR for N runs: the plans' tables, compiled")(
    FrictionLQRBatch
)
