"""Plant and supply faults: they change the simulated plant, so they need it (``--drive sim``,
or ``--drive can`` on a ``virtual`` bus, whose emulator runs in the bench's process)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, ClassVar

from drivers.units import FORBID_EXTRA, quantity
from hil.bench.faults import FaultKind, PlantChange
from hil.config import FAULT_KINDS


@dataclass(frozen=True)
class Force:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    force: Annotated[float, quantity("N")]


@FAULT_KINDS.register("load-step", "an external force (N) opposing +x")
class LoadStep(FaultKind):
    category = "plant"
    Params = Force

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        change.load_force += params["force"]


@dataclass(frozen=True)
class Factor:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    factor: Annotated[float, quantity("1", ge=0)]


@FAULT_KINDS.register("friction-increase", "Fc, Fm and beta times factor")
class FrictionIncrease(FaultKind):
    category = "plant"
    Params = Factor

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        p, f = change.params, params["factor"]
        change.params = dataclasses.replace(p, Fc=p.Fc * f, Fm=p.Fm * f, beta=p.beta * f)


@dataclass(frozen=True)
class Position:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    position: Annotated[float, quantity("m")]


@FAULT_KINDS.register("end-stop-early", "an obstruction at position (m)")
class EndStopEarly(FaultKind):
    category = "plant"
    Params = Position

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        stop = params["position"]
        side = "stroke_min" if stop < change.position else "stroke_max"
        change.limits = dataclasses.replace(change.limits, **{side: stop})


@dataclass(frozen=True)
class Current:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    current: Annotated[float, quantity("A", ge=0)]


@FAULT_KINDS.register("clutch-release", "the slip clutch slips above current (A)")
class ClutchRelease(FaultKind):
    category = "plant"
    Params = Current

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        change.limits = dataclasses.replace(change.limits, clutch_current=params["current"])


@dataclass(frozen=True)
class Voltage:
    __pydantic_config__: ClassVar = FORBID_EXTRA
    voltage: Annotated[float, quantity("V", ge=0)]


@FAULT_KINDS.register("supply-sag", "the supply drops to voltage (V); below 60 % undervoltage")
class SupplySag(FaultKind):
    category = "plant"
    Params = Voltage

    @staticmethod
    def plant(params: dict[str, float], change: PlantChange) -> None:
        change.limits = dataclasses.replace(change.limits, supply_voltage=params["voltage"])
