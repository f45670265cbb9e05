"""``pid``: a position PID on a minimum-jerk reference, what an industrial position drive does."""

from __future__ import annotations

import numpy as np

from drivers.plant import PlantParams
from hil.config import ControllerConfig, Move
from hil.control.base import CONTROLLERS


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


@CONTROLLERS.register("pid", "position PID on a minimum-jerk reference with speed feedforward")
def pid(params: PlantParams, config: ControllerConfig, dt: float, horizon: float, u_max: float) -> PID:
    """The PID with the ``pid`` gains of ``[controller]``."""
    return PID(config.pid, params, dt, u_max)
