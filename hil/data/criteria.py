"""Pass/fail: a scenario's ``[criteria]`` checked against its run, as measurements.

A scenario that states no criteria is held to the implicit ones: the run reaches its end and
no fault is detected. Every run must reach its end (an interrupted run fails); a safe stop
counts as an end only when the scenario expects a fault (``fault_detected``), and a detected
fault of another kind fails the run whatever the other criteria say. A scenario with moves
that states no ``final_error_max`` is held to the bench's ``arrival_tolerance``: each move
within it at t_f *and* for :data:`~hil.control.feasibility.SETTLE_S` after (until the next
move), as feasibility is judged; a move with a position check at its t_f is judged by that,
and a scenario that expects a fault is about the fault.
"""

from __future__ import annotations

import datetime
import math
from typing import Any

import numpy as np

from hil.config import Criteria, Scenario
from hil.config.assessments import Reporting
from hil.control.feasibility import SETTLE_S
from hil.data.measurements import Measurement
from hil.data.outcome import LoopResult, SafetyEvent
from hil.data.trace import COLUMNS, TraceBuffer


def _check(
    name: str, value: Any, expected: str, passed: bool, reporting: Reporting | None = None
) -> Measurement:
    """A measurement that is not a number: its outcome is ``passed``."""
    return Measurement(
        name, value, expected=expected, verdict=bool(passed), reporting=reporting or Reporting()
    )


def evaluate_criteria(
    scenario: Scenario,
    trace: TraceBuffer,
    result: LoopResult,
    events: list[SafetyEvent],
    injected: list[tuple[float, str, str]],
    has_truth: bool,
) -> list[Measurement]:
    """Each criterion of ``scenario`` as a measurement of the run's ``trace`` and ``result``.

    Parameters
    ----------
    scenario : Scenario
        The scenario, its ``[criteria]`` and their reporting (requirement IDs, marginal bands).
    trace : TraceBuffer
        The run's rows.
    result : LoopResult
        How the run ended.
    events : list of SafetyEvent
        The faults the supervisor detected.
    injected : list of (float, str, str)
        The injector's log: ``(t, kind, "start" | "end")``.
    has_truth : bool
        The trace holds the true state (judge it, not the measurement).
    """
    c = scenario.criteria
    stated = c != Criteria()
    if not stated:
        c = Criteria(no_fault=True)
    rep = scenario.reporting
    data = trace.table()
    col = {name: data[:, n] for n, name in enumerate(COLUMNS)}
    t, u = col["t"], col["u"]
    pos = col["x"] if has_truth else col["x_meas"]
    cur = col["i"] if has_truth else col["i_meas"]
    command_unit = scenario.bench.command_unit
    first_fault = events[0].t if events else math.inf
    expects_fault = c.fault_detected is not None
    ended = result.reason == "completed" or (expects_fault and result.reason.startswith("safe stop"))
    checks = [
        _check(
            "run reaches its end",
            result.reason,
            "completed" + (" or safe stop" if expects_fault else ""),
            ended,
        )
    ]
    if not c.no_fault:
        # Explicit criteria do not excuse a fault the scenario did not ask for.
        unexpected = [
            e.kind
            for e in events
            if not (c.fault_detected in ("any", e.kind) or (expects_fault and e.kind == "retreat-done"))
        ] + result.faults[len(events) :]
        checks.append(_check("unexpected faults", unexpected, "none", not unexpected))

    def at(time: float) -> int:
        return int(np.argmin(np.abs(t - time)))

    judged = [
        (n, m)
        for n, m in enumerate(scenario.moves)
        if m.t_end < first_fault
        and m.t_end <= t[-1]
        # a move superseded by a re-plan before its end is judged by the re-plan
        and not any(o.t_start > m.t_start and o.t_start < m.t_end for o in scenario.moves)
    ]
    if c.final_error_max is not None:
        errors = [(abs(float(pos[at(m.t_end)]) - m.target), m.t_end) for _, m in judged]
        worst, when = max(errors, default=(math.nan, None))
        checks.append(
            Measurement(
                "final error at t_f",
                worst,
                "m",
                high=c.final_error_max,
                reporting=rep.get("final_error_max", Reporting()),
                source="criteria.final_error_max",
                signal="error",
                at_s=when,
                detail="" if errors else "no move ended before the run or its first fault",
            )
        )
    elif not expects_fault:
        # (A scenario that expects a fault is about the fault.) A move whose t_f has a position
        # check of its own is judged by it.
        half = scenario.bench.loop.dt / 2
        own = [(n, m) for n, m in judged if not any(abs(p.t - m.t_end) <= half for p in c.positions)]
        if own:
            checks.append(_arrival(scenario, own, t, pos))
    for key, name, values, unit, signal in (
        ("peak_current_max", "peak current", cur, "A", "current"),
        (
            "peak_voltage_max",
            "peak voltage" if command_unit == "V" else "peak current set-point",
            u,
            command_unit,
            "u",
        ),
    ):
        limit = getattr(c, key)
        if limit is not None:
            checks.append(_peak(name, values, unit, limit, key, rep.get(key, Reporting()), signal, t))
    checks += loop_health(scenario, result, len(t))
    checks += calibrations(scenario)
    if c.no_overrun:
        checks.append(
            Measurement(
                "real-time overruns",
                result.overruns,
                "",
                high=0,
                reporting=rep.get("no_overrun", Reporting()),
                source="criteria.no_overrun",
            )
        )
    if c.no_fault:
        kinds = [e.kind for e in events] + result.faults[len(events) :]
        checks.append(
            _check("faults detected", kinds, "none", not result.faults, rep.get("no_fault"))
            if stated
            else _check("faults detected", kinds, "none (implicit: no [criteria])", not result.faults)
        )
    if c.fault_detected is not None:
        kinds = [e.kind for e in events]
        ok = bool(kinds) if c.fault_detected == "any" else c.fault_detected in kinds
        checks.append(_check("fault detected", kinds, c.fault_detected, ok, rep.get("fault_detected")))
    if c.fault_detected_within is not None:
        starts = [entry[0] for entry in injected if entry[2] == "start"]
        latency = first_fault - min(starts) if starts and events else math.inf
        checks.append(
            Measurement(
                "detection time",
                latency,
                "s",
                high=c.fault_detected_within,
                reporting=rep.get("fault_detected_within", Reporting()),
                source="criteria.fault_detected_within",
                at_s=first_fault if events else None,
                detail="" if events else "no fault was detected",
            )
        )
    if c.safe_state:
        braked = [e.t for e in events if e.reaction == "brake"]
        safe = rep.get("safe_state", Reporting())
        if braked:
            after = np.abs(u[t >= braked[0] - 1e-12])
            checks.append(
                Measurement(
                    f"0 {command_unit} from the brake on",
                    float(np.max(after)),
                    command_unit,
                    low=0.0,
                    high=0.0,
                    reporting=safe,
                    source="criteria.safe_state",
                    signal="u",
                    at_s=braked[0],
                )
            )
        else:
            checks.append(_check(f"0 {command_unit} from the brake on", "no brake", "brake", False, safe))
        checks.append(
            Measurement(
                f"last command 0 {command_unit}",
                float(u[-1]),
                command_unit,
                low=0.0,
                high=0.0,
                reporting=safe,
                source="criteria.safe_state",
                at_s=float(t[-1]),
            )
        )
    for n, p in enumerate(c.positions):
        k = at(p.t)
        margin = p.marginal_tolerance
        checks.append(
            Measurement(
                f"position at {p.t:g} s",
                float(pos[k]),
                "m",
                low=p.target - p.tolerance,
                high=p.target + p.tolerance,
                reporting=Reporting(
                    description=p.description,
                    requirements=p.requirements,
                    marginal_low=None if margin is None else p.target - margin,
                    marginal_high=None if margin is None else p.target + margin,
                ),
                source=f"criteria.positions[{n}]",
                signal="position",
                at_s=float(t[k]),
            )
        )
    return checks


def calibrations(scenario: Scenario, today: datetime.date | None = None) -> list[Measurement]:
    """Each instrument of ``[station]`` with a calibration date, as the days left until it is
    due (today, UTC): MARGINAL once past it (``[station] expired_calibration = "refuse"`` refuses
    the run before it starts instead, :func:`refuse_expired`)."""
    today = today or datetime.datetime.now(datetime.UTC).date()
    out = []
    for inst in scenario.bench.station.instruments:
        if not inst.calibration_due:
            continue
        due = datetime.date.fromisoformat(inst.calibration_due)
        out.append(
            Measurement(
                f"calibration of {inst.name}",
                float((due - today).days),
                "d",
                reporting=Reporting(marginal_low=0.0),
                source="[station] instruments",
                detail=f"due {inst.calibration_due}" + (", expired" if inst.expired_on(today) else ""),
            )
        )
    return out


def refuse_expired(scenario: Scenario, today: datetime.date | None = None) -> None:
    """Refuse a run whose station keeps an instrument past its calibration date, where
    ``[station] expired_calibration = "refuse"``.

    Raises
    ------
    ConfigError
        One line naming the instrument and its date.
    """
    from hil.config import ConfigError

    station = scenario.bench.station
    today = today or datetime.datetime.now(datetime.UTC).date()
    if station.expired_calibration != "refuse":
        return
    for inst in station.instruments:
        if inst.expired_on(today):
            raise ConfigError(
                f"[station] instrument {inst.name!r}: calibration due {inst.calibration_due}, today is "
                f'{today.isoformat()} (expired_calibration = "refuse")'
            )


def loop_health(scenario: Scenario, result: LoopResult, rows: int) -> list[Measurement]:
    """Whether the loop ran as configured: the share of periods skipped and late, and the
    longest stall, against ``[loop]``'s ``skipped_max``, ``overruns_max`` and
    ``longest_stall_max_s`` (a scenario's ``[loop]`` relaxes them). A run whose loop lost a
    third of its periods passed without a word about it."""
    loop = scenario.bench.loop
    periods = max(rows - 1, 1) + result.skipped_periods  # (the rows less the stop, and those skipped)

    def share(name: str, count: int, key: str, what: str) -> Measurement:
        detail = f"{count} {what} {periods} periods"
        return Measurement(
            name, count / periods, "", high=getattr(loop, key), source=f"[loop] {key}", detail=detail
        )

    return [
        share("skipped periods", result.skipped_periods, "skipped_max", "of"),
        share("late periods", result.overruns, "overruns_max", "overruns in"),
        Measurement(
            "longest stall",
            result.longest_stall_s,
            "s",
            high=loop.longest_stall_max_s,
            source="[loop] longest_stall_max_s",
        ),
    ]


def _peak(
    name: str,
    values: np.ndarray,
    unit: str,
    limit: float,
    key: str,
    reporting: Reporting,
    signal: str,
    t: np.ndarray,
) -> Measurement:
    """The largest ``|values|`` against ``limit`` (criterion ``key``), where it was."""
    magnitude = np.abs(values)
    known = np.isfinite(magnitude).any()
    k = int(np.nanargmax(magnitude)) if known else 0
    return Measurement(
        name,
        float(magnitude[k]) if known else math.nan,
        unit,
        high=limit,
        reporting=reporting,
        source=f"criteria.{key}",
        signal=signal,
        at_s=float(t[k]),
    )


def _arrival(
    scenario: Scenario, judged: list[tuple[int, Any]], t: np.ndarray, pos: np.ndarray
) -> Measurement:
    """The implicit arrival measurement: the largest |position - target| of each judged move
    from its t_f for :data:`SETTLE_S` (or to the next move, or the run's end)."""
    tolerance = scenario.bench.controller.arrival_tolerance
    starts = [m.t_start for m in scenario.moves]
    worst, when, move_at = -math.inf, None, None
    for _, m in judged:
        until = min([m.t_end + SETTLE_S, *(s for s in starts if s > m.t_end - 1e-12)])
        rows = (t >= m.t_end - 1e-9) & (t <= until + 1e-9)
        err = np.abs(pos[rows] - m.target)
        if not err.size:
            continue
        k = int(np.nanargmax(err)) if np.isfinite(err).any() else 0
        if not err[k] <= worst:
            worst, when, move_at = float(err[k]), float(t[rows][k]), m.t_end
    return Measurement(
        f"arrival error (t_f and {SETTLE_S:g} s after)",
        worst if when is not None else math.nan,
        "m",
        high=tolerance,
        source="[controller] arrival_tolerance (implicit: the scenario states no final_error_max)",
        signal="error",
        at_s=when,
        detail=f"largest at {when:.4g} s, of the move due at {move_at:.4g} s" if when is not None else "",
    )
