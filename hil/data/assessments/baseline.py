"""``baseline``: the trace against a reference run or data file, with absolute, relative and time
tolerance (Simulink Test's baseline criteria).

At each instant the reference's band is its range over ``t +- time_tol``; the run's signal may
lie outside that band by at most ``max(abs_tol, rel_tol * |reference|)``. The measurement is the
largest distance outside the band over that tolerance (1: at the tolerance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import Field

from drivers.units import FORBID_EXTRA, FieldError, quantity
from hil.config.assessments import ASSESSMENT_KINDS, Assessment, Reporting, RunShape, Window
from hil.config.toml import ConfigError
from hil.data.assessments import AssessmentKind, RunView, derived, measurement
from hil.data.measurements import Measurement
from hil.data.readers import READERS


@dataclass(frozen=True, slots=True)
class BaselineParams:
    """``signal`` of the run against the same column of ``file`` (a run folder, or a data file
    with a ``t`` column on the run's time grid: ``trace.csv``, ``trace.mf4``, ...); the
    tolerances are in the signal's unit (``abs_tol``) and relative to the reference."""

    __pydantic_config__: ClassVar = FORBID_EXTRA

    file: Annotated[str, Field(strict=True, min_length=1)]
    signal: str = "position"
    abs_tol: Annotated[float, quantity("", ge=0)] = 0.0
    rel_tol: Annotated[float, quantity("1", ge=0, le=10.0)] = 0.0
    time_tol: Annotated[float, quantity("s", ge=0, le=100.0)] = 0.0


def read_baseline(path: Path) -> dict[str, np.ndarray]:
    """The reference's columns, with the derived signals.

    Raises
    ------
    FieldError
        On ``file``: missing, unreadable, or without a ``t`` column.
    """
    if not path.exists():
        raise FieldError("file", f"{path} does not exist")
    key = "folder" if path.is_dir() else path.suffix
    if key not in READERS:
        raise FieldError(
            "file", f"{path}: unknown data format {path.suffix!r} ({', '.join(READERS.names())})"
        )
    try:
        table = READERS.get(key)(path)
    except ConfigError as exc:
        raise FieldError("file", str(exc)) from None
    except Exception as exc:
        raise FieldError("file", f"{path}: cannot read: {exc}") from None
    if "t" not in table:
        raise FieldError("file", f"{path}: has no t column")
    return derived({k: np.asarray(v, dtype=float) for k, v in table.items() if not k.startswith("__")})


@ASSESSMENT_KINDS.register(
    "baseline", "the trace against a reference run, absolute, relative and time tolerance"
)
class Baseline(AssessmentKind):
    """The measurement is the largest excess over the band, in tolerances (limit 1)."""

    Params = BaselineParams

    @classmethod
    def default_name(cls, params: Any) -> str:
        return f"baseline {params.signal} against {Path(params.file).name}"

    @classmethod
    def prepare(cls, params: Any, window: Window, reporting: Reporting, run: RunShape) -> Any:
        params = super().prepare(params, window, reporting, run)
        if params.abs_tol == 0.0 and params.rel_tol == 0.0:
            raise FieldError("abs_tol", "a baseline needs abs_tol, rel_tol or both")
        path = Path(params.file).expanduser()
        if not path.is_absolute():
            path = run.file.parent / path
        ref = read_baseline(path)
        t = ref["t"]
        if len(t) < 2 or not np.all(np.diff(t) > 0):
            raise FieldError("file", f"{path}: its t column is not increasing")
        period = float(np.median(np.diff(t)))
        if abs(period - run.dt) > 1e-6 * run.dt:
            raise FieldError(
                "file", f"{path}: a period of {period:g} s, the run's is {run.dt:g} s (another rate)"
            )
        rows = round(run.duration / run.dt) + 1
        if abs(len(t) - rows) > 1:
            raise FieldError(
                "file",
                f"{path}: {len(t)} rows, the run has {rows} "
                f"({run.duration:g} s at {1 / run.dt:g} Hz: another length)",
            )
        if params.signal not in ref or not np.isfinite(ref[params.signal]).any():
            raise FieldError("signal", f"{path} has no {params.signal!r} (has: {', '.join(sorted(ref))})")
        reporting.check_band(0.0, 1.0)
        return replace(params, file=str(path.resolve()))

    @classmethod
    def evaluate(cls, assessment: Assessment, run: RunView) -> Measurement:
        from scipy.ndimage import maximum_filter1d, minimum_filter1d

        p: BaselineParams = assessment.params
        ref = read_baseline(Path(p.file))
        rows = run.rows(assessment.window)
        t = run.t[rows]
        dt = run.dt or 1.0
        # The reference on the run's grid (same rate; the nearest row of each instant).
        index = np.clip(np.searchsorted(ref["t"], run.t - dt / 2), 0, len(ref["t"]) - 1)
        width = 2 * round(p.time_tol / dt) + 1
        r = ref[p.signal][index]
        # A NaN reference row does not constrain the band.
        high = maximum_filter1d(np.where(np.isfinite(r), r, -np.inf), width, mode="nearest")[rows]
        low = minimum_filter1d(np.where(np.isfinite(r), r, np.inf), width, mode="nearest")[rows]
        y = run.columns[p.signal][rows]
        tol = np.maximum(p.abs_tol, p.rel_tol * np.abs(r[rows]))
        outside = np.maximum(np.maximum(low - y, y - high), 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(outside > 0, outside / tol, 0.0)
        ratio = np.where(np.isfinite(y) | ~np.isfinite(r[rows]), ratio, np.inf)  # a lost sample fails
        if not len(ratio):
            return measurement(assessment, math.nan, "of tolerance", high=1.0, detail="no row in the window")
        k = int(np.argmax(ratio))
        unit = run.units[p.signal]
        detail = (
            f"largest {outside[k]:.4g} {unit} outside the reference's band at {t[k]:.4g} s "
            f"(tolerance {tol[k]:.4g} {unit})"
        )
        return measurement(
            assessment, float(ratio[k]), "of tolerance", high=1.0, at_s=float(t[k]), detail=detail
        )
