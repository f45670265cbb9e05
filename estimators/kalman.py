"""Kalman filters (filterpy) that estimate speed and current from position.

Our code builds the filters' matrices from the plant model; filterpy does the filtering.

- ``kf``: linear Kalman filter on the exact ZOH discretisation of ``(A1, B)``, with the
  Coulomb/Stribeck force of its own speed estimate as a second, known input
  (``-Fcm(v_hat) tanh(v_hat / 1 mm/s) / M``). Without it the prediction is 20 % fast at
  35 mm/s (friction is 16 % of the drive force there), which matters when the filter must
  dead-reckon through a sensor dropout.
- ``ukf``: unscented Kalman filter whose process model is the full nonlinear plant
  (:class:`drivers.plant.PlantIntegrator`, stick-slip included).
- ``none``: the true state of a simulated drive (simulation only).
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from drivers.base import TrueStateSource
from drivers.plant import Limits, PlantIntegrator, PlantParams, zoh_matrices


def process_noise(intensity: tuple[float, float, float], dt: float) -> np.ndarray:
    """Discrete process noise ``diag(q) dt`` from continuous intensities ``q`` (per second)."""
    return np.diag(np.asarray(intensity, dtype=float) * dt)


class LinearKF:
    """Linear Kalman filter on the exact discretisation of the paper's linear part.

    The model is time-invariant, so the gain converges (in about 50 periods here). Until it
    changes by less than ``steady_tol`` (relative) in a period, filterpy's full filter runs
    (covariance and gain, 30-60 us a period here). Then the filter is the steady-state one,
    ``x <- F x + B u; x <- x + K (z - H x)`` with filterpy's converged ``K``: what filterpy's
    ``predict_steadystate``/``update_steadystate`` compute, written out in floats because
    their numpy calls cost 7 us a period, most of the 10 us that 100x real time allows.
    From the switch on, :attr:`state` is the estimate (``filter.x`` stays as it was).
    """

    name = "kf"
    steady_tol = 1e-9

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
        kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=2)
        kf.x = np.asarray(x0, dtype=float).reshape(3, 1)
        kf.F = Ad
        kf.B = np.column_stack([Bd, Ed])  # inputs: voltage (V), friction acceleration (m/s^2)
        self.params = params
        # Eq. (3)'s Coulomb/Stribeck magnitude Fc + (Fm - Fc) exp(-alpha |v|), per unit mass.
        self._Fc, self._dF, self._alpha = params.Fc, params.Fm - params.Fc, params.alpha
        self._inv_M = 1.0 / params.M
        kf.H = np.array([[1.0, 0.0, 0.0]])
        kf.P = np.diag(P0)
        kf.Q = process_noise(q, dt)
        kf.R = np.array([[r]])
        self.filter = kf
        self._u = np.zeros((2, 1))
        self._K = np.zeros((3, 1))
        self.steady = False
        self.steady_after: int | None = None
        self._updates = 0
        # The steady-state filter, in floats: F, B (rows), K and x, set at the switch.
        self._F: tuple[tuple[float, ...], ...] = ()
        self._B: tuple[tuple[float, ...], ...] = ()
        self._gain: tuple[float, ...] = ()
        self._x: tuple[float, ...] = ()

    def predict(self, u: float) -> None:
        if self.steady:
            x, v, i = self._x
            a = self._friction_acceleration(v)
            (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = self._F
            (b0, e0), (b1, e1), (b2, e2) = self._B
            self._x = (
                f00 * x + f01 * v + f02 * i + b0 * u + e0 * a,
                f10 * x + f11 * v + f12 * i + b1 * u + e1 * a,
                f20 * x + f21 * v + f22 * i + b2 * u + e2 * a,
            )
            return
        self._u[0, 0] = u
        self._u[1, 0] = self._friction_acceleration(float(self.filter.x[1, 0]))
        self.filter.predict(u=self._u)

    def _friction_acceleration(self, v: float) -> float:
        """The filter's second input: ``-Fcm(v) tanh(v / 1 mm/s) / M`` (m/s^2), eq. (3)."""
        return -(self._Fc + self._dF * math.exp(-self._alpha * abs(v))) * math.tanh(v * 1e3) * self._inv_M

    def update(self, z: float) -> None:
        f = self.filter
        if self.steady:
            x, v, i = self._x
            k0, k1, k2 = self._gain
            y = z - x  # H = [1, 0, 0]
            self._x = (x + k0 * y, v + k1 * y, i + k2 * y)
            return
        f.update(z)
        self._updates += 1
        change = np.abs(f.K - self._K).max() / max(np.abs(f.K).max(), 1e-300)
        self._K = f.K.copy()
        if change < self.steady_tol:
            self.steady = True
            self.steady_after = self._updates
            self._F = tuple(tuple(row) for row in f.F.tolist())
            self._B = tuple(tuple(row) for row in f.B.tolist())
            self._gain = tuple(f.K[:, 0].tolist())
            self._x = tuple(f.x[:, 0].tolist())

    @property
    def state(self) -> np.ndarray:
        if self.steady:
            return np.array(self._x)
        return self.filter.x[:, 0]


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
        self._plant = PlantIntegrator(params, limits, dt, substeps)
        points = MerweScaledSigmaPoints(3, alpha=0.1, beta=2.0, kappa=0.0)
        ukf = UnscentedKalmanFilter(dim_x=3, dim_z=1, dt=dt, hx=self._hx, fx=self._fx, points=points)
        ukf.x = np.asarray(x0, dtype=float).copy()
        ukf.P = np.diag(P0)
        ukf.Q = process_noise(q, dt)
        ukf.R = np.array([[r]])
        self.filter = ukf

    def _fx(self, x: np.ndarray, dt: float, u: float = 0.0) -> np.ndarray:
        return np.array(self._plant.step((float(x[0]), float(x[1]), float(x[2])), u))

    @staticmethod
    def _hx(x: np.ndarray) -> np.ndarray:
        return x[:1]

    def predict(self, u: float) -> None:
        self.filter.predict(u=u)

    def update(self, z: float) -> None:
        self.filter.update(np.array([z]))

    @property
    def state(self) -> np.ndarray:
        return self.filter.x


class TrueState:
    """No estimator: the simulated drive's true state (``--estimator none``)."""

    name = "none"

    def __init__(self, source: TrueStateSource) -> None:
        self._source = source

    def predict(self, u: float) -> None:
        pass

    def update(self, z: float) -> None:
        pass

    @property
    def state(self) -> np.ndarray:
        return np.array(self._source.true_state())
