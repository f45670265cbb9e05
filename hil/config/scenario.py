"""Scenario files: what a run does, on which bench, and what it must achieve.

A scenario has ``description``, ``duration`` (s), ``initial_state`` ``[x, v, i]``, ``notes``,
``default_controller`` (the one it runs with when ``--controller`` gives none),
one table of a registered scenario kind (:data:`SCENARIO_KINDS`: ``[[moves]]``,
``[passing_car]``, ``[open_loop]``), ``[[faults]]``, ``[criteria]``, and overrides of any bench
table (``[limits]``, ``[controller]``, ...).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Protocol

from pydantic import Field

from drivers.plant import Limits, PlantParams
from drivers.registry import Registry
from drivers.units import FORBID_EXTRA, quantity
from hil.config.assessments import RunShape, parse_assessments, reporting_document, split_criteria
from hil.config.bench import check_tables, parse_bench
from hil.config.faults import parse_faults
from hil.config.packaged import resolve_scenario
from hil.config.schema import BENCH_TABLES, Bench, Criteria, FaultEvent, Move, Real, Scenario
from hil.config.toml import ConfigError, load_toml, notes, validate


@dataclass
class Plan:
    """What a scenario kind's table asks for: moves, or open-loop voltage steps ``(t, u)``."""

    moves: list[Move] = field(default_factory=list)
    open_loop: list[tuple[float, float]] = field(default_factory=list)


class ScenarioKind(Protocol):
    """A scenario kind: the table it reads and how it becomes a :class:`Plan`."""

    #: The table as written in a file (``"[[moves]]"``).
    table: ClassVar[str]

    @classmethod
    def parse(cls, data: Any, file: Path | str, limits: Limits) -> Plan:
        """The plan of table ``data`` (from ``file``), set-points within the stroke ``limits``.

        Raises
        ------
        ConfigError
            One line naming the file and the key.
        """
        ...


SCENARIO_KINDS: Registry[type[ScenarioKind]] = Registry("scenario kind", discover=("hil.config.kinds",))


@dataclass(frozen=True, slots=True)
class _Header:
    __pydantic_config__: ClassVar = FORBID_EXTRA

    duration: Annotated[float, quantity("s", gt=0)]
    description: Annotated[str, Field(strict=True)] = ""
    initial_state: tuple[Real, Real, Real] = (0.0, 0.0, 0.0)
    default_controller: Annotated[str, Field(strict=True, min_length=1)] | None = None


def check_target(file: Path | str, key: str, target: float, lim: Limits) -> None:
    """A set-point strictly inside the stroke, else a :class:`ConfigError` naming ``key``."""
    if not lim.stroke_min < target < lim.stroke_max:
        stroke = f"({lim.stroke_min:g}, {lim.stroke_max:g})"
        raise ConfigError(f"{file}: {key}: target {target:g} m is outside the stroke {stroke}")


def load_scenario(name_or_path: str, bench: Bench) -> Scenario:
    """Parse a scenario, applying its bench overrides (``[plant]``, ``[limits]``, ...).

    Raises
    ------
    ConfigError
        One line naming the file and the key.
    """
    path = resolve_scenario(name_or_path)
    return parse_scenario(load_toml(path), path, bench)


#: The most periods one run may have: its trace is kept in memory (136 bytes a period) and
#: written out (about 100 bytes a period). Longer operation is what ``hil soak`` is for.
MAX_PERIODS = 2_000_000

_HEADER = ("description", "duration", "initial_state", "default_controller")
HEADER_KEYS = (*_HEADER, "notes", "faults", "criteria", "assessments")


def parse_scenario(document: dict[str, Any], file: Path, bench: Bench, name: str | None = None) -> Scenario:
    """A parsed scenario file as a :class:`Scenario` (named after the file unless ``name``)."""
    kinds = SCENARIO_KINDS.names()
    check_tables(document, file, (*HEADER_KEYS, *kinds, *BENCH_TABLES))
    overrides = {k: document[k] for k in BENCH_TABLES if k in document}
    scenario_bench = parse_bench(overrides, file, bench) if overrides else bench
    header = validate(
        _Header,
        {k: document[k] for k in _HEADER if k in document},
        file,
    )
    lim = scenario_bench.limits
    _check_initial_state(file, header.initial_state, scenario_bench)
    plan = Plan()
    given = [k for k in kinds if k in document]
    for kind in given:
        part = SCENARIO_KINDS.get(kind).parse(document[kind], file, lim)
        plan.moves.extend(part.moves)
        plan.open_loop.extend(part.open_loop)
    if not given:
        tables = " or ".join(k.factory.table for k in SCENARIO_KINDS.entries())
        raise ConfigError(f"{file}: moves: a scenario needs {tables}")
    if plan.open_loop and plan.moves:
        raise ConfigError(f"{file}: open_loop: a scenario is open loop or has moves, not both")
    if not plan.moves and not plan.open_loop:
        raise ConfigError(f"{file}: {given[0]}: has no move or step (a scenario needs at least one)")
    for t, u in plan.open_loop:
        if abs(u) > lim.supply_voltage:
            raise ConfigError(
                f"{file}: open_loop: the step at t = {t:g} s, {u:g} V, is beyond the supply "
                f"({lim.supply_voltage:g} V)"
            )
    plan.moves.sort(key=lambda m: m.t_start)
    plan.moves = resolve_minimum_times(plan.moves, header.initial_state, scenario_bench, file)
    faults = parse_faults(document.get("faults", []), file)
    _check_timing(file, header.duration, scenario_bench.loop.rate_hz, plan, faults)
    plain_criteria, reporting = split_criteria(document.get("criteria", {}), file)
    criteria = validate(Criteria, plain_criteria, file, "criteria")
    for n, check in enumerate(criteria.positions):
        if check.t > header.duration:
            raise ConfigError(
                f"{file}: criteria.positions[{n}].t: {check.t:g} s is after the scenario's end "
                f"(duration = {header.duration:g} s)"
            )
        check_target(file, f"criteria.positions[{n}].target", check.target, lim)
    assessments = parse_assessments(
        document.get("assessments", []),
        RunShape(file, header.duration, scenario_bench.loop.dt, has_moves=bool(plan.moves)),
    )
    return Scenario(
        name=name or file.stem,
        description=header.description,
        duration=header.duration,
        initial_state=header.initial_state,
        moves=tuple(plan.moves),
        open_loop=tuple(sorted(plan.open_loop)),
        bench=scenario_bench,
        notes=notes(document, file),
        faults=faults,
        criteria=criteria,
        source=str(file),
        reporting=reporting,
        assessments=assessments,
        default_controller=header.default_controller,
    )


def _check_initial_state(file: Path, x0: tuple[float, float, float], bench: Bench) -> None:
    """The initial state within what the actuator can be in: the position inside the stroke,
    the speed within the supply's no-load speed (``supply / ke``), the current within what the
    supply drives through the winding at rest or the clutch passes, whichever is more.

    Raises
    ------
    ConfigError
        One line naming the bound.
    """
    lim, p = bench.limits, bench.simulated_plant
    x, v, i = x0
    if not lim.stroke_min <= x <= lim.stroke_max:
        raise ConfigError(f"{file}: initial_state: position {x:g} m is outside the stroke")
    v_max = lim.supply_voltage / p.ke
    if abs(v) > v_max:
        raise ConfigError(
            f"{file}: initial_state: speed {v:g} m/s is beyond the no-load speed of the supply "
            f"({v_max:.3g} m/s = supply / ke)"
        )
    i_max = max(lim.supply_voltage / p.R, lim.clutch_current)
    if abs(i) > i_max:
        raise ConfigError(
            f"{file}: initial_state: current {i:g} A is beyond what the supply or the clutch allows "
            f"({i_max:.3g} A)"
        )


class MinimumTimeFinder(Protocol):
    """The minimum time of a move (s; ``None``: none within the search), as
    :func:`hil.control.bound.minimum_time` computes it (registered there: the control layer is
    above this one)."""

    def __call__(
        self,
        p: PlantParams,
        limits: Limits,
        x0: tuple[float, float, float],
        target: float,
        dt: float,
        substeps: int,
    ) -> Any: ...


#: The bound that ``tf = "min"`` is resolved with, found in :mod:`hil.control` at first use.
BOUNDS: Registry[MinimumTimeFinder] = Registry(
    "bound", discover=("hil.control",), where={"physical": "hil.control.bound"}
)

#: The controller of a run or a sweep that names none, where its scenario names none either.
DEFAULT_CONTROLLER = "fast-sdre"

#: A minimum-time move's t_f over the bound: the feedback's share of the supply (the plan keeps
#: |u| below the supply by about this much), and what the goal allows (2 %).
MIN_TIME_MARGIN = 0.015


def resolve_minimum_times(
    moves: list[Move], x0: tuple[float, float, float], bench: Bench, file: Path
) -> list[Move]:
    """The ``tf = "min"`` moves with their t_f: the minimum time of the move on the bench's model
    (:func:`hil.control.bound.minimum_time`: supply and clutch limits, friction) from where it is
    planned to start (the initial state, or the previous move's target at rest), times ``1 +``
    :data:`MIN_TIME_MARGIN`, in whole periods.

    Raises
    ------
    ConfigError
        No such move within the bound's search (30 s).
    """
    if not any(m.minimum_time for m in moves):
        return moves  # (the bound's LPs not imported)
    minimum_time = BOUNDS.get("physical")
    dt = bench.loop.dt
    resolved = []
    start = x0
    for n, m in enumerate(moves):
        if m.minimum_time:
            if abs(m.target - start[0]) < bench.controller.arrival_tolerance:
                raise ConfigError(
                    f'{file}: moves[{n}].tf: "min" for a move of {abs(m.target - start[0]):g} m, '
                    f"within the arrival tolerance: there is nothing to move"
                )
            bound = minimum_time(bench.plant, bench.limits, start, m.target, dt, bench.substeps)
            if bound is None:
                raise ConfigError(
                    f"{file}: moves[{n}].tf: no move from {start[0]:g} m to {m.target:g} m within 30 s"
                )
            periods = math.ceil(round(bound.time_s / dt) * (1 + MIN_TIME_MARGIN))
            m = Move(m.t_start, m.target, periods * dt, minimum_time=True)
        resolved.append(m)
        start = (m.target, 0.0, 0.0)
    return resolved


def _check_timing(
    file: Path, duration: float, rate_hz: float, plan: Plan, faults: tuple[FaultEvent, ...]
) -> None:
    """A run of bounded length, and nothing scheduled that the run would never reach."""
    periods = duration * rate_hz
    if periods > MAX_PERIODS:
        raise ConfigError(
            f"{file}: duration: {duration:g} s at {rate_hz:g} Hz is {periods:.3g} periods, more than "
            f"{MAX_PERIODS:,} (longer operation: hil soak)"
        )
    dt = 1.0 / rate_hz
    for move in plan.moves:
        if move.tf < dt - 1e-12:
            raise ConfigError(
                f"{file}: moves: the move to {move.target:g} m has tf = {move.tf:g} s, shorter than "
                f"one control period ({dt:g} s)"
            )
        if move.t_end > duration + 1e-9:
            raise ConfigError(
                f"{file}: moves: the move to {move.target:g} m at t = {move.t_start:g} s ends at "
                f"{move.t_end:g} s, after the scenario (duration = {duration:g} s)"
            )
    for t, u in plan.open_loop:
        if t >= duration:
            raise ConfigError(
                f"{file}: open_loop: the step to {u:g} V at t = {t:g} s is after the scenario's end "
                f"(duration = {duration:g} s)"
            )
    for n, fault in enumerate(faults):
        if not fault.triggered_by_position and fault.t >= duration:
            raise ConfigError(
                f"{file}: faults[{n}].t: {fault.kind} at {fault.t:g} s is after the scenario's end "
                f"(duration = {duration:g} s)"
            )


_TRIGGERS = ("when_position_below", "when_position_above")


def scenario_document(scenario: Scenario) -> dict[str, Any]:
    """The scenario as a TOML document, resolved: generated moves written out, every fault and
    criterion with its values. With ``scenario.bench.document()`` as its bench file it parses
    back to the same scenario (``scenario.resolved.toml`` of a run folder)."""
    doc: dict[str, Any] = {
        "description": scenario.description,
        "duration": scenario.duration,
        "initial_state": list(scenario.initial_state),
        "notes": list(scenario.notes),
        **({"default_controller": scenario.default_controller} if scenario.default_controller else {}),
    }
    if scenario.open_loop:
        doc["open_loop"] = {"steps": [list(step) for step in scenario.open_loop]}
    else:
        doc["moves"] = [
            {"t": m.t_start, "target": m.target, "tf": "min" if m.minimum_time else m.tf}
            for m in scenario.moves
        ]
    doc["faults"] = [
        {
            "kind": f.kind,
            **({} if f.triggered_by_position else {"t": f.t}),
            **({"duration": f.duration} if math.isfinite(f.duration) else {}),
            **{k: v for k in _TRIGGERS if (v := getattr(f, k)) is not None},
            **f.params,
        }
        for f in scenario.faults
    ]
    criteria = {
        k: list(v) if isinstance(v, tuple) else v
        for k, v in dataclasses.asdict(scenario.criteria).items()
        if v is not None and v != () and v != []
    }
    if "positions" in criteria:
        criteria["positions"] = [
            {k: list(v) if isinstance(v, tuple) else v for k, v in p.items() if v not in (None, "", ())}
            for p in criteria["positions"]
        ]
    for key, report in scenario.reporting.items():
        criteria[key] = {"limit": criteria.get(key, False), **reporting_document(report)}
    doc["criteria"] = criteria
    doc["assessments"] = [a.document() for a in scenario.assessments]
    return doc
