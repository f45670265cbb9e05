"""What the loop asks of a state estimator."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from drivers.registry import Registry

if TYPE_CHECKING:
    from drivers.base import TrueStateSource
    from drivers.plant import Limits, PlantParams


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

    def brake(self) -> None:
        """The drive is disabled and its brake holds the stroke: from now on the speed is 0 and
        the current decays (no more dead reckoning)."""

    def reset(self, z: float) -> None:
        """Restart at the measured position ``z`` (m), at rest, with no current."""


@dataclass(frozen=True)
class EstimatorSetup:
    """What an estimator is built from.

    Attributes
    ----------
    params, limits : PlantParams, Limits
        The plant model.
    dt : float
        The control period (s).
    x0 : ndarray
        Initial estimate ``[x, v, i]``.
    P0 : (float, float, float)
        Initial covariance diagonal (m^2, (m/s)^2, A^2).
    q : (float, float, float)
        Continuous process-noise intensities of ``x, v, i`` (per second).
    r : float
        Position measurement variance (m^2).
    substeps : int
        Plant sub-steps around events (for a model that integrates the full plant).
    truth : TrueStateSource or None
        The simulated drive's true state, where there is one.
    realtime : bool
        The loop runs on the wall clock: what the estimator may need later is loaded now,
        never inside a period.
    """

    params: PlantParams
    limits: Limits
    dt: float
    x0: np.ndarray
    P0: tuple[float, float, float]
    q: tuple[float, float, float]
    r: float
    substeps: int = 20
    truth: TrueStateSource | None = None
    realtime: bool = False


class BatchEstimator(Protocol):
    """An estimator for ``N`` runs at once (a sweep's batch path), arrays of length ``N``.

    Called as the loop calls :class:`Estimator`, with masks where the loop would call it for some
    runs only. ``unsupported`` marks runs that left what the batch form reproduces exactly (they
    are run again on the protocol loop).
    """

    unsupported: np.ndarray

    def predict(self, u: np.ndarray) -> None:
        """Propagate every run one period under its voltage (V)."""

    def update(self, z: np.ndarray, use: np.ndarray) -> None:
        """Correct the runs ``use`` (a mask) with their measured positions (m)."""

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The estimates ``x (m), v (m/s), i (A)``."""

    def brake(self, runs: np.ndarray) -> None:
        """:meth:`Estimator.brake` for the runs ``runs``."""

    def reset(self, runs: np.ndarray, z: np.ndarray) -> None:
        """:meth:`Estimator.reset` for the runs ``runs``."""


class BatchTruth(Protocol):
    """The true states of a batch of simulated drives (``x, v, i`` arrays)."""

    x: np.ndarray
    v: np.ndarray
    i: np.ndarray


class BatchEstimatorFactory(Protocol):
    """Builds the batch form of an estimator from each run's setup (``x0`` included)."""

    def __call__(self, setups: list[EstimatorSetup], truth: BatchTruth) -> BatchEstimator: ...


class EstimatorFactory(Protocol):
    """Builds an estimator; raises ``ValueError`` when the setup cannot serve it."""

    def __call__(self, setup: EstimatorSetup) -> Estimator: ...


#: Estimators by ``--estimator`` name, found in the modules of ``estimators``.
ESTIMATORS: Registry[EstimatorFactory] = Registry("estimator", discover=("estimators",))
#: The estimators that have a batch form, by the same names (registered beside the estimator).
BATCH_ESTIMATORS: Registry[BatchEstimatorFactory] = Registry("batch estimator", discover=("estimators",))
