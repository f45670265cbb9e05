"""The open-loop "controller": an open-loop scenario's voltage steps (not a registered choice)."""

from __future__ import annotations

import numpy as np

from hil.config import Move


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
