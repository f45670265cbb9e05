"""Kalman filters (filterpy) that estimate speed and current from position.

Our code builds the filters' matrices from the plant model; filterpy does the filtering.

- ``kf``: linear Kalman filter on the exact ZOH discretisation of ``(A1, B)``, with the
  Coulomb/Stribeck force of its own speed estimate as a second, known input
  (``-Fcm(v_hat) tanh(v_hat / 1 mm/s) / M``). Without it the prediction is 20 % fast at
  35 mm/s (friction is 16 % of the drive force there), which matters when the filter must
  dead-reckon through a sensor dropout.
- ``ukf``: unscented Kalman filter whose process model is the full nonlinear plant
  (:class:`drivers.plant.PlantIntegrator`, stick-slip included).
"""

from __future__ import annotations

import copy
import functools
import math
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import ANY_INTERFACE
from drivers.cache import cached
from drivers.plant import (
    Limits,
    PlantIntegrator,
    PlantParams,
    stribeck_force,
    zoh_matrices,
)
from estimators.base import BATCH_ESTIMATORS, ESTIMATORS, BatchTruth, EstimatorSetup

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter


def process_noise(intensity: tuple[float, float, float], dt: float) -> np.ndarray:
    """Discrete process noise ``diag(q) dt`` from continuous intensities ``q`` (per second)."""
    return np.diag(np.asarray(intensity, dtype=float) * dt)


class LinearKF:
    """Linear Kalman filter on the exact discretisation of the paper's linear part.

    The model is time-invariant, so its gains do not depend on the data: filterpy's filter
    computes their sequence at construction (the covariance recursion from ``P0``, one update
    and one prediction a period, until the gain changes by less than ``steady_tol``, about 45
    periods here), and every period then costs a few float operations,
    ``x <- F x + B u; x <- x + K_n (z - H x)``: what filterpy's ``predict``/``update`` compute
    for x with those gains. filterpy's own calls cost 30-60 us a period before the gain has
    converged and 7 us after (``predict_steadystate``), most of the 10 us that 100x real time
    allows.

    If the loop skips an update while the gain is still settling (a rejected or missing
    sample), the schedule no longer holds: filterpy's full filter takes over from the exact
    covariance at that point until the gain has converged again. Once converged, a skipped
    update is a prediction only, as with filterpy's steady-state filter.
    """

    name = "kf"
    steady_tol = 1e-9
    max_schedule = 100_000

    def __init__(
        self,
        params: PlantParams,
        dt: float,
        x0: np.ndarray,
        P0: tuple[float, float, float],
        q: tuple[float, float, float],
        r: float,
    ) -> None:
        Ad, Bd, Ed = zoh_matrices(params, dt)
        self._matrices = (Ad, np.column_stack([Bd, Ed]), np.diag(P0), process_noise(q, dt), np.array([[r]]))
        self._x0 = np.asarray(x0, dtype=float).reshape(3, 1)
        self._filter: KalmanFilter | None = None
        self.params = params
        self._F = tuple(tuple(row) for row in Ad.tolist())
        self._B = tuple(zip(Bd.tolist(), Ed.tolist(), strict=True))
        self._x: tuple[float, ...] = tuple(self._x0[:, 0].tolist())
        self._u = np.zeros((2, 1))
        # The schedule depends on the matrices only: computed once (drivers.cache), and a run
        # that reads it imports filterpy only if its full filter must take over.
        inputs = (
            "kf gain schedule",
            *(m.tobytes() for m in self._matrices),
            self.steady_tol,
            self.max_schedule,
        )
        self._schedule, self._priors = cached("estimators", inputs, self._gain_schedule)
        self._gain = self._schedule[0]
        self._n = 0  # updates so far
        self._since_update = 1  # predictions since the last update; the schedule starts with one
        self._full = False  # filterpy's full filter runs (a skipped update broke the schedule)
        self._K_last = np.zeros(3)
        self.steady = False
        self.steady_after: int | None = None
        self._braked = False
        self._decay = math.exp(-params.R * dt / params.L)  # the current's, over one period

    @property
    def filter(self) -> KalmanFilter:
        """filterpy's filter of this design at the initial state (built, and filterpy imported,
        when first asked for)."""
        if self._filter is None:
            from filterpy.kalman import KalmanFilter

            kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=2)
            kf.x = self._x0.copy()
            # inputs: voltage (V), friction acceleration (m/s^2)
            kf.F, kf.B, kf.P, kf.Q, kf.R = (m.copy() for m in self._matrices)
            kf.H = np.array([[1.0, 0.0, 0.0]])
            self._filter = kf
        return self._filter

    def _gain_schedule(self) -> tuple[list[tuple[float, float, float]], list[np.ndarray]]:
        """Gains ``K_n`` and priors ``P_n^-`` (after update n and one prediction) until the gain
        converges, from filterpy's covariance recursion on a copy of the filter."""
        kf = copy.deepcopy(self.filter)
        gains: list[tuple[float, float, float]] = []
        priors: list[np.ndarray] = []
        for _ in range(self.max_schedule):
            kf.update(np.zeros((1, 1)))  # the data do not enter P or K
            K = kf.K[:, 0].copy()
            converged = bool(gains) and _relative_change(K, np.array(gains[-1])) < self.steady_tol
            gains.append((float(K[0]), float(K[1]), float(K[2])))
            kf.predict(u=np.zeros((2, 1)))
            priors.append(kf.P.copy())
            if converged:
                break
        return gains, priors

    def predict(self, u: float) -> None:
        if self._braked:
            x, _, i = self._values()
            self._assign((x, 0.0, i * self._decay))
            return
        if self._full:
            self._u[0, 0] = u
            self._u[1, 0] = self._friction_acceleration(float(self.filter.x[1, 0]))
            self.filter.predict(u=self._u)
            return
        if self._since_update and not self.steady:
            self._take_over()  # a skipped update while the gain is still settling
            self.predict(u)
            return
        x, v, i = self._x
        a = self._friction_acceleration(v)
        (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = self._F
        (b0, e0), (b1, e1), (b2, e2) = self._B
        self._x = (
            f00 * x + f01 * v + f02 * i + b0 * u + e0 * a,
            f10 * x + f11 * v + f12 * i + b1 * u + e1 * a,
            f20 * x + f21 * v + f22 * i + b2 * u + e2 * a,
        )
        self._since_update += 1

    def _friction_acceleration(self, v: float) -> float:
        """The filter's second input: ``-Fcm(v) tanh(v / 1 mm/s) / M`` (m/s^2), eq. (3)."""
        return -stribeck_force(self.params, v) * math.tanh(v * 1e3) / self.params.M

    def update(self, z: float) -> None:
        if self._braked:
            x, _, i = self._values()
            self._assign((x + self._gain[0] * (z - x), 0.0, i))
            return
        self._since_update = 0
        if self._full:
            f = self.filter
            f.update(z)
            self._n += 1
            K = f.K[:, 0].copy()
            if _relative_change(K, self._K_last) < self.steady_tol:
                self._full = False
                self._settle((float(K[0]), float(K[1]), float(K[2])), tuple(f.x[:, 0].tolist()))
            self._K_last = K
            return
        x, v, i = self._x
        k0, k1, k2 = self._gain
        y = z - x  # H = [1, 0, 0]
        self._x = (x + k0 * y, v + k1 * y, i + k2 * y)
        self._n += 1
        if not self.steady:
            if self._n < len(self._schedule):
                self._gain = self._schedule[self._n]
            else:
                self._settle(self._gain, self._x)

    def _settle(self, gain: tuple[float, float, float], x: tuple[float, ...]) -> None:
        self.steady = True
        self.steady_after = self._n
        self._gain = gain
        self._x = x

    def _take_over(self) -> None:
        """Hand over to filterpy's full filter with the covariance the schedule had reached."""
        f = self.filter
        f.x = np.array(self._x).reshape(3, 1)
        f.P = self._priors[self._n - 1].copy() if self._n else f.P  # (n = 0: still P0)
        self._K_last = np.array(self._gain)
        self._full = True

    @property
    def state(self) -> np.ndarray:
        if self._full:
            return self.filter.x[:, 0]
        return np.array(self._x)

    def _values(self) -> tuple[float, float, float]:
        x, v, i = self.filter.x[:, 0] if self._full else self._x
        return float(x), float(v), float(i)

    def _assign(self, state: tuple[float, float, float]) -> None:
        if self._full:
            self.filter.x = np.array(state).reshape(3, 1)
        else:
            self._x = state

    def brake(self) -> None:
        self._braked = True
        x, _, i = self._values()
        self._assign((x, 0.0, i))

    def reset(self, z: float) -> None:
        self._assign((z, 0.0, 0.0))


def _relative_change(new: np.ndarray, old: np.ndarray) -> float:
    return float(np.abs(new - old).max() / max(np.abs(new).max(), 1e-300))


class NonlinearUKF:
    """Unscented Kalman filter with the full plant (stick-slip friction) as process model."""

    name = "ukf"

    def __init__(
        self,
        params: PlantParams,
        limits: Limits,
        dt: float,
        x0: np.ndarray,
        P0: tuple[float, float, float],
        q: tuple[float, float, float],
        r: float,
        substeps: int = 20,
    ) -> None:
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

        self._plant = PlantIntegrator(params, limits, dt, substeps)
        points = MerweScaledSigmaPoints(3, alpha=0.1, beta=2.0, kappa=0.0)
        ukf = UnscentedKalmanFilter(dim_x=3, dim_z=1, dt=dt, hx=self._hx, fx=self._fx, points=points)
        ukf.x = np.asarray(x0, dtype=float).copy()
        ukf.P = np.diag(P0)
        ukf.Q = process_noise(q, dt)
        ukf.R = np.array([[r]])
        self.filter = ukf
        self._P0 = np.diag(P0)
        self._braked = False

    def _fx(self, x: np.ndarray, dt: float, u: float = 0.0) -> np.ndarray:
        state = (float(x[0]), float(x[1]), float(x[2]))
        return np.array(self._plant.step(state, u, braked=self._braked))

    @staticmethod
    def _hx(x: np.ndarray) -> np.ndarray:
        return x[:1]

    def predict(self, u: float) -> None:
        self.filter.predict(u=u)
        if self._braked:
            self.filter.x[1] = 0.0

    def update(self, z: float) -> None:
        self.filter.update(np.array([z]))
        if self._braked:
            self.filter.x[1] = 0.0

    @property
    def state(self) -> np.ndarray:
        return self.filter.x

    def brake(self) -> None:
        self._braked = True
        self.filter.x[1] = 0.0

    def reset(self, z: float) -> None:
        self.filter.x = np.array([z, 0.0, 0.0])
        self.filter.P = self._P0.copy()


@ESTIMATORS.register(
    "kf", "linear Kalman filter (filterpy) on the exact ZOH model, friction as a known input", ANY_INTERFACE
)
def linear_kf(setup: EstimatorSetup) -> LinearKF:
    """The linear KF on the setup's plant (in real time with filterpy's filter built now: a
    hand-over to it must not import filterpy inside a period)."""
    kf = LinearKF(setup.params, setup.dt, setup.x0, setup.P0, setup.q, setup.r)
    if setup.realtime:
        kf.filter  # noqa: B018 - built for its side effect
    return kf


@ESTIMATORS.register(
    "ukf",
    "unscented Kalman filter (filterpy) on the full nonlinear plant",
    ANY_INTERFACE,
)
def nonlinear_ukf(setup: EstimatorSetup) -> NonlinearUKF:
    """The UKF with the plant integrator as its process model."""
    return NonlinearUKF(
        setup.params, setup.limits, setup.dt, setup.x0, setup.P0, setup.q, setup.r, setup.substeps
    )


@functools.lru_cache(maxsize=64)
def _design(
    params: PlantParams, dt: float, P0: tuple[float, ...], q: tuple[float, ...], r: float
) -> LinearKF:
    """One linear KF per design (its matrices and gain schedule), shared by a batch's runs."""
    return LinearKF(params, dt, np.zeros(3), P0, q, r)  # type: ignore[arg-type]


class LinearKFBatch:
    """:class:`LinearKF` for ``N`` runs as arrays: the same matrices, gain schedule and
    expressions, each run with its own schedule position.

    Supported: the schedule's path (no skipped update before the gain has converged) and the
    braked mode. A run whose update is skipped while its gain still settles would hand over to
    filterpy's full filter in :class:`LinearKF`; it is marked ``unsupported``.
    """

    name = "kf"

    def __init__(self, setups: list[EstimatorSetup], truth: BatchTruth | None = None) -> None:
        designs = [_design(s.params, s.dt, tuple(s.P0), tuple(s.q), s.r) for s in setups]
        n = len(setups)

        def arr(values: list[float]) -> np.ndarray:
            return np.array(values, dtype=float)

        from drivers import kernels  # (numba: only the batch path pays its import)

        self._kernels = kernels
        self.F = np.array([[d._F[r][c] for d in designs] for r in range(3) for c in range(3)])  # (9, N)
        self.Bu = np.array([[d._B[r][0] for d in designs] for r in range(3)])
        self.Ea = np.array([[d._B[r][1] for d in designs] for r in range(3)])
        self._friction = np.array(
            [[getattr(d.params, k) for d in designs] for k in ("Fc", "Fm", "alpha", "M")]
        )
        self.decay = arr([d._decay for d in designs])
        # Every design's schedule in one table; a run's gain is row offset + min(n, length - 1).
        offsets: dict[int, int] = {}
        rows: list[tuple[float, float, float]] = []
        for d in designs:
            if id(d) not in offsets:
                offsets[id(d)] = len(rows)
                rows.extend(d._schedule)
        self._gains = np.array(rows).reshape(len(rows), 3)
        self._offset = np.array([offsets[id(d)] for d in designs])
        self._last = np.array([len(d._schedule) - 1 for d in designs])
        x0 = np.array([np.asarray(s.x0, dtype=float) for s in setups]).reshape(n, 3)
        self.x, self.v, self.i = x0[:, 0].copy(), x0[:, 1].copy(), x0[:, 2].copy()
        self._n = np.zeros(n, dtype=int)  # updates so far
        self._since_update = np.ones(n, dtype=int)
        self._braked = np.zeros(n, dtype=bool)
        self.unsupported = np.zeros(n, dtype=bool)

    def predict(self, u: np.ndarray) -> None:
        # In place: the arrays handed out by state() are the last period's (already recorded).
        self._kernels.kf_predict(
            self.x, self.v, self.i, u, self.F, self.Bu, self.Ea, self._friction, self.decay,
            self._braked, self._since_update, self._n, self._last, self.unsupported,
        )  # fmt: skip

    def update(self, z: np.ndarray, use: np.ndarray) -> None:
        self._kernels.kf_update(
            self.x, self.v, self.i, z, use, self._braked, self._gains, self._offset, self._last,
            self._n, self._since_update,
        )  # fmt: skip

    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """What :func:`hil.bench.periods.ordinary_periods` steps, in its order (held, in place)."""
        return (
            self.x, self.v, self.i, self.F, self.Bu, self.Ea, self._friction, self.decay,
            self._braked, self._since_update, self._n, self._last, self.unsupported, self._gains,
            self._offset,
        )  # fmt: skip

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.x, self.v, self.i

    # (New arrays: the period's row records the estimate from before the brake or the reset.)
    def brake(self, runs: np.ndarray) -> None:
        self._braked |= runs
        self.v = np.where(runs, 0.0, self.v)

    def reset(self, runs: np.ndarray, z: np.ndarray) -> None:
        self.x = np.where(runs, z, self.x)
        self.v = np.where(runs, 0.0, self.v)
        self.i = np.where(runs, 0.0, self.i)


BATCH_ESTIMATORS.register("kf", "the linear KF for N runs as arrays (the sweep's batch path)")(LinearKFBatch)
