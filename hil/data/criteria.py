"""Pass/fail: a scenario's ``[criteria]`` checked against its run.

A scenario that states no criteria is held to the implicit ones: the run reaches its end and
no fault is detected. Every run must reach its end (an interrupted run fails); a safe stop
counts as an end only when the scenario expects a fault (``fault_detected``), and a detected
fault of another kind fails the run whatever the other criteria say.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.config import Criteria, Scenario
from hil.data.outcome import LoopResult, SafetyEvent
from hil.data.trace import COLUMNS, TraceBuffer


def _check(name: str, value: Any, limit: Any, passed: bool) -> dict[str, Any]:
    return {"criterion": name, "value": value, "limit": limit, "passed": bool(passed)}


def evaluate_criteria(
    scenario: Scenario,
    trace: TraceBuffer,
    result: LoopResult,
    events: list[SafetyEvent],
    injected: list[tuple[float, str, str]],
    has_truth: bool,
) -> list[dict[str, Any]]:
    """Each criterion of ``scenario`` checked against the run's ``trace`` and ``result``.

    Parameters
    ----------
    scenario : Scenario
        The scenario and its ``[criteria]``.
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
    if c == Criteria():
        c = Criteria(no_fault=True)
    data = trace.table()
    col = {name: data[:, n] for n, name in enumerate(COLUMNS)}
    t, u = col["t"], col["u"]
    pos = col["x"] if has_truth else col["x_meas"]
    cur = col["i"] if has_truth else col["i_meas"]
    first_fault = events[0].t if events else math.inf
    expects_fault = c.fault_detected is not None
    checks = [
        _check(
            "run reaches its end",
            result.reason,
            "completed" + (" or safe stop" if expects_fault else ""),
            result.reason == "completed" or (expects_fault and result.reason.startswith("safe stop")),
        )
    ]
    if not c.no_fault:
        # Explicit criteria do not excuse a fault the scenario did not ask for.
        unexpected = [
            e.kind
            for e in events
            if not (c.fault_detected in ("any", e.kind) or (expects_fault and e.kind == "retreat-done"))
        ] + result.faults[len(events) :]
        checks.append(_check("unexpected faults", unexpected, [], not unexpected))

    def at(time: float) -> int:
        return int(np.argmin(np.abs(t - time)))

    if c.final_error_max is not None:
        errors = [
            abs(float(pos[at(m.t_end)]) - m.target)
            for m in scenario.moves
            if m.t_end < first_fault
            and m.t_end <= t[-1]
            # a move superseded by a re-plan before its end is judged by the re-plan
            and not any(n.t_start > m.t_start and n.t_start < m.t_end for n in scenario.moves)
        ]
        worst = max(errors, default=math.nan)
        checks.append(
            _check(
                "final error at t_f (m)",
                worst,
                c.final_error_max,
                bool(errors) and worst <= c.final_error_max,
            )
        )
    if c.peak_current_max is not None:
        peak = float(np.nanmax(np.abs(cur)))
        checks.append(_check("peak current (A)", peak, c.peak_current_max, peak <= c.peak_current_max))
    if c.peak_voltage_max is not None:
        peak = float(np.nanmax(np.abs(u)))
        checks.append(_check("peak voltage (V)", peak, c.peak_voltage_max, peak <= c.peak_voltage_max))
    if c.no_overrun:
        checks.append(_check("real-time overruns", result.overruns, 0, result.overruns == 0))
    if c.no_fault:
        checks.append(
            _check(
                "faults detected",
                [e.kind for e in events] + result.faults[len(events) :],
                [],
                not result.faults,
            )
        )
    if c.fault_detected is not None:
        kinds = [e.kind for e in events]
        ok = bool(kinds) if c.fault_detected == "any" else c.fault_detected in kinds
        checks.append(_check("fault detected", kinds, c.fault_detected, ok))
    if c.fault_detected_within is not None:
        starts = [entry[0] for entry in injected if entry[2] == "start"]
        latency = first_fault - min(starts) if starts and events else math.inf
        checks.append(
            _check("detection time (s)", latency, c.fault_detected_within, latency <= c.fault_detected_within)
        )
    if c.safe_state:
        braked = [e.t for e in events if e.reaction == "brake"]
        if braked:
            after = u[t >= braked[0] - 1e-12]
            ok = bool(np.all(after == 0.0))
            checks.append(_check("0 V from the brake on", float(np.max(np.abs(after))), 0.0, ok))
        else:
            checks.append(_check("0 V from the brake on", "no brake", "brake", False))
        checks.append(_check("last command 0 V", float(u[-1]), 0.0, u[-1] == 0.0))
    for p in c.positions:
        value = float(pos[at(p.t)])
        checks.append(
            _check(
                f"position at {p.t:g} s (m)",
                value,
                f"{p.target:g} +- {p.tolerance:g}",
                abs(value - p.target) <= p.tolerance,
            )
        )
    return checks


def describe(check: dict[str, Any]) -> str:
    """A criterion's outcome as one line: ``name: value (limit L)``."""
    value = check["value"]
    shown = f"{value:.4g}" if isinstance(value, float) else str(value)
    return f"{check['criterion']}: {shown} (limit {check['limit']})"
