"""``settle``: within a tolerance of a target from a time on, and staying there."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import numpy as np

from drivers.units import FORBID_EXTRA, FieldError, quantity
from hil.config.assessments import ASSESSMENT_KINDS, Assessment, Reporting, RunShape, Window
from hil.data.assessments import SIGNALS, AssessmentKind, RunView, measurement
from hil.data.measurements import Measurement


@dataclass(frozen=True, slots=True)
class SettleParams:
    """``signal`` within ``tolerance`` of ``target`` (its unit) over the whole window (from
    ``t_start`` on); without ``target``, of the move's target column (a position signal)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    tolerance: Annotated[float, quantity("", gt=0)]
    signal: str = "position"
    target: Annotated[float, quantity("")] | None = None


@ASSESSMENT_KINDS.register("settle", "within a tolerance from a time on, and staying there")
class Settle(AssessmentKind):
    """The measurement is the largest deviation from the target over the window."""

    Params = SettleParams

    @classmethod
    def prepare(cls, params: Any, window: Window, reporting: Reporting, run: RunShape) -> Any:
        params = super().prepare(params, window, reporting, run)
        if params.target is None and SIGNALS[params.signal] != "m":
            raise FieldError("target", f"is required: {params.signal} is not a position (the move's target)")
        if params.target is None and not run.has_moves:
            raise FieldError("target", "is required: an open-loop run has no move, so no target to settle at")
        reporting.check_band(0.0, params.tolerance)
        return params

    @classmethod
    def evaluate(cls, assessment: Assessment, run: RunView) -> Measurement:
        p: SettleParams = assessment.params
        rows = run.rows(assessment.window)
        t = run.t[rows]
        reference = run.columns["target"][rows] if p.target is None else p.target
        deviation = np.abs(run.columns[p.signal][rows] - reference)
        unit = run.units[p.signal]
        if not np.isfinite(deviation).any():
            return measurement(assessment, math.nan, unit, high=p.tolerance, detail="no value in the window")
        k = int(np.nanargmax(deviation))
        outside = ~(deviation <= p.tolerance)
        if outside.any():
            last = int(np.flatnonzero(outside)[-1])
            detail = (
                f"outside the tolerance last at {t[last]:.4g} s; "
                f"worst {deviation[k]:.4g} {unit} at {t[k]:.4g} s"
            )
        else:
            detail = f"within {p.tolerance:g} {unit} from {t[0]:.4g} s on"
        return measurement(
            assessment, float(deviation[k]), unit, high=p.tolerance, at_s=float(t[k]), detail=detail
        )
