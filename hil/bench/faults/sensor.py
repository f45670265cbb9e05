"""Position-sensor faults: what the sensor reports, sample by sample."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np

from drivers.base import Measurement
from drivers.units import FORBID_EXTRA, quantity
from hil.bench.faults import Active, FaultKind
from hil.config import FAULT_KINDS


@dataclass(frozen=True)
class NoParams:
    __pydantic_config__: ClassVar = FORBID_EXTRA


@FAULT_KINDS.register("sensor-stuck", "the sensor holds the value it had when the fault began")
class SensorStuck(FaultKind):
    category = "sensor"
    Params = NoParams

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return active.anchor


@dataclass(frozen=True)
class Bias:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    value: Annotated[float, quantity("m")]


@FAULT_KINDS.register("sensor-bias", "a constant offset (value, m)")
class SensorBias(FaultKind):
    category = "sensor"
    Params = Bias

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return z + active.event.params["value"]


@dataclass(frozen=True)
class Drift:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    rate: Annotated[float, quantity("m/s")]


@FAULT_KINDS.register("sensor-drift", "an offset growing at rate (m/s) from the fault's start")
class SensorDrift(FaultKind):
    category = "sensor"
    Params = Drift

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return z + active.event.params["rate"] * (m.t - (active.started or 0.0))


@dataclass(frozen=True)
class Noise:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    std: Annotated[float, quantity("m", ge=0)]


@FAULT_KINDS.register("sensor-noise", "extra white noise (std, m)")
class SensorNoise(FaultKind):
    category = "sensor"
    Params = Noise

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return z + active.event.params["std"] * float(rng.standard_normal())


@dataclass(frozen=True)
class Spikes:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    amplitude: Annotated[float, quantity("m", ge=0)]
    probability: Annotated[float, quantity("1", ge=0, le=1)] = 0.05


@FAULT_KINDS.register("sensor-spikes", "outliers of +-amplitude (m) with a probability per sample")
class SensorSpikes(FaultKind):
    category = "sensor"
    Params = Spikes

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        p = active.event.params
        if rng.random() < p["probability"]:
            z += p["amplitude"] * (1.0 if rng.random() < 0.5 else -1.0)
        return z


@dataclass(frozen=True)
class Quantisation:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    step: Annotated[float, quantity("m", ge=0)]


@FAULT_KINDS.register("sensor-quantisation", "a coarser resolution (step, m)")
class SensorQuantisation(FaultKind):
    category = "sensor"
    Params = Quantisation

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        step = active.event.params["step"]
        return round(z / step) * step if step else z
