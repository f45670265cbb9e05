"""What the loop asks of a state estimator."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Estimator(Protocol):
    """Estimates ``[x, v, i]`` from position measurements with the applied voltage known.

    The loop calls, each period: ``update(z)`` with the new measurement, reads ``state``,
    then ``predict(u)`` with the command just applied (held for one period).
    """

    name: str

    def predict(self, u: float) -> None:
        """Propagate the estimate one period under voltage ``u`` (V)."""

    def update(self, z: float) -> None:
        """Correct the estimate with a measured position ``z`` (m)."""

    @property
    def state(self) -> np.ndarray:
        """The current estimate ``[x (m), v (m/s), i (A)]``."""
