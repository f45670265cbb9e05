"""Measurements: a run's named values with their units, limits, marginal bands and outcome.

Every criterion and every signal assessment of a scenario is one :class:`Measurement`. A
numeric one is judged against its limits as OpenHTF judges ``InRange`` with a marginal band:

- outside ``[low, high]`` (or not a finite number): FAIL;
- inside, but below ``marginal_low`` or above ``marginal_high``: MARGINAL, a pass that is close;
- otherwise PASS.

A measurement that is not a number (the faults detected, how the run ended) has its outcome
from the check that made it. The run's verdict is FAIL if any measurement fails, MARGINAL if
any is marginal, PASS otherwise; MARGINAL passes (exit status 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from hil.config.assessments import Reporting

PASS, MARGINAL, FAIL = "PASS", "MARGINAL", "FAIL"


@dataclass
class Measurement:
    """One named measurement of a run.

    Attributes
    ----------
    name : str
        What was measured (``"final error at t_f"``).
    value : float, str, list or None
        The value, in ``unit``.
    unit : str
        SI unit of ``value`` and the limits (``""`` for none).
    low, high : float or None
        The limits (inclusive).
    reporting : Reporting
        Description, requirement IDs and marginal band.
    source : str
        Where the limit came from (``"criteria.final_error_max"``, or the bench key of an
        implicit one).
    expected : str
        The limit in words, for a measurement that is not a number.
    verdict : bool or None
        The outcome of a measurement that is not a number (pass or fail).
    at_s : float or None
        Where on the trace it was decided: the worst point, or the first failure (s).
    detail : str
        Where and by how much it failed, or what it found.
    signal : str or None
        The trace signal it judges (for the plots).
    window : (float, float or None) or None
        The stretch of the trace it looked at (s; ``None`` end: the run's end).
    """

    name: str
    value: Any
    unit: str = ""
    low: float | None = None
    high: float | None = None
    reporting: Reporting = field(default_factory=Reporting)
    source: str = ""
    expected: str = ""
    verdict: bool | None = None
    at_s: float | None = None
    detail: str = ""
    signal: str | None = None
    window: tuple[float, float | None] | None = None

    @property
    def numeric(self) -> bool:
        return self.verdict is None

    @property
    def outcome(self) -> str:
        """PASS, MARGINAL or FAIL."""
        if not self.numeric:
            return PASS if self.verdict else FAIL
        v = self.value
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            return FAIL
        if (self.low is not None and v < self.low) or (self.high is not None and v > self.high):
            return FAIL
        r = self.reporting
        if (r.marginal_low is not None and v < r.marginal_low) or (
            r.marginal_high is not None and v > r.marginal_high
        ):
            return MARGINAL
        return PASS

    @property
    def margin(self) -> float | None:
        """How far inside its nearest limit the value is (in ``unit``; negative: outside)."""
        v = self.value
        if not self.numeric or not isinstance(v, int | float) or not math.isfinite(v):
            return None
        gaps = [v - self.low] if self.low is not None else []
        gaps += [self.high - v] if self.high is not None else []
        return min(gaps) if gaps else None

    @property
    def limit_text(self) -> str:
        """The limits in words: ``<= 0.0005 m``, ``[0.049, 0.051] m``, or :attr:`expected`."""
        if not self.numeric:
            return self.expected
        unit = f" {self.unit}" if self.unit else ""
        if self.low is not None and self.high is not None:
            return f"[{self.low:.6g}, {self.high:.6g}]{unit}"
        if self.high is not None:
            return f"<= {self.high:.6g}{unit}"
        if self.low is not None:
            return f">= {self.low:.6g}{unit}"
        return "(recorded)"

    def as_dict(self) -> dict[str, Any]:
        """The measurement as ``metrics.json`` holds it."""
        r = self.reporting
        return {
            "name": self.name,
            "value": self.value,
            "unit": self.unit,
            "low": self.low,
            "high": self.high,
            "marginal_low": r.marginal_low,
            "marginal_high": r.marginal_high,
            "limit": self.limit_text,
            "outcome": self.outcome,
            "passed": self.outcome != FAIL,
            "margin": self.margin,
            "requirements": list(r.requirements),
            "description": r.description,
            "source": self.source,
            "at_s": self.at_s,
            "detail": self.detail,
            "signal": self.signal,
            "window": list(self.window) if self.window else None,
        }


def verdict(measurements: list[dict[str, Any]]) -> str:
    """FAIL if any measurement fails, MARGINAL if any is marginal, else PASS."""
    outcomes = {m["outcome"] for m in measurements}
    return FAIL if FAIL in outcomes else MARGINAL if MARGINAL in outcomes else PASS


def marginal_text(m: dict[str, Any]) -> str:
    """A measurement's marginal band in words (``"marginal above 5 A"``, ``"marginal outside
    [0.049, 0.051] m"``), or ``""`` where it has none."""
    lo, hi = m.get("marginal_low"), m.get("marginal_high")
    unit = f" {m['unit']}" if m.get("unit") else ""
    if lo is not None and hi is not None:
        return f"marginal outside [{lo:.6g}, {hi:.6g}]{unit}"
    if hi is not None:
        return f"marginal above {hi:.6g}{unit}"
    if lo is not None:
        return f"marginal below {lo:.6g}{unit}"
    return ""


def limits_text(m: dict[str, Any]) -> str:
    """The limit and the marginal band of a measurement, in words: ``<= 6 A, marginal above 5 A``."""
    band = marginal_text(m)
    return f"{m['limit']}, {band}" if band else str(m["limit"])


def describe(m: dict[str, Any]) -> str:
    """A measurement as one line: ``name: value unit (limit L, marginal M; where)``."""
    value = m["value"]
    if isinstance(value, float):
        shown = f"{value:.4g}" + (f" {m['unit']}" if m["unit"] else "")
    else:
        shown = str(value)
    extra = f"; {m['detail']}" if m.get("detail") and m["outcome"] != PASS else ""
    reqs = f" [{', '.join(m['requirements'])}]" if m.get("requirements") else ""
    return f"{m['name']}: {shown} (limit {limits_text(m)}{extra}){reqs}"
