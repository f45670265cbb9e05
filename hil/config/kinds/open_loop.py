"""``[open_loop]``: a voltage (or a schedule of voltage steps) with no controller."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

from drivers.plant import Limits
from drivers.units import FORBID_EXTRA, quantity
from hil.config.scenario import SCENARIO_KINDS, Plan
from hil.config.schema import Real
from hil.config.toml import ConfigError, validate


@dataclass(frozen=True, slots=True)
class OpenLoopTable:
    """``voltage`` (V) from t = 0, and/or ``steps``: ``[t, u]`` pairs (s, V) held until the next."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    voltage: Annotated[float, quantity("V")] | None = None
    steps: tuple[tuple[Real, Real], ...] = ()


@SCENARIO_KINDS.register("open_loop", "voltage steps, no controller (the paper's Fig. 4-6)")
class OpenLoop:
    """Voltage steps applied as they are: the model's step response."""

    table: ClassVar[str] = "[open_loop]"

    @classmethod
    def parse(cls, data: Any, file: Path | str, limits: Limits) -> Plan:
        t = validate(OpenLoopTable, data, file, "open_loop")
        steps = ([(0.0, t.voltage)] if t.voltage is not None else []) + [(a, b) for a, b in t.steps]
        if not steps:
            raise ConfigError(f"{file}: open_loop: needs voltage = ... or steps = [[t, u], ...]")
        return Plan(open_loop=steps)
