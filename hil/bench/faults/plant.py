"""Plant and supply faults: they change the simulated plant, so they need it (``--drive sim``,
or ``--drive can`` on a ``virtual`` bus, whose emulator runs in the bench's process)."""

from __future__ import annotations

import dataclasses
from typing import Annotated

from drivers.units import quantity
from hil.bench.faults import FaultKind, PlantChange, parameters
from hil.config import FAULT_KINDS


@FAULT_KINDS.register("load-step", "an external force (N) opposing +x")
class LoadStep(FaultKind):
    category = "plant"
    Params = parameters("load-step", force=Annotated[float, quantity("N", ge=-1e4, le=1e4)])

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        change.load_force += params["force"]


@FAULT_KINDS.register("friction-increase", "Fc, Fm and beta times factor")
class FrictionIncrease(FaultKind):
    category = "plant"
    Params = parameters("friction-increase", factor=Annotated[float, quantity("1", ge=0, le=1e3)])

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        p, f = change.params, params["factor"]
        change.params = dataclasses.replace(p, Fc=p.Fc * f, Fm=p.Fm * f, beta=p.beta * f)


@FAULT_KINDS.register("end-stop-early", "an obstruction at position (m)")
class EndStopEarly(FaultKind):
    category = "plant"
    Params = parameters("end-stop-early", position=Annotated[float, quantity("m", ge=-10.0, le=10.0)])

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        stop = params["position"]
        side = "stroke_min" if stop < change.position else "stroke_max"
        change.limits = dataclasses.replace(change.limits, **{side: stop})


@FAULT_KINDS.register("clutch-release", "the slip clutch slips above current (A)")
class ClutchRelease(FaultKind):
    category = "plant"
    Params = parameters("clutch-release", current=Annotated[float, quantity("A", ge=0, le=1e3)])

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        change.limits = dataclasses.replace(change.limits, clutch_current=params["current"])


@FAULT_KINDS.register("supply-sag", "the supply drops to voltage (V); below 60 % undervoltage")
class SupplySag(FaultKind):
    category = "plant"
    Params = parameters("supply-sag", voltage=Annotated[float, quantity("V", ge=0, le=1e3)])

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        change.limits = dataclasses.replace(change.limits, supply_voltage=params["voltage"])
