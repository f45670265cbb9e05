"""Position-sensor faults: what the sensor reports, sample by sample."""

from __future__ import annotations

from typing import Annotated

import numpy as np

from drivers.base import Measurement
from drivers.units import quantity
from hil.bench.faults import NO_PARAMETERS, Active, FaultKind, parameters
from hil.config import FAULT_KINDS


@FAULT_KINDS.register("sensor-stuck", "the sensor holds the value it had when the fault began")
class SensorStuck(FaultKind):
    category = "sensor"
    Params = NO_PARAMETERS

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return active.anchor


@FAULT_KINDS.register("sensor-bias", "a constant offset (value, m)")
class SensorBias(FaultKind):
    category = "sensor"
    Params = parameters("sensor-bias", value=Annotated[float, quantity("m", ge=-1.0, le=1.0)])

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return z + active.event.params["value"]


@FAULT_KINDS.register("sensor-drift", "an offset growing at rate (m/s) from the fault's start")
class SensorDrift(FaultKind):
    category = "sensor"
    Params = parameters("sensor-drift", rate=Annotated[float, quantity("m/s", ge=-1.0, le=1.0)])

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return z + active.event.params["rate"] * (m.t - (active.started or 0.0))


@FAULT_KINDS.register("sensor-noise", "extra white noise (std, m)")
class SensorNoise(FaultKind):
    category = "sensor"
    Params = parameters("sensor-noise", std=Annotated[float, quantity("m", ge=0, le=0.1)])

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        return z + active.event.params["std"] * float(rng.standard_normal())


@FAULT_KINDS.register("sensor-spikes", "outliers of +-amplitude (m) with a probability per sample")
class SensorSpikes(FaultKind):
    category = "sensor"
    Params = parameters(
        "sensor-spikes",
        amplitude=Annotated[float, quantity("m", ge=0, le=1.0)],
        probability=(Annotated[float, quantity("1", ge=0, le=1)], 0.05),
    )

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        p = active.event.params
        if rng.random() < p["probability"]:
            z += p["amplitude"] * (1.0 if rng.random() < 0.5 else -1.0)
        return z


@FAULT_KINDS.register("sensor-quantisation", "a coarser resolution (step, m)")
class SensorQuantisation(FaultKind):
    category = "sensor"
    Params = parameters("sensor-quantisation", step=Annotated[float, quantity("m", ge=0, le=0.1)])

    @staticmethod
    def position(z: float, active: Active, m: Measurement, rng: np.random.Generator) -> float:
        step = active.event.params["step"]
        return round(z / step) * step if step else z
