"""``bounds``: a signal inside ``[low, high]`` over a window (Simulink Test's bounds check)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import numpy as np

from drivers.units import FORBID_EXTRA, FieldError, quantity
from hil.config.assessments import ASSESSMENT_KINDS, Assessment, Reporting, RunShape, Window
from hil.data.assessments import AssessmentKind, RunView, measurement, spans
from hil.data.measurements import Measurement


@dataclass(frozen=True, slots=True)
class BoundsParams:
    """``signal`` must stay at or above ``low`` and at or below ``high`` (its unit)."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    signal: str
    low: Annotated[float, quantity("")] | None = None
    high: Annotated[float, quantity("")] | None = None


@ASSESSMENT_KINDS.register("bounds", "a signal inside [low, high] over a window")
class Bounds(AssessmentKind):
    """The measurement is the signal's extreme nearest its limits over the window."""

    Params = BoundsParams

    @classmethod
    def prepare(cls, params: Any, window: Window, reporting: Reporting, run: RunShape) -> Any:
        params = super().prepare(params, window, reporting, run)
        if params.low is None and params.high is None:
            raise FieldError("high", "a bounds assessment needs low, high or both")
        if params.low is not None and params.high is not None and params.low > params.high:
            raise FieldError("low", f"{params.low:g} is above high ({params.high:g})")
        reporting.check_band(params.low, params.high)
        return params

    @classmethod
    def evaluate(cls, assessment: Assessment, run: RunView) -> Measurement:
        p: BoundsParams = assessment.params
        rows = run.rows(assessment.window)
        y, t = run.columns[p.signal][rows], run.t[rows]
        unit = run.units[p.signal]
        finite = np.isfinite(y)
        if not finite.any():
            return measurement(
                assessment, math.nan, unit, low=p.low, high=p.high, detail="no value in the window"
            )
        # The extreme with the least margin: the maximum against high, the minimum against low.
        candidates = []
        if p.high is not None:
            k = int(np.nanargmax(y))
            candidates.append((p.high - y[k], k))
        if p.low is not None:
            k = int(np.nanargmin(y))
            candidates.append((y[k] - p.low, k))
        _, k = min(candidates)
        outside = finite & (
            ((y > p.high) if p.high is not None else False) | ((y < p.low) if p.low is not None else False)
        )
        detail = ""
        if outside.any():
            first, last = spans(outside)[0]
            count = len(spans(outside))
            detail = (
                f"outside from {t[first]:.4g} s to {t[last]:.4g} s"
                + (f" (and {count - 1} more stretches)" if count > 1 else "")
                + f", worst {y[k]:.4g} {unit} at {t[k]:.4g} s"
            )
        elif not finite.all():
            detail = f"{int((~finite).sum())} rows without a value"
        return measurement(
            assessment, float(y[k]), unit, low=p.low, high=p.high, at_s=float(t[k]), detail=detail
        )
