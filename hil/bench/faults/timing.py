"""Measurement-timing faults: old, late, lost or missing samples."""

from __future__ import annotations

from typing import Annotated

import numpy as np

from drivers.units import quantity
from hil.bench.faults import NO_PARAMETERS, FaultKind, parameters
from hil.config import FAULT_KINDS


@FAULT_KINDS.register("measurement-delay", "every sample arrives delay (s) old")
class MeasurementDelay(FaultKind):
    category = "timing"
    Params = parameters("measurement-delay", delay=Annotated[float, quantity("s", ge=0, le=1.0)])

    @staticmethod
    def delay(params: dict[str, float], rng: np.random.Generator) -> float:
        return params["delay"]


@FAULT_KINDS.register("measurement-jitter", "samples up to jitter (s) old, uniformly")
class MeasurementJitter(FaultKind):
    category = "timing"
    Params = parameters("measurement-jitter", jitter=Annotated[float, quantity("s", ge=0, le=1.0)])

    @staticmethod
    def delay(params: dict[str, float], rng: np.random.Generator) -> float:
        return float(rng.uniform(0.0, params["jitter"]))


@FAULT_KINDS.register("status-late", "a status frame delay (s) late with a probability")
class StatusLate(FaultKind):
    category = "timing"
    Params = parameters(
        "status-late",
        probability=Annotated[float, quantity("1", ge=0, le=1)],
        delay=Annotated[float, quantity("s", ge=0, le=1.0)],
    )

    @staticmethod
    def delay(params: dict[str, float], rng: np.random.Generator) -> float:
        return params["delay"] if rng.random() < params["probability"] else 0.0


@FAULT_KINDS.register("status-loss", "a status frame lost with a probability")
class StatusLoss(FaultKind):
    category = "timing"
    Params = parameters("status-loss", probability=Annotated[float, quantity("1", ge=0, le=1)])

    @staticmethod
    def drops(params: dict[str, float], rng: np.random.Generator) -> bool:
        return bool(rng.random() < params["probability"])


@FAULT_KINDS.register("sensor-dropout", "no new position samples")
class SensorDropout(FaultKind):
    category = "sensor"
    Params = NO_PARAMETERS

    @staticmethod
    def drops(params: dict[str, float], rng: np.random.Generator) -> bool:
        return True


@FAULT_KINDS.register("loop-stall", "the loop loses stall (s) once, as a blocking call or the OS would")
class LoopStall(FaultKind):
    category = "timing"
    Params = parameters("loop-stall", stall=Annotated[float, quantity("s", gt=0, le=3600.0)])

    @staticmethod
    def stall(params: dict[str, float]) -> float:
        return params["stall"]
