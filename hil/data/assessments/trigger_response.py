"""``trigger_response``: whenever a condition becomes true, another holds within ``within`` s and
for at least ``hold`` s (Simulink Test's trigger-response, VeriStand's expected value with delay)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import Field

from drivers.units import FORBID_EXTRA, FieldError, quantity
from hil.config.assessments import ASSESSMENT_KINDS, Assessment, Reporting, RunShape, Window
from hil.data.assessments import AssessmentKind, RunView, check_signal, measurement, spans
from hil.data.measurements import Measurement


@dataclass(frozen=True, slots=True)
class Condition:
    """``signal`` above ``above`` and/or below ``below`` (its unit; strict)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    signal: str
    above: Annotated[float, quantity("")] | None = None
    below: Annotated[float, quantity("")] | None = None

    def holds(self, run: RunView, rows: np.ndarray) -> np.ndarray:
        y = run.columns[self.signal][rows]
        ok = np.isfinite(y)
        if self.above is not None:
            ok &= y > self.above
        if self.below is not None:
            ok &= y < self.below
        return ok

    def text(self, unit: str) -> str:
        parts = ([f"> {self.above:g}"] if self.above is not None else []) + (
            [f"< {self.below:g}"] if self.below is not None else []
        )
        return f"{self.signal} {' and '.join(parts)} {unit}".rstrip()


@dataclass(frozen=True, slots=True)
class TriggerResponseParams:
    """When ``trigger`` becomes true, ``response`` must be true within ``within`` s (of the
    trigger) and stay so at least ``hold`` s; ``require_trigger``: a trigger that never comes
    fails (a reaction that was never provoked is not verified)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    trigger: Condition
    response: Condition
    within: Annotated[float, quantity("s", ge=0, le=1e4)]
    hold: Annotated[float, quantity("s", ge=0, le=1e4)] = 0.0
    require_trigger: Annotated[bool, Field(strict=True)] = True


@ASSESSMENT_KINDS.register(
    "trigger_response", "when a condition becomes true, another holds within d s for h s"
)
class TriggerResponse(AssessmentKind):
    """The measurement is the longest response delay over every trigger (s), against ``within``.

    A response stretch that runs to the window's end counts as held: the signal never left.
    """

    Params = TriggerResponseParams
    signal_keys = ()

    @classmethod
    def default_name(cls, params: Any) -> str:
        return f"response of {params.response.signal} to {params.trigger.signal}"

    @classmethod
    def prepare(cls, params: Any, window: Window, reporting: Reporting, run: RunShape) -> Any:
        for key, cond in (("trigger", params.trigger), ("response", params.response)):
            check_signal(f"{key}.signal", cond.signal)
            if cond.above is None and cond.below is None:
                raise FieldError(f"{key}.above", "a condition needs above, below or both")
        reporting.check_band(0.0, params.within)
        return params

    @classmethod
    def evaluate(cls, assessment: Assessment, run: RunView) -> Measurement:
        p: TriggerResponseParams = assessment.params
        rows = run.rows(assessment.window)
        t = run.t[rows]
        dt = run.dt
        trig = p.trigger.holds(run, rows)
        resp = p.response.holds(run, rows)
        # A rising edge; true at the window's start counts as one.
        edges = np.flatnonzero(trig & ~np.concatenate(([False], trig[:-1])))
        stretches = spans(resp)
        worst, worst_at, failures = -math.inf, None, []
        for k in edges:
            delay = math.inf
            for first, last in stretches:
                if last < k:
                    continue
                start = max(first, int(k))
                held = t[last] - t[start] + dt
                if held >= p.hold - 1e-9 or last == len(t) - 1:
                    delay = t[start] - t[k]
                    break
            if delay > p.within + 1e-9:
                failures.append(float(t[k]))
            if delay > worst:
                worst, worst_at = delay, float(t[k])
        unit = run.units[p.response.signal]
        what = f"{p.response.text(unit)} within {p.within:g} s for {p.hold:g} s"
        if not len(edges):
            return measurement(
                assessment,
                math.nan if p.require_trigger else 0.0,
                "s",
                high=p.within,
                detail=f"the trigger ({p.trigger.text(run.units[p.trigger.signal])}) never became true",
            )
        detail = f"{len(edges)} trigger(s); {what}"
        if failures:
            late = "never" if math.isinf(worst) else f"after {worst:.4g} s"
            detail = (
                f"{len(failures)} of {len(edges)} trigger(s) not answered in time, first at "
                f"{failures[0]:.4g} s (worst: {late}); wanted {what}"
            )
        return measurement(assessment, float(worst), "s", high=p.within, at_s=worst_at, detail=detail)
