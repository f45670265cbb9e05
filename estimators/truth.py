"""``none``: no estimator, the simulated drive's true state (simulation only)."""

from __future__ import annotations

import numpy as np

from drivers.base import ANY_INTERFACE, TrueStateSource
from estimators.base import BATCH_ESTIMATORS, ESTIMATORS, BatchTruth, EstimatorSetup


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


@ESTIMATORS.register(
    "none", "the true state of the simulated drive (no estimator; simulation only)", ANY_INTERFACE
)
def true_state(setup: EstimatorSetup) -> TrueState:
    """Raises ``ValueError`` without a simulated drive."""
    if setup.truth is None:
        raise ValueError("--estimator none needs the simulated drive (the true state)")
    return TrueState(setup.truth)


class TrueStateBatch:
    """:class:`TrueState` for a batch of simulated drives: their true states."""

    name = "none"

    def __init__(self, truth: BatchTruth) -> None:
        self._truth = truth
        self.unsupported = np.zeros(len(truth.x), dtype=bool)

    def predict(self, u: np.ndarray) -> None:
        pass

    def update(self, z: np.ndarray, use: np.ndarray) -> None:
        pass

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = self._truth
        return t.x.copy(), t.v.copy(), t.i.copy()

    def brake(self, runs: np.ndarray) -> None:
        pass

    def reset(self, runs: np.ndarray, z: np.ndarray) -> None:
        pass


@BATCH_ESTIMATORS.register("none", "the batch of simulated drives' true states")
def true_state_batch(setups: list[EstimatorSetup], truth: BatchTruth) -> TrueStateBatch:
    """The batch form of ``none``."""
    return TrueStateBatch(truth)
