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

from drivers.plant import PlantParams, friction_sdc, linear_matrices
from hil.config import ControllerConfig, Move, Weights
from hil.riccati import care, check_controllable, dre_backward, input_gain_matrix


class Controller(Protocol):
    """Computes the terminal voltage from the state estimate."""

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


class FastSDRE:
    """The paper's fast finite-time SDRE: ``u = -R^-1 B^T (K1(t) + K2(x)) e`` (14).

    ``K1`` solves the differential Riccati equation (23) backwards from
    ``K1(t_f) = S - G^+ A2(x_ref)`` (one solve per terminal condition; the equation is
    time-invariant, so its table, indexed by time-to-go, serves every move and every re-plan
    with ``t_f`` up to ``horizon``). ``K2(x) = G^+ A2(x)`` (24). After ``t_f`` the reached
    target is held by the infinite-horizon gain of ``Q + diag(hold_position_weight, 0, 0)``.

    Parameters
    ----------
    sdc : the plant in SDC form.
    weights : ``Q``, ``R``, ``S`` of cost (7) and the holding weight.
    dt : control period (s).
    horizon : longest ``t_f`` (s) to tabulate up front.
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
        self._hold = tuple(float(g) for g in self.hold_gain)
        # The backward solve happens here, at design time, not in the loop's first period. A
        # target-dependent terminal condition (A2 depending on position) would be solved at
        # its first plan instead.
        self.gain_table(self.terminal_condition(np.zeros(3)), horizon)

    def gain_table(self, K_final: np.ndarray, horizon: float) -> list[tuple[float, float, float]]:
        """Gains ``R^-1 B^T K1`` by time-to-go, from one backward DRE solve (cached).

        Rows are plain tuples: indexing them in the loop is several times cheaper than numpy.
        """
        key = np.asarray(K_final, dtype=float).tobytes()
        rows = self._tables.get(key)
        if rows is None or (len(rows) - 1) * self.dt < horizon - 1e-9:
            K = dre_backward(self.sdc.A1, self.G, self.weights.Q, K_final, horizon, self.dt)
            rows = [tuple(g) for g in np.einsum("j,tjk->tk", self.Rinv_BT[0], K).tolist()]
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


def minimum_jerk(s: float) -> tuple[float, float]:
    """Normalised minimum-jerk profile and its derivative at ``s`` in [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2


class PID:
    """Position PID on a minimum-jerk reference, with the model's speed feedforward.

    ``u = kff r' + kp e + ki int(e) + kd e'`` with ``e = r - x_hat`` and the steady-state
    volts per metre-per-second ``kff = (R beta + kf ke) / kf`` of eq. (5): what an industrial
    position drive does. The integrator stops while the command is saturated (conditional
    anti-windup).
    """

    name = "pid"

    def __init__(
        self, gains: tuple[float, float, float], params: PlantParams, dt: float, u_max: float
    ) -> None:
        self.kp, self.ki, self.kd = gains
        self.kff = (params.R * params.beta + params.kf * params.ke) / params.kf if params.kf else 0.0
        self.dt = dt
        self.u_max = u_max
        self._integral = 0.0
        self._start = 0.0
        self._move: Move | None = None

    def plan(self, move: Move, x_hat: np.ndarray) -> None:
        self._move = move
        self._start = float(x_hat[0])

    def command(self, t: float, x_hat: np.ndarray) -> float:
        move = self._move
        if move is None:
            return 0.0
        shape, rate = minimum_jerk((t - move.t_start) / move.tf)
        span = move.target - self._start
        r_dot = span * rate / move.tf
        e = self._start + span * shape - x_hat[0]
        de = r_dot - x_hat[1]
        u = self.kff * r_dot + self.kp * e + self.ki * self._integral + self.kd * de
        if abs(u) < self.u_max:
            self._integral += e * self.dt
        return u


class OpenLoop:
    """The scheduled voltage steps of an open-loop scenario (``[open_loop]``)."""

    name = "open-loop"

    def __init__(self, steps: tuple[tuple[float, float], ...]) -> None:
        self.steps = steps

    def plan(self, move: Move, x_hat: np.ndarray) -> None:
        pass

    def command(self, t: float, x_hat: np.ndarray) -> float:
        u = 0.0
        for t_step, u_step in self.steps:
            if t_step <= t + 1e-12:
                u = u_step
        return u


def make_controller(
    name: str, params: PlantParams, config: ControllerConfig, dt: float, horizon: float, u_max: float
) -> Controller:
    """Build a controller by its CLI name."""
    w = config.weights
    if name == "fast-sdre":
        return FastSDRE(actuator_sdc(params, config.sdc_v_min), w, dt, horizon)
    if name == "lqr":
        return FiniteHorizonLQR(linear_sdc(params), w, dt, horizon)
    if name == "sdre":
        return ClassicSDRE(actuator_sdc(params, config.sdc_v_min), w, config.sdre_position_weight)
    if name == "pid":
        return PID(config.pid, params, dt, u_max)
    raise ValueError(f"unknown controller {name!r}")
