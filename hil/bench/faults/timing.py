"""Measurement-timing faults: old, late, lost or missing samples."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np

from drivers.units import FORBID_EXTRA, quantity
from hil.bench.faults import FaultKind
from hil.bench.faults.sensor import NoParams
from hil.config import FAULT_KINDS


@dataclass(frozen=True)
class Delay:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    delay: Annotated[float, quantity("s", ge=0)]


@FAULT_KINDS.register("measurement-delay", "every sample arrives delay (s) old")
class MeasurementDelay(FaultKind):
    category = "timing"
    Params = Delay

    @staticmethod
    def delay(params: dict[str, float], rng: np.random.Generator) -> float:
        return params["delay"]


@dataclass(frozen=True)
class Jitter:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    jitter: Annotated[float, quantity("s", ge=0)]


@FAULT_KINDS.register("measurement-jitter", "samples up to jitter (s) old, uniformly")
class MeasurementJitter(FaultKind):
    category = "timing"
    Params = Jitter

    @staticmethod
    def delay(params: dict[str, float], rng: np.random.Generator) -> float:
        return float(rng.uniform(0.0, params["jitter"]))


@dataclass(frozen=True)
class Late:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    probability: Annotated[float, quantity("1", ge=0, le=1)]
    delay: Annotated[float, quantity("s", ge=0)]


@FAULT_KINDS.register("status-late", "a status frame delay (s) late with a probability")
class StatusLate(FaultKind):
    category = "timing"
    Params = Late

    @staticmethod
    def delay(params: dict[str, float], rng: np.random.Generator) -> float:
        return params["delay"] if rng.random() < params["probability"] else 0.0


@dataclass(frozen=True)
class Loss:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    probability: Annotated[float, quantity("1", ge=0, le=1)]


@FAULT_KINDS.register("status-loss", "a status frame lost with a probability")
class StatusLoss(FaultKind):
    category = "timing"
    Params = Loss

    @staticmethod
    def drops(params: dict[str, float], rng: np.random.Generator) -> bool:
        return bool(rng.random() < params["probability"])


@FAULT_KINDS.register("sensor-dropout", "no new position samples")
class SensorDropout(FaultKind):
    category = "sensor"
    Params = NoParams

    @staticmethod
    def drops(params: dict[str, float], rng: np.random.Generator) -> bool:
        return True
