"""``[[faults]]`` of a scenario: when a fault is injected, and its kind's parameters.

Fault kinds are plug-ins: each is one class in :mod:`hil.bench.faults` (its parameters as a
dataclass, its effect as methods), registered in :data:`FAULT_KINDS`. This module reads the
registry to validate a scenario's faults; it never imports the effects themselves (the
registry finds them by package name, as python-can finds its interfaces).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Protocol

from drivers.registry import Registry
from drivers.units import FORBID_EXTRA, quantity
from hil.config.schema import FaultEvent
from hil.config.toml import ConfigError, kind_table, validate

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


class FaultSpec(Protocol):
    """What the configuration needs of a registered fault kind (its class)."""

    @property
    def category(self) -> str:
        """``"sensor"``, ``"timing"``, ``"plant"`` or ``"software"``."""
        ...

    @property
    def Params(self) -> type[DataclassInstance]:
        """The kind's parameters: a dataclass of pydantic-annotated fields."""
        ...


FAULT_KINDS: Registry[FaultSpec] = Registry("fault kind", discover=("hil.bench.faults",))


@dataclass(frozen=True, slots=True)
class FaultTiming:
    """When a fault is active: ``t`` and ``duration``, or a position trigger instead of ``t``."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    kind: str
    t: Annotated[float, quantity("s", ge=0)] = 0.0
    duration: Annotated[float, quantity("s", gt=0)] | None = None
    when_position_below: Annotated[float, quantity("m")] | None = None
    when_position_above: Annotated[float, quantity("m")] | None = None


_TIMING_KEYS = tuple(f.name for f in dataclasses.fields(FaultTiming))


def parse_faults(tables: Any, file: Path | str) -> tuple[FaultEvent, ...]:
    """The scenario's ``[[faults]]`` as events.

    Raises
    ------
    ConfigError
        An unknown kind, a misspelt or missing parameter, a bad value.
    """
    if not isinstance(tables, list):
        raise ConfigError(f"{file}: faults: must be an array of tables ([[faults]])")
    events = []
    for n, table in enumerate(tables):
        where = f"faults[{n}]"
        kind, spec, names = kind_table(table, file, where, FAULT_KINDS, _TIMING_KEYS)
        timing = validate(FaultTiming, {k: v for k, v in table.items() if k in _TIMING_KEYS}, file, where)
        params: Any = validate(spec.Params, {k: v for k, v in table.items() if k in names}, file, where)
        triggered = timing.when_position_below is not None or timing.when_position_above is not None
        if triggered and "t" in table:
            raise ConfigError(f"{file}: {where}.t: give t or a when_position_* trigger, not both")
        events.append(
            FaultEvent(
                kind=kind,
                t=timing.t,
                duration=math.inf if timing.duration is None else timing.duration,
                params=dataclasses.asdict(params),
                when_position_below=timing.when_position_below,
                when_position_above=timing.when_position_above,
            )
        )
    return tuple(events)
