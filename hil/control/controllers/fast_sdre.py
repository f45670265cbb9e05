"""``fast-sdre``: the paper's fast finite-time SDRE (eq. 14, 23, 24), and ``lqr``, its linear part."""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers.base import ANY_INTERFACE
from drivers.cache import cached
from drivers.plant import Limits, PlantParams
from hil.config import ControllerConfig, Move, Weights
from hil.control.base import BATCH_CONTROLLERS, CONTROLLERS, Controller, SDCModel, actuator_sdc, linear_sdc
from hil.control.riccati import care, check_controllable, dre_backward, input_gain_matrix


class FastSDRE:
    """The paper's fast finite-time SDRE: ``u = -R^-1 B^T (K1(t) + K2(x)) e`` (14).

    ``K1`` solves the differential Riccati equation (23) backwards from
    ``K1(t_f) = S - G^+ A2(x_ref)`` (one solve per terminal condition; the equation is
    time-invariant, so its table, indexed by time-to-go, serves every move and every re-plan
    with ``t_f`` up to ``horizon``). ``K2(x) = G^+ A2(x)`` (24). After ``t_f`` the reached
    target is held by the infinite-horizon gain of ``Q + diag(hold_position_weight, 0, 0)``.

    Parameters
    ----------
    sdc : SDCModel
        The plant in SDC form (11).
    weights : Weights
        ``Q``, ``R``, ``S`` of cost (7) and the holding weight.
    dt : float
        Control period (s).
    horizon : float
        Longest ``t_f`` (s) to tabulate up front.
    """

    name = "fast-sdre"

    def __init__(self, sdc: SDCModel, weights: Weights, dt: float, horizon: float) -> None:
        check_controllable(sdc.A1, sdc.B)  # eq. (12)
        self.sdc = sdc
        self.weights = weights
        self.dt = dt
        self.horizon = horizon
        self.G = input_gain_matrix(sdc.B, weights.R)
        self.G_pinv = np.linalg.pinv(self.G)
        self.Rinv_BT = np.linalg.solve(weights.R, sdc.B.T)  # (1, n)
        # u_K2 = -Rinv_BT G^+ A2(x) e: only rows of A2 where this row vector is non-zero count.
        self._k2_row = (self.Rinv_BT @ self.G_pinv)[0]
        self.k2_active = any(abs(self._k2_row[r]) > 0.0 for r in sdc.a2_rows)
        Q_hold = weights.Q + np.diag([weights.hold_position_weight, 0.0, 0.0])
        self.hold_gain = (self.Rinv_BT @ care(sdc.A1, sdc.B, Q_hold, weights.R))[0]
        self._tables: dict[bytes, list[tuple[float, float, float]]] = {}
        self._move: Move | None = None
        self._x_ref = np.zeros(3)
        self._target = 0.0
        self._gains: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
        h = self.hold_gain
        self._hold = (float(h[0]), float(h[1]), float(h[2]))
        # The backward solve happens here, at design time, not in the loop's first period. A
        # target-dependent terminal condition (A2 depending on position) would be solved at
        # its first plan instead.
        self.gain_table(self.terminal_condition(np.zeros(3)), horizon)

    def gain_table(self, K_final: np.ndarray, horizon: float) -> list[tuple[float, float, float]]:
        """Gains ``R^-1 B^T K1`` by time-to-go, from one backward DRE solve (cached, in the
        process and on disk: :func:`drivers.cache.cached`).

        Rows are plain tuples: indexing them in the loop is several times cheaper than numpy.
        """
        key = np.asarray(K_final, dtype=float).tobytes()
        rows = self._tables.get(key)
        if rows is None or (len(rows) - 1) * self.dt < horizon - 1e-9:
            if rows is not None:
                # Longer and longer t_f (a feasibility scan): double the table, not one solve each.
                horizon = max(horizon, 2.0 * (len(rows) - 1) * self.dt)
            # On disk too: the backward solve is ~40 ms of a 3 s move's ``hil run``.
            inputs = (self.sdc.A1, self.G, self.weights.Q, np.asarray(K_final, dtype=float), horizon, self.dt)
            K = cached("riccati", inputs, lambda: dre_backward(*inputs))
            rows = [(a, b, c) for a, b, c in np.einsum("j,tjk->tk", self.Rinv_BT[0], K).tolist()]
            self._tables[key] = rows
        return rows

    def terminal_condition(self, x_ref: np.ndarray) -> np.ndarray:
        """``K1(t_f) = S - G^+ A2(x(t_f))`` (text after eq. 24), at the target state."""
        return self.weights.S - self.G_pinv @ self.sdc.A2(x_ref)

    def plan(self, move: Move, x_hat: np.ndarray) -> None:
        self._move = move
        self._target = move.target
        self._x_ref = np.array([move.target, 0.0, 0.0])
        self._gains = self.gain_table(self.terminal_condition(self._x_ref), max(move.tf, self.horizon))

    def command(self, t: float, x_hat: np.ndarray) -> float:
        move = self._move
        if move is None:
            return 0.0
        to_go = move.t_end - t
        if to_go > -0.5 * self.dt:
            g = self._gains[min(round(to_go / self.dt), len(self._gains) - 1)]
        else:
            g = self._hold
        x, v, i = x_hat.tolist()
        u = -(g[0] * (x - self._target) + g[1] * v + g[2] * i)
        if self.k2_active:
            u -= float(self._k2_row @ (self.sdc.A2(x_hat) @ (x_hat - self._x_ref)))
        return u


class FiniteHorizonLQR(FastSDRE):
    """Finite-horizon LQR on ``A1``: the fast SDRE with ``A2 = 0``.

    For this actuator it coincides with ``fast-sdre``: the friction is unmatched, so ``K2 = 0``
    and ``G^+ A2 = 0`` in the terminal condition.
    """

    name = "lqr"


class FastSDREBatch:
    """:class:`FastSDRE` (and ``lqr``) for ``N`` runs: each run's own gain table, stacked, and the
    same look-up and expression as :meth:`FastSDRE.command`. Runs whose ``K2`` is not zero
    are ``unsupported`` (for this actuator it always is zero)."""

    def __init__(self, controllers: list[Controller]) -> None:
        self.controllers = [c for c in controllers if isinstance(c, FastSDRE)]
        assert len(self.controllers) == len(controllers), "fast-sdre's batch form needs FastSDRE controllers"
        from drivers import kernels  # (numba: only the batch path pays its import)

        self._kernels = kernels
        n = len(controllers)
        self.dt = self.controllers[0].dt
        self.unsupported = np.array([c.k2_active for c in self.controllers])
        self._tables: dict[int, int] = {}  # id(gain table) -> its first row in the stack
        self._rows: list[tuple[float, float, float]] = []
        self._stack = np.zeros((1, 3))  # (row 0 serves runs not in a move: their gain is not used)
        self._offset = np.zeros(n, dtype=int)
        self._last = np.zeros(n, dtype=int)
        self._target = np.zeros(n)
        self._t_end = np.zeros(n)
        self._active = np.zeros(n, dtype=bool)
        self._hold = np.array([c._hold for c in self.controllers]).reshape(n, 3)
        from hil.control.compiled import register_command

        register_command(*self.compiled_command())

    def plan(self, run: int, move: Move, x_hat: np.ndarray) -> None:
        c = self.controllers[run]
        c.plan(move, x_hat)
        table = c._gains
        if id(table) not in self._tables:
            self._tables[id(table)] = len(self._rows)
            self._rows.extend(table)
            self._stack = np.array(self._rows)
        self._offset[run] = self._tables[id(table)]
        self._last[run] = len(table) - 1
        self._target[run] = c._target
        self._t_end[run] = move.t_end
        self._active[run] = True

    def command(self, t: float, x: np.ndarray, v: np.ndarray, i: np.ndarray) -> np.ndarray:
        u = np.empty(len(x))
        kernel, tables = self.compiled_command()
        kernel(t, self.dt, *tables, x, v, i, u)
        return u

    def compiled_command(self) -> tuple[Any, tuple[np.ndarray, ...]]:
        """The command's kernel, ``kernel(t, dt, *tables, x, v, i, out)``, and its tables now
        (registered for :func:`hil.control.compiled.run_command`)."""
        tables = (self._t_end, self._active, self._offset, self._last, self._stack, self._hold, self._target)
        return self._kernels.gain_command, tables


@CONTROLLERS.register(
    "fast-sdre", "the paper's fast finite-time SDRE: K1(t) from one DRE solve, K2 = G+ A2", ANY_INTERFACE
)
def fast_sdre(
    params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits
) -> FastSDRE:
    """The fast SDRE on the actuator's SDC form (friction in ``A2``)."""
    return FastSDRE(actuator_sdc(params, config.sdc_v_min), config.weights, dt, horizon)


@CONTROLLERS.register("lqr", "finite-horizon LQR on A1 (the fast SDRE with A2 = 0)", ANY_INTERFACE)
def lqr(
    params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits
) -> FiniteHorizonLQR:
    """Finite-horizon LQR on the linear part."""
    return FiniteHorizonLQR(linear_sdc(params), config.weights, dt, horizon)


BATCH_CONTROLLERS.register("fast-sdre", "the fast SDRE for N runs: the runs' gain tables, stacked")(
    FastSDREBatch
)
BATCH_CONTROLLERS.register("lqr", "finite-horizon LQR for N runs (the fast SDRE's batch form)")(FastSDREBatch)
