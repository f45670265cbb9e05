"""Software faults: a controller or an estimator that produces NaN."""

from __future__ import annotations

import math

import numpy as np

from hil.bench.faults import NO_PARAMETERS, FaultKind
from hil.config import FAULT_KINDS


@FAULT_KINDS.register("controller-nan", "the controller's output is NaN")
class ControllerNaN(FaultKind):
    category = "software"
    Params = NO_PARAMETERS

    @staticmethod
    def command(u: float) -> float:
        return math.nan


@FAULT_KINDS.register("estimator-nan", "the estimator's state is NaN")
class EstimatorNaN(FaultKind):
    category = "software"
    Params = NO_PARAMETERS

    @staticmethod
    def estimate(x: np.ndarray) -> np.ndarray:
        return np.full(3, math.nan)
