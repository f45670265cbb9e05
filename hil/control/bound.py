"""The physical bound of a move: its minimum time on the real plant under the supply and clutch.

No controller can move the stroke from ``x0`` to ``target`` and have it at rest there sooner
than this. It is found on the control grid (period ``dt``, zero-order hold) as the smallest
number of periods ``N`` for which the target at rest is reachable::

    x_N = Ad^N x0 + sum_k Ad^(N-1-k) (Bd u_k + Ed a_k),   |u_k| <= supply,   |i_k| <= clutch,
    position_N = target,  speed_N = 0

which, for a given friction acceleration sequence ``a_k``, is a linear programme in ``u``
(scipy's HiGHS): exact for the linear part of eq. (5), discretised exactly (ZOH). The
Coulomb/Stribeck friction of eq. (3) opposes the motion; its magnitude ``Fcm(v_k)/M`` depends on
the speed and is found by fixed-point iteration on the LP's own trajectory, starting from the
least friction there can be (``Fc``). It matters: friction is a fifth of the drive force at
24 V, and using ``Fm`` instead of ``Fcm(v)`` made the bound 0.7 % (26 ms) longer. The LP is scaled
(``u`` in units of the supply, rows to unit norm): unscaled, HiGHS declared moves infeasible
that are not. The clutch and stroke limits are not in the condensed LP (``u`` only, two rows);
where its trajectory breaks them, the LP is solved again with the states as variables and the
limits as their bounds (sparse, slower). ``N`` is found by bisection, which is exact here:
a move reachable in ``N`` periods is reachable in ``N + 1`` (the stroke at rest with no current
stays at rest), so feasibility is monotone in ``N``.

The result is checked on the real plant (:class:`drivers.plant.PlantIntegrator`, stick-slip
included): the LP's voltages applied to it end within ``end_error_m`` of the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from drivers.cache import cached
from drivers.plant import Limits, PlantIntegrator, PlantParams, stribeck_force, zoh_matrices
from hil.config.scenario import BOUNDS


def _linprog(*args: Any, **kwargs: Any) -> Any:
    """scipy's ``linprog`` (HiGHS), imported when a bound is computed: 0.3 s of import that a
    run reading its analysis from the cache does not pay."""
    from scipy.optimize import linprog

    return linprog(*args, **kwargs)


#: Longest move (s) the bound looks for.
MAX_TIME_S = 30.0


@dataclass(frozen=True)
class MinimumTime:
    """The minimum time of a move and the input that achieves it.

    Attributes
    ----------
    time_s : float
        ``N dt`` (s), to one period.
    voltages : ndarray
        The minimum-time input, one value a period (V).
    end_error_m : float
        Distance from the target (m) at ``time_s`` of the real plant driven by ``voltages``.
    end_speed : float
        Its speed then (m/s).
    method : str
        How the figure was found.
    """

    time_s: float
    voltages: np.ndarray
    end_error_m: float
    end_speed: float
    method: str


class _Reach:
    """Reachability of the target at rest in ``N`` periods, for one plant and one move."""

    def __init__(
        self, p: PlantParams, limits: Limits, x0: tuple[float, float, float], target: float, dt: float
    ):
        self.p, self.limits, self.x0, self.target = p, limits, np.asarray(x0, dtype=float), target
        self.dt = dt
        self.Ad, self.Bd, self.Ed = zoh_matrices(p, dt)
        self.heading = math.copysign(1.0, target - x0[0])  # friction opposes the move

    def trajectory(self, u: np.ndarray, a: np.ndarray) -> np.ndarray:
        X = np.empty((len(u) + 1, 3))
        X[0] = self.x0
        Ad, Bd, Ed = self.Ad, self.Bd, self.Ed
        for k in range(len(u)):
            X[k + 1] = Ad @ X[k] + Bd * u[k] + Ed * a[k]
        return X

    def solve(self, N: int) -> np.ndarray | None:
        """The input reaching the target at rest in ``N`` periods, or ``None``."""
        p = self.p
        # Friction lies between Fc and Fm (Fc <= Fcm(v) <= Fm) and opposes the move, so the move
        # is unreachable if it is with the least friction everywhere and reachable if it is with
        # the most; between the two (near the minimum time) the fixed point decides.
        a = np.full(N, -self.heading * p.Fc / p.M)
        u = self._solve_with(N, a)
        if u is None:
            return None
        most = self._solve_with(N, np.full(N, -self.heading * p.Fm / p.M))
        if most is not None:
            return most
        for _ in range(20):
            if u is None:
                return None
            X = self.trajectory(u, a)
            a_new = -self.heading * np.array([stribeck_force(p, v) for v in X[:-1, 1]]) / p.M
            if np.max(np.abs(a_new - a)) < 1e-9:
                return u
            a = a_new
            u = self._solve_with(N, a)
        return None  # no fixed point: treated as unreachable (never seen)

    def least_peak(self, N: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The input reaching the target at rest in ``N`` periods with the least peak voltage
        (what leaves the feedback most of the supply), and its model trajectory; the friction by
        fixed point as in :meth:`solve`."""
        p = self.p
        a = np.full(N, -self.heading * p.Fc / p.M)
        for _ in range(20):
            w = self._lp_least_peak(N, a)
            if w is None:
                return None
            u = w * self.limits.supply_voltage
            X = self.trajectory(u, a)
            a_new = -self.heading * np.array([stribeck_force(p, v) for v in X[:-1, 1]]) / p.M
            if np.max(np.abs(a_new - a)) < 1e-9:
                return u, X
            a = a_new
        return None

    def _lp_least_peak(self, N: int, a: np.ndarray) -> np.ndarray | None:
        """min t subject to |w_k| <= t <= 1 and the target at rest (``u = w`` supply)."""
        G, _, free = self._rows(N, a)
        V = self.limits.supply_voltage
        A_eq = np.hstack([(G[:, :2] * V).T, np.zeros((2, 1))])
        b_eq = np.array([self.target, 0.0]) - free[:2]
        scale = np.abs(A_eq).max(axis=1)
        # w_k - t <= 0 and -w_k - t <= 0, sparse: dense, the 2N x (N+1) rows cost 0.1 GB and
        # 2 s a solve to build and for linprog to convert back at N = 3000.
        eye = sp.identity(N, format="csr")
        minus_t = sp.csr_matrix(-np.ones((N, 1)))
        A_ub = sp.bmat([[eye, minus_t], [-eye, minus_t]], format="csr")
        cost = np.zeros(N + 1)
        cost[-1] = 1.0
        res = _linprog(
            cost,
            A_ub=A_ub,
            b_ub=np.zeros(2 * N),
            A_eq=A_eq / scale[:, None],
            b_eq=b_eq / scale,
            bounds=[(-1.0, 1.0)] * N + [(0.0, 1.0)],
            method="highs-ipm",
        )
        return np.asarray(res.x[:N]) if res.status == 0 else None

    def _solve_with(self, N: int, a: np.ndarray) -> np.ndarray | None:
        """The voltages reaching the target at rest in ``N`` periods for the friction ``a``."""
        w = self._lp(N, a)
        if w is not None and self._violates(self.trajectory(w * self.limits.supply_voltage, a)):
            w = self._lp_states(N, a)  # the clutch or stroke limits bind
        return None if w is None else w * self.limits.supply_voltage

    def _rows(self, N: int, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``G[k]`` (3,) with x_N = free + sum G[k] u_k, and the free response (u = 0)."""
        G = np.empty((N, 3))
        H = np.empty((N, 3))
        g, h = self.Bd.copy(), self.Ed.copy()
        for k in range(N - 1, -1, -1):
            G[k], H[k] = g, h
            g, h = self.Ad @ g, self.Ad @ h
        free = np.linalg.matrix_power(self.Ad, N) @ self.x0 + H.T @ a
        return G, H, free

    def _lp(self, N: int, a: np.ndarray) -> np.ndarray | None:
        """The condensed LP: ``u`` only, the target at rest as two rows (no state limits)."""
        G, _, free = self._rows(N, a)
        V = self.limits.supply_voltage
        A_eq = (G[:, :2] * V).T
        b_eq = np.array([self.target, 0.0]) - free[:2]
        scale = np.abs(A_eq).max(axis=1)
        res = _linprog(
            np.zeros(N),
            A_eq=A_eq / scale[:, None],
            b_eq=b_eq / scale,
            bounds=(-1.0, 1.0),
            method="highs-ipm",  # 5-10x faster than simplex on these dense 2-row LPs
            options={"presolve": False},
        )
        return np.asarray(res.x) if res.status == 0 else None

    def _violates(self, X: np.ndarray) -> bool:
        lim = self.limits
        return bool(
            np.any(np.abs(X[1:, 2]) > lim.clutch_current + 1e-9)
            or np.any(X[1:, 0] < lim.stroke_min - 1e-12)
            or np.any(X[1:, 0] > lim.stroke_max + 1e-12)
        )

    def _lp_states(self, N: int, a: np.ndarray) -> np.ndarray | None:
        """The same LP with the states as variables, so the clutch and stroke limits are plain
        bounds (sparse; used when the condensed LP's trajectory breaks them)."""
        V = self.limits.supply_voltage
        nx = 3 * (N + 1)
        k = np.arange(N)
        rows, cols, vals = [], [], []
        for j in range(3):  # x_{k+1}[j] - Ad[j] x_k - Bd[j] V w_k = Ed[j] a_k
            r = j * N + k
            rows += [r]
            cols += [3 * (k + 1) + j]
            vals += [np.ones(N)]
            for m in range(3):
                rows += [r]
                cols += [3 * k + m]
                vals += [np.full(N, -self.Ad[j, m])]
            rows += [r]
            cols += [nx + k]
            vals += [np.full(N, -self.Bd[j] * V)]
        A = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * N, nx + N)
        )
        b = np.concatenate([self.Ed[j] * a for j in range(3)])
        lim = self.limits
        low = np.concatenate([np.tile([lim.stroke_min, -np.inf, -lim.clutch_current], N + 1), -np.ones(N)])
        high = np.concatenate([np.tile([lim.stroke_max, np.inf, lim.clutch_current], N + 1), np.ones(N)])
        low[:3] = high[:3] = self.x0
        low[3 * N], high[3 * N] = self.target, self.target
        low[3 * N + 1] = high[3 * N + 1] = 0.0
        res = _linprog(
            np.zeros(nx + N), A_eq=A, b_eq=b, bounds=np.column_stack([low, high]), method="highs-ipm"
        )
        return np.asarray(res.x[nx:]) if res.status == 0 else None


def _bracket(reach: _Reach, floor: int, guess: int) -> tuple[int, int]:
    """``(lo, hi)`` with ``lo`` infeasible (or ``floor``) and ``hi`` feasible (or unproven),
    searched outwards from ``guess`` in doubling steps."""
    step = 1
    if reach.solve(guess) is not None:
        hi = guess
        while hi - step > floor and reach.solve(hi - step) is not None:
            hi, step = hi - step, step * 2
        return max(hi - step, floor), hi
    lo = guess
    while reach.solve(lo + step) is None:
        lo, step = lo + step, step * 2
        if (lo + step) * reach.dt > MAX_TIME_S:
            return lo, lo + step
    return lo, lo + step


def minimum_time(
    p: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    dt: float,
    substeps: int = 20,
    guess: int | None = None,
) -> MinimumTime | None:
    """The minimum time of the move from ``x0`` to ``target`` at rest (``None``: not within
    :data:`MAX_TIME_S`).

    Parameters
    ----------
    p : PlantParams
        The plant.
    limits : Limits
        Supply (V), clutch (A) and stroke (m).
    x0 : (float, float, float)
        Initial state ``[x, v, i]`` (m, m/s, A).
    target : float
        Where the stroke must be at rest (m).
    dt : float
        The control period (s).
    substeps : int
        Plant sub-steps, for the check on the real plant.
    guess : int, optional
        A likely answer in periods (a similar move's): bracketed outwards from it, a good
        guess costs two or three programmes instead of a dozen. The answer is the same, so it
        is kept on disk without it (:func:`drivers.cache.cached`): a scenario's ``tf = "min"``
        and its analysis ask for the same bound, 1-2 s of programmes.
    """
    start = (float(x0[0]), float(x0[1]), float(x0[2]))
    reach = _Reach(p, limits, start, float(target), float(dt))
    inputs = (p, limits, start, reach.target, reach.dt, int(substeps))
    return cached("bounds", inputs, lambda: _minimum_time(reach, start, int(substeps), guess))


def _minimum_time(
    reach: _Reach, x0: tuple[float, float, float], substeps: int, guess: int | None
) -> MinimumTime | None:
    p, limits, target, dt = reach.p, reach.limits, reach.target, reach.dt
    # No move is faster than the distance at the steady full-supply speed: bisect from there.
    v_max = (p.kf * limits.supply_voltage / p.R - p.Fc) / (p.beta + p.kf * p.ke / p.R)
    lo = int(abs(target - x0[0]) / v_max / dt) if v_max > 0 else 0
    if lo * dt > MAX_TIME_S:
        return None
    hi = max(lo + 16, int(lo * 1.25))
    if guess is not None and lo < guess <= MAX_TIME_S / dt:
        lo, hi = _bracket(reach, lo, guess)
    while reach.solve(hi) is None:
        lo, hi = hi, hi * 2
        if hi * dt > MAX_TIME_S:
            return None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if reach.solve(mid) is not None else (mid, hi)
    u = reach.solve(hi)
    assert u is not None
    plant = PlantIntegrator(p, limits, dt, substeps)
    x = x0
    for uk in u:
        x = plant.step(x, float(uk))
    return MinimumTime(
        time_s=hi * dt,
        voltages=u,
        end_error_m=abs(x[0] - target),
        end_speed=x[1],
        method=(
            f"bisection over whole periods of {dt * 1e3:g} ms; each a linear programme (HiGHS) on the "
            "exact ZOH model with the friction by fixed point: exact to one period"
        ),
    )


def least_peak_move(
    p: PlantParams, limits: Limits, x0: tuple[float, float, float], target: float, dt: float, N: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """The move to ``target`` at rest in ``N`` periods with the least peak voltage (V, one a
    period) and its trajectory on the model (``(N + 1, 3)``): the plan of a minimum-time move,
    ``N`` a little above the minimum (``None``: not reachable in ``N``)."""
    return _Reach(p, limits, x0, target, dt).least_peak(N)


BOUNDS.register("physical", "the minimum time on the grid: LPs (HiGHS) with the friction by fixed point")(
    minimum_time
)
