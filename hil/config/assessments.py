"""What a scenario's measurements report, and its ``[[assessments]]`` of signals over the trace.

Every criterion of ``[criteria]`` and every assessment becomes a named *measurement*: a value
with its unit, low and/or high limit and an optional *marginal band* inside them (PASS,
MARGINAL or FAIL, as OpenHTF's ``InRange(minimum, maximum, marginal_minimum,
marginal_maximum)``), the requirement IDs it verifies and a description.

A criterion is its plain value (``final_error_max = 1e-3``) or an inline table with the value
under ``limit`` and the reporting keys of :class:`Reporting`::

    final_error_max = { limit = 1e-3, marginal_high = 0.8e-3, requirements = ["SPR-101"] }

Assessment kinds are plug-ins: each is one class in :mod:`hil.data.assessments` (its
parameters as a dataclass, its check against the trace as a method), registered in
:data:`ASSESSMENT_KINDS`. This module validates a scenario's assessments through the registry
and never imports the kinds (the registry finds them by package name).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Protocol

from pydantic import Field

from drivers.registry import Registry
from drivers.units import FORBID_EXTRA, FieldError, quantity
from hil.config.toml import ConfigError, kind_table, unknown_key, validate

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

#: A requirement ID: a non-empty string (``"SPR-101"``), as test-management tools key them.
RequirementId = Annotated[str, Field(strict=True, min_length=1, max_length=200)]


@dataclass(frozen=True, slots=True)
class Reporting:
    """What a measurement reports besides its value and limits.

    Attributes
    ----------
    description : str
        What it verifies, in words.
    requirements : tuple of str
        The requirement IDs it verifies (into every report and the JUnit properties).
    marginal_low, marginal_high : float or None
        The marginal band, in the measurement's unit: a value inside the limits but below
        ``marginal_low`` or above ``marginal_high`` is MARGINAL (a pass that is close).
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    description: Annotated[str, Field(strict=True, max_length=2000)] = ""
    requirements: tuple[RequirementId, ...] = ()
    marginal_low: Annotated[float, quantity("")] | None = None
    marginal_high: Annotated[float, quantity("")] | None = None

    def check_band(self, low: float | None, high: float | None) -> None:
        """The marginal band inside the limits ``[low, high]``.

        Raises
        ------
        FieldError
            A band edge without its limit, or outside the limits.
        """
        for key, edge, limit in (
            ("marginal_low", self.marginal_low, low),
            ("marginal_high", self.marginal_high, high),
        ):
            if edge is None:
                continue
            if limit is None:
                raise FieldError(key, f"{edge:g}: there is no {key.split('_')[1]} limit to be marginal to")
            if not (low is None or edge >= low) or not (high is None or edge <= high):
                band = f"[{'-inf' if low is None else f'{low:g}'}, {'inf' if high is None else f'{high:g}'}]"
                raise FieldError(key, f"{edge:g} is outside the limits {band}")
        if (
            self.marginal_low is not None
            and self.marginal_high is not None
            and self.marginal_low > self.marginal_high
        ):
            raise FieldError("marginal_low", "is above marginal_high")


#: The reporting keys (:class:`Reporting`), which a criterion's inline table and every
#: assessment may carry.
REPORTING_KEYS = tuple(f.name for f in dataclasses.fields(Reporting))


@dataclass(frozen=True, slots=True)
class Window:
    """``t_start`` to ``t_end`` (s; ``None``: the run's end) of an assessment."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    t_start: Annotated[float, quantity("s", ge=0)] = 0.0
    t_end: Annotated[float, quantity("s", gt=0)] | None = None


@dataclass(frozen=True, slots=True)
class Assessment:
    """One ``[[assessments]]`` table, validated.

    Attributes
    ----------
    kind : str
        A registered kind (:data:`ASSESSMENT_KINDS`).
    name : str
        Its measurement's name (default ``"KIND SIGNAL"``).
    window : Window
        Where on the trace it looks (s).
    params : DataclassInstance
        The kind's own keys, as its ``Params`` dataclass.
    reporting : Reporting
        Description, requirement IDs, marginal band.
    """

    kind: str
    name: str
    window: Window
    params: Any
    reporting: Reporting = field(default_factory=Reporting)

    def document(self) -> dict[str, Any]:
        """The table as written (resolved): it parses back to this assessment."""
        return {
            "kind": self.kind,
            "name": self.name,
            **{k: v for k, v in dataclasses.asdict(self.window).items() if v is not None},
            **_plain(dataclasses.asdict(self.params)),
            **reporting_document(self.reporting),
        }


def reporting_document(reporting: Reporting) -> dict[str, Any]:
    """The reporting keys that differ from their defaults, as TOML values."""
    return _plain({k: v for k, v in dataclasses.asdict(reporting).items() if v not in (None, "", ())})


def _plain(table: dict[str, Any]) -> dict[str, Any]:
    """Tuples as lists and ``None`` left out: a TOML table."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if v is None:
            continue
        if isinstance(v, dict):
            v = _plain(v)
        out[k] = list(v) if isinstance(v, tuple) else v
    return out


@dataclass(frozen=True)
class RunShape:
    """What parse-time checks know of the run an assessment will judge.

    Attributes
    ----------
    file : Path
        The scenario file (relative paths in it are relative to its folder).
    duration : float
        The run's length (s).
    dt : float
        The control period (s).
    has_moves : bool
        The run has moves (a target to judge against); an open-loop run has none.
    """

    file: Path
    duration: float
    dt: float
    has_moves: bool = True


class AssessmentSpec(Protocol):
    """What the configuration needs of a registered assessment kind (its class)."""

    @property
    def Params(self) -> type[DataclassInstance]:
        """The kind's keys: a dataclass of pydantic-annotated fields."""
        ...

    @classmethod
    def default_name(cls, params: Any) -> str:
        """The measurement's name when the table gives none."""
        ...

    @classmethod
    def prepare(cls, params: Any, window: Window, reporting: Reporting, run: RunShape) -> Any:
        """``params`` checked for what pydantic cannot check alone (signals that exist, a
        baseline that fits the run) and resolved (a baseline's path made absolute).

        Raises
        ------
        FieldError
            Naming the key to blame.
        """
        ...

    @classmethod
    def evaluate(cls, assessment: Assessment, run: Any) -> Any:
        """The assessment's measurement (:class:`hil.data.measurements.Measurement`) on ``run``
        (:class:`hil.data.assessments.RunView`)."""
        ...


ASSESSMENT_KINDS: Registry[AssessmentSpec] = Registry("assessment kind", discover=("hil.data.assessments",))

_COMMON_KEYS = ("kind", "name", *(f.name for f in dataclasses.fields(Window)), *REPORTING_KEYS)


def parse_assessments(tables: Any, run: RunShape) -> tuple[Assessment, ...]:
    """The scenario's ``[[assessments]]``.

    Raises
    ------
    ConfigError
        An unknown kind or key, a bad value, a signal that does not exist, a window outside the
        run, a baseline that is missing or does not fit, a marginal band outside its limits.
    """
    file = run.file
    if not isinstance(tables, list):
        raise ConfigError(f"{file}: assessments: must be an array of tables ([[assessments]])")
    parsed: list[Assessment] = []
    for n, table in enumerate(tables):
        where = f"assessments[{n}]"
        kind, spec, own = kind_table(table, file, where, ASSESSMENT_KINDS, _COMMON_KEYS)
        name = table.get("name")
        if name is not None and (not isinstance(name, str) or not name.strip()):
            raise ConfigError(f"{file}: {where}.name: must be a non-empty string")
        window = validate(Window, _pick(table, Window), file, where)
        reporting = validate(Reporting, _pick(table, Reporting), file, where)
        params = validate(spec.Params, {k: v for k, v in table.items() if k in own}, file, where)
        end = run.duration if window.t_end is None else window.t_end
        if window.t_end is not None and window.t_end > run.duration + 1e-9:
            raise ConfigError(
                f"{file}: {where}.t_end: {window.t_end:g} s is after the run's end "
                f"(duration = {run.duration:g} s)"
            )
        if window.t_start >= end:
            raise ConfigError(
                f"{file}: {where}.t_start: {window.t_start:g} s is not before the window's end ({end:g} s)"
            )
        first = math.ceil(window.t_start / run.dt - 1e-9) * run.dt
        if first > end + 1e-9:  # (it was run, and failed with "no value in the window")
            raise ConfigError(
                f"{file}: {where}: the window {window.t_start:g}-{end:g} s holds no period "
                f"(one every {run.dt:g} s): nothing to judge"
            )
        try:
            params = spec.prepare(params, window, reporting, run)
        except FieldError as exc:
            raise ConfigError(f"{file}: {where}.{exc.key}: {exc}") from None
        name = name or spec.default_name(params)
        if any(a.name == name for a in parsed):
            raise ConfigError(f"{file}: {where}.name: {name!r} is the name of an earlier assessment")
        parsed.append(Assessment(kind, name, window, params, reporting))
    return tuple(parsed)


def _pick(table: dict[str, Any], schema: type) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(schema)}
    return {k: v for k, v in table.items() if k in names}


#: Criteria whose value is a limit with its unit and side (``"high"``: value <= limit).
NUMERIC_CRITERIA = {
    "final_error_max": "high",
    "peak_current_max": "high",
    "peak_voltage_max": "high",
    "fault_detected_within": "high",
}


def split_criteria(table: Any, file: Path | str) -> tuple[Any, dict[str, Reporting]]:
    """``[criteria]`` as its plain values and each criterion's :class:`Reporting` (a criterion
    given as an inline table ``{limit = ..., requirements = [...], ...}``).

    Raises
    ------
    ConfigError
        A table without ``limit``, an unknown key in it, a marginal band outside its limit.
    """
    if not isinstance(table, dict):
        return table, {}
    plain: dict[str, Any] = {}
    reporting: dict[str, Reporting] = {}
    for key, value in table.items():
        if key == "positions" or not isinstance(value, dict):
            plain[key] = value
            continue
        where = f"criteria.{key}"
        if "limit" not in value:
            raise ConfigError(f"{file}: {where}.limit: is required in a criterion's table (its value)")
        for sub in value:
            if sub != "limit" and sub not in REPORTING_KEYS:
                raise unknown_key(file, where, sub, ("limit", *REPORTING_KEYS))
        plain[key] = value["limit"]
        report = validate(Reporting, {k: v for k, v in value.items() if k != "limit"}, file, where)
        limit = value["limit"]
        side = NUMERIC_CRITERIA.get(key)
        try:
            if side is None:
                if report.marginal_low is not None or report.marginal_high is not None:
                    raise FieldError(
                        "marginal_high", "this criterion is not a number: it has no marginal band"
                    )
            elif isinstance(limit, int | float) and not isinstance(limit, bool) and math.isfinite(limit):
                report.check_band(0.0, float(limit))
        except FieldError as exc:
            raise ConfigError(f"{file}: {where}.{exc.key}: {exc}") from None
        reporting[key] = report
    return plain, reporting
