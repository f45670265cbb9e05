"""``[[moves]]``: set-points, each reached ``tf`` seconds after it starts."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

from pydantic import Field

from drivers.plant import Limits
from drivers.units import FORBID_EXTRA, FieldError, quantity
from hil.config.scenario import SCENARIO_KINDS, Plan, check_target
from hil.config.schema import Move
from hil.config.toml import ConfigError, validate


@dataclass(frozen=True, slots=True)
class MoveTable:
    """One ``[[moves]]`` entry: go to ``target`` (m), starting at ``t`` (s), in ``tf`` (s) or,
    with ``tf = "min"``, as fast as the actuator can."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    target: Annotated[float, quantity("m")]
    tf: Annotated[float, quantity("s", gt=0)] | Annotated[str, Field(strict=True)]
    t: Annotated[float, quantity("s", ge=0)] = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.tf, str) and self.tf != "min":
            raise FieldError("tf", f'must be a time (s) or "min", got {self.tf!r}')


@SCENARIO_KINDS.register("moves", "set-points with their t_f")
class Moves:
    """Set-points, each reached ``tf`` after its start ``t``; a move that starts before the
    previous one ended re-plans it."""

    table: ClassVar[str] = "[[moves]]"

    @classmethod
    def parse(cls, data: Any, file: Path | str, limits: Limits) -> Plan:
        if not isinstance(data, list):
            raise ConfigError(f"{file}: moves: must be an array of tables ([[moves]])")
        plan = Plan()
        for n, entry in enumerate(data):
            m = validate(MoveTable, entry, file, f"moves[{n}]")
            check_target(file, f"moves[{n}].target", m.target, limits)
            if isinstance(m.tf, str):  # "min": resolved once the bench and the start are known
                plan.moves.append(Move(m.t, m.target, math.nan, minimum_time=True))
            else:
                plan.moves.append(Move(m.t, m.target, m.tf))
        return plan
