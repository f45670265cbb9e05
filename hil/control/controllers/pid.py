"""``pid``: a position PID on a minimum-jerk reference, what an industrial position drive does."""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers.base import ANY_INTERFACE
from drivers.plant import Limits, PlantParams
from hil.config import ControllerConfig, Move
from hil.control.base import BATCH_CONTROLLERS, CONTROLLERS, Controller


def minimum_jerk(s: float) -> tuple[float, float]:
    """Normalised minimum-jerk profile and its derivative at ``s`` in [0, 1]."""
    return _jerk_polynomials(min(max(s, 0.0), 1.0))


def _jerk_polynomials(s: Any) -> tuple[Any, Any]:
    """``10 s^3 - 15 s^4 + 6 s^5`` and its derivative, of a float or an array (s in [0, 1])."""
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


class PIDBatch:
    """:class:`PID` for ``N`` runs: each run's gains, start and integrator as arrays, and the same
    expressions as :meth:`PID.command`."""

    def __init__(self, controllers: list[Controller]) -> None:
        pids = [c for c in controllers if isinstance(c, PID)]
        assert len(pids) == len(controllers), "pid's batch form needs PID controllers"
        n = len(pids)

        def arr(values: list[float]) -> np.ndarray:
            return np.array(values, dtype=float)

        self.kp, self.ki = arr([c.kp for c in pids]), arr([c.ki for c in pids])
        self.kd, self.kff = arr([c.kd for c in pids]), arr([c.kff for c in pids])
        self.dt, self.u_max = arr([c.dt for c in pids]), arr([c.u_max for c in pids])
        self.unsupported = np.zeros(n, dtype=bool)
        self._integral = np.zeros(n)
        self._start = np.zeros(n)
        self._t_start = np.zeros(n)
        self._tf = np.ones(n)
        self._target = np.zeros(n)
        self._active = np.zeros(n, dtype=bool)

    def plan(self, run: int, move: Move, x_hat: np.ndarray) -> None:
        self._start[run] = float(x_hat[0])
        self._t_start[run], self._tf[run], self._target[run] = move.t_start, move.tf, move.target
        self._active[run] = True

    def command(self, t: float, x: np.ndarray, v: np.ndarray, i: np.ndarray) -> np.ndarray:
        tf = self._tf
        shape, rate = _jerk_polynomials(np.clip((t - self._t_start) / tf, 0.0, 1.0))
        span = self._target - self._start
        r_dot = span * rate / tf
        e = self._start + span * shape - x
        de = r_dot - v
        u = self.kff * r_dot + self.kp * e + self.ki * self._integral + self.kd * de
        grows = self._active & (np.abs(u) < self.u_max)
        self._integral = np.where(grows, self._integral + e * self.dt, self._integral)
        return np.where(self._active, u, 0.0)


@CONTROLLERS.register(
    "pid",
    "position PID on a minimum-jerk reference with speed feedforward",
    ANY_INTERFACE,
)
def pid(params: PlantParams, config: ControllerConfig, dt: float, horizon: float, limits: Limits) -> PID:
    """The PID with the ``pid`` gains of ``[controller]``."""
    return PID(config.pid, params, dt, limits.supply_voltage)


BATCH_CONTROLLERS.register("pid", "the PID for N runs as arrays")(PIDBatch)
