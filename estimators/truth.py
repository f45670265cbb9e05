"""``none``: no estimator, the simulated drive's true state (simulation only)."""

from __future__ import annotations

import numpy as np

from drivers.base import TrueStateSource
from estimators.base import ESTIMATORS, EstimatorSetup


class TrueState:
    """The true state of a simulated drive, as if measured perfectly."""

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

    def brake(self) -> None:
        pass

    def reset(self, z: float) -> None:
        pass


@ESTIMATORS.register("none", "the true state of the simulated drive (no estimator; simulation only)")
def true_state(setup: EstimatorSetup) -> TrueState:
    """Raises ``ValueError`` without a simulated drive."""
    if setup.truth is None:
        raise ValueError("--estimator none needs the simulated drive (the true state)")
    return TrueState(setup.truth)
