"""The optimum of a move: the least cost (7) any input sequence achieves on the real plant.

The run's cost is the paper's (7) on the control grid, as :func:`hil.data.metrics.move_cost`
computes it from the trace::

    J = 1/2 e_N^T S e_N + 1/2 sum_{k<N} (e_k^T Q e_k + R u_k^2) dt,   e = x - [target, 0, 0]

over the ``N = t_f / dt`` periods of the move, ``u`` held over each period. ``J*`` is its minimum
over ``u_0 .. u_{N-1}`` with ``|u| <= supply`` and ``|i| <= clutch``, for the real plant
(:class:`drivers.plant.PlantIntegrator`: friction, stick-slip, end stops) from the move's initial
state. Found by a direct method, a sequence of convex QPs to a fixed point:

- the plant on the grid is ``x_{k+1} = Ad x_k + Bd u_k + d_k``: the exact ZOH of the linear part
  (eq. 5) plus what the rest of the real plant adds over the period (the friction of eq. 3,
  sticking), ``d_k``, taken from the real plant driven by the last iterate's inputs;
- for those ``d_k`` the problem is a convex QP in ``u`` (states as variables, the dynamics as
  equalities, the supply and clutch as bounds), solved by Clarabel (an interior-point solver) or,
  where no bound is active, exactly by the backward Riccati recursion with its affine term;
- until ``d`` no longer changes. At the fixed point the QP's trajectory is the real plant's.

What the fixed point leaves out is how ``d`` moves with ``u`` (the Stribeck slope, 1 % of the
viscous one here): a first-order effect on the inputs and a second-order one on ``J``. Where the
move is decided by sticking (a correction of a fraction of a millimetre, less than what breaks
the stroke away pays for), the QP cannot see it and the iterates drift: ``J*`` is then the best
input found, the zero input among them, an upper bound of the true minimum. The tests
check ``J*`` against a different method (single shooting on the nonlinear model with its exact
gradient, L-BFGS-B) and, without friction, against the finite-horizon LQR's closed form.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from drivers.plant import Limits, PlantParams, zoh_matrices
from hil.control.riccati import riccati_gains

#: Fixed-point iterations at most, and the change of ``d`` (relative to its size) or of ``J``
#: that ends them (the real plant locates an event to within a sub-step: at that level ``d``
#: may flicker between iterates).
MAX_ITERATIONS = 40
TOLERANCE = 1e-10
COST_TOLERANCE = 1e-13


@dataclass(frozen=True)
class Optimum:
    """The optimal move and what it costs.

    Attributes
    ----------
    cost : float
        ``J*``: cost (7) of ``u`` on the real plant, in the weights' units.
    u : ndarray
        The optimal voltages, one a period (V).
    x : ndarray
        ``(N + 1, 3)``: the real plant's states under ``u`` (m, m/s, A).
    iterations : int
        Fixed-point iterations.
    method : str
        How it was found.
    """

    cost: float
    u: np.ndarray
    x: np.ndarray
    iterations: int
    method: str

    @property
    def peak_voltage(self) -> float:
        return float(np.max(np.abs(self.u))) if self.u.size else 0.0

    @property
    def peak_current(self) -> float:
        return float(np.max(np.abs(self.x[:, 2])))


def grid_cost(
    x: np.ndarray, u: np.ndarray, target: float, Q: np.ndarray, R: float, S: np.ndarray, dt: float
) -> float:
    """Cost (7) on the grid of states ``x`` (N + 1, 3) and inputs ``u`` (N), as ``move_cost``."""
    e = x - np.array([target, 0.0, 0.0])
    running = np.einsum("ki,ij,kj->k", e[:-1], Q, e[:-1]) + R * u**2
    return float(0.5 * e[-1] @ S @ e[-1] + 0.5 * np.sum(running) * dt)


def optimal_move(
    p: PlantParams,
    limits: Limits,
    Q: np.ndarray,
    R: float,
    S: np.ndarray,
    x0: tuple[float, float, float],
    target: float,
    tf: float,
    dt: float,
    substeps: int = 20,
    solver: str = "auto",
) -> Optimum | None:
    """``J*`` and the optimal input of the move from ``x0`` to ``target`` in ``tf`` (s).

    Parameters
    ----------
    p, limits : PlantParams, Limits
        The real plant and its envelope (supply V, clutch A).
    Q, R, S : ndarray, float, ndarray
        The weights of cost (7).
    x0 : (float, float, float)
        The state the move starts from (m, m/s, A).
    target, tf, dt : float
        Where (m), in what time (s), on what grid (s).
    substeps : int
        The real plant's sub-steps around events.
    solver : str
        ``"auto"`` (Riccati where no bound is active, else Clarabel), ``"qp"`` (always Clarabel).

    Returns
    -------
    Optimum or None
        ``None`` where the problem has no minimum (``Q`` or ``S`` indefinite: cost (7) then
        rewards running away, as with the paper's printed ``S``).
    """
    if min(np.linalg.eigvalsh(0.5 * (Q + Q.T)).min(), np.linalg.eigvalsh(0.5 * (S + S.T)).min()) < -1e-12:
        return None
    N = max(1, round(tf / dt))
    Ad, Bd, _ = zoh_matrices(p, dt)
    # The real plant (its integrator's step) in compiled code: the fixed point simulates the
    # move once an iteration, up to 41 times, at 2-4 us a period in Python. (Imported here:
    # numba's import is 0.2 s that a run with its analysis cached does not pay.)
    from drivers.batch import SimulatedDrives
    from drivers.simulated import SensorConfig

    plant = SimulatedDrives([p], [limits], [SensorConfig()], dt, np.array([x0], dtype=float), [substeps])
    problem = GridProblem(Ad, Bd, Q * dt, R * dt, S, np.asarray(x0, dtype=float), target, N, limits)
    d = np.zeros((N, 3))
    u = np.zeros(N)
    x = plant.held(x0, u)
    # The best input found: leaving the stroke alone is a candidate (a move too short to break
    # away from static friction at a cost below its own terminal error's).
    best = (grid_cost(x, u, target, Q, R, S, dt), u, x)
    iterations = rising = 0
    used = set()
    last = math.inf
    while iterations < MAX_ITERATIONS and rising < 3:
        iterations += 1
        u, how = problem.solve(d, force_qp=solver == "qp")
        used.add(how)
        x = plant.held(x0, u)
        d_new = x[1:] - x[:-1] @ Ad.T - np.outer(u, Bd)
        change = np.max(np.abs(d_new - d)) / max(np.max(np.abs(d_new)), 1e-300)
        d = d_new
        cost = grid_cost(x, u, target, Q, R, S, dt)
        if cost < best[0]:
            best = (cost, u, x)
        if change < TOLERANCE or abs(cost - last) <= COST_TOLERANCE * abs(cost):
            break
        # Sticking that the QP cannot see (it takes d as given) makes the iterates drift upwards:
        # three rising costs in a row end the search with the best so far.
        rising = rising + 1 if cost > last else 0
        last = cost
    cost, u, x = best
    method = (
        f"direct: convex QPs ({' and '.join(sorted(used))}) on the exact ZOH grid with the rest of the "
        f"real plant as a disturbance, to a fixed point in {iterations} iterations"
    )
    return Optimum(cost, u, x, iterations, method)


class GridProblem:
    """The QP of one move on the grid for a given disturbance sequence ``d`` (``(N, 3)``):
    ``solve(d)`` returns the optimal inputs (V) and which solver found them."""

    def __init__(
        self,
        Ad: np.ndarray,
        Bd: np.ndarray,
        Qd: np.ndarray,
        Rd: float,
        S: np.ndarray,
        x0: np.ndarray,
        target: float,
        N: int,
        limits: Limits,
    ) -> None:
        self.Ad, self.Bd = np.ascontiguousarray(Ad, dtype=float), np.ascontiguousarray(Bd, dtype=float)
        self.Qd, self.Rd, self.S = Qd, Rd, S
        self.e0 = x0 - np.array([target, 0.0, 0.0])  # (A1's first column is zero: Ad x_ref = x_ref)
        self.N = N
        self.limits = limits
        self._gains: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def solve(self, d: np.ndarray, force_qp: bool = False) -> tuple[np.ndarray, str]:
        if not force_qp:
            u, e = self._riccati(d)
            lim = self.limits
            if np.all(np.abs(u) <= lim.supply_voltage) and np.all(np.abs(e[1:, 2]) <= lim.clutch_current):
                return u, "Riccati"
        return self._qp(d), "Clarabel"

    def _riccati(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The unconstrained optimum: ``u_k = -K_k e_k - f_k`` (the gains do not depend on ``d``:
        computed once; the affine term ``f`` by its own backward pass)."""
        if self._gains is None:
            self._gains = riccati_gains(self.Ad, self.Bd, self.Qd, self.Rd, self.S, self.N)
        from hil.control import compiled  # (numba: only the analysis pays its import)

        K, H, P, closed = self._gains
        u = np.empty(self.N)
        e = np.empty((self.N + 1, 3))
        compiled.affine_lqr(self.e0, self.Ad, self.Bd, K, H, P, closed, np.ascontiguousarray(d), u, e)
        return u, e

    def _qp(self, d: np.ndarray) -> np.ndarray:
        """The QP with the bounds, in scaled variables: states ``e_1..e_N`` then ``u``."""
        import clarabel

        Ad, Bd, N, lim = self.Ad, self.Bd, self.N, self.limits
        # Scale: position in mm, speed in mm/s, u in units of the supply.
        D = np.array([1e3, 1e3, 1.0])
        V = lim.supply_voltage
        nx = 3 * N
        # Cost: 1/2 sum e_k^T Qd e_k (k = 1..N-1) + 1/2 e_N^T S e_N + 1/2 Rd V^2 w^2 (e_0 is given).
        blocks = [np.diag(1 / D) @ self.Qd @ np.diag(1 / D)] * (N - 1) + [
            np.diag(1 / D) @ self.S @ np.diag(1 / D)
        ]
        P = sp.block_diag([*blocks, sp.identity(N) * self.Rd * V * V], format="csc")
        q = np.zeros(nx + N)
        q[nx] = 0.0
        # The first input's cost term with e_0 is constant; e_0 enters through the dynamics.
        # Dynamics: D^-1 e'_{k+1} - Ad D^-1 e'_k - Bd V w_k = d_k (k = 0..N-1; e_0 known).
        Di = sp.diags(1 / D)
        eye = sp.identity(N, format="csc")
        sub = sp.diags([np.ones(N - 1)], [-1], shape=(N, N), format="csc")
        A_dyn = sp.hstack(
            [sp.kron(eye, Di) - sp.kron(sub, sp.csc_matrix(Ad) @ Di), sp.kron(eye, sp.csc_matrix(-Bd * V).T)],
            format="csc",
        )
        b_dyn = d.reshape(-1).copy()
        b_dyn[:3] += Ad @ self.e0
        # Bounds: |w| <= 1, |i_k| <= clutch (k = 1..N).
        pick_i = sp.hstack(
            [sp.kron(eye, sp.csc_matrix([[0.0, 0.0, 1.0]])), sp.csc_matrix((N, N))], format="csc"
        )
        pick_w = sp.hstack([sp.csc_matrix((N, nx)), eye], format="csc")
        A = sp.vstack([A_dyn, pick_w, -pick_w, pick_i, -pick_i], format="csc")
        b = np.concatenate([b_dyn, np.ones(2 * N), np.full(2 * N, lim.clutch_current)])
        cones = [clarabel.ZeroConeT(nx), clarabel.NonnegativeConeT(4 * N)]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
        solution = clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()
        w = np.asarray(solution.x)[nx:]
        return np.clip(w, -1.0, 1.0) * V
