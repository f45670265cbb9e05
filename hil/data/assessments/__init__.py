"""Signal assessments over a run's trace, one kind a module, registered in
:data:`~hil.config.assessments.ASSESSMENT_KINDS` (as Simulink Test's and VeriStand's):

- ``bounds``: a signal inside ``[low, high]`` over a window;
- ``trigger_response``: whenever a condition becomes true, another holds within ``within`` s
  and for at least ``hold`` s;
- ``baseline``: the trace against a reference run or file, with absolute, relative and time
  tolerance;
- ``settle``: within a tolerance of a target from a time on, and staying there.

Each gives one :class:`~hil.data.measurements.Measurement` that says where and by how much it
failed. Adding a kind is one module with one class and its registration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from drivers.units import FieldError
from hil.config.assessments import Assessment, Reporting, RunShape, Window
from hil.data.measurements import Measurement

#: The signals an assessment may name, with their SI units: the trace's columns and the
#: derived ``position`` (true where known, else measured), ``speed`` (true, else estimated),
#: ``current`` (true, else measured) and ``error`` (``position - target``). ``u`` and
#: ``u_demand`` are in A on a current-commanded drive.
SIGNALS = {
    "x": "m", "v": "m/s", "i": "A", "u": "V", "u_demand": "V", "target": "m", "x_meas": "m",
    "i_meas": "A", "x_hat": "m", "v_hat": "m/s", "i_hat": "A", "stale": "", "skipped": "",
    "jitter_us": "us", "step_us": "us", "estimator_us": "us", "controller_us": "us",
    "position": "m", "speed": "m/s", "current": "A", "error": "m",
}  # fmt: skip


#: The signals only a simulated run has (the true state).
TRUE_STATE = ("x", "v", "i")


def truth_signals(assessment: Assessment) -> list[str]:
    """The true-state signals ``assessment`` judges."""
    p = assessment.params
    named = [getattr(p, "signal", None)] + [
        getattr(getattr(p, c, None), "signal", None) for c in ("trigger", "response")
    ]
    return [s for s in named if s in TRUE_STATE]


def check_signal(key: str, name: str) -> None:
    """``name`` is a signal of :data:`SIGNALS`, else a :class:`FieldError` on ``key``."""
    if name not in SIGNALS:
        import difflib

        close = difflib.get_close_matches(name, SIGNALS, n=1, cutoff=0.5)
        hint = f"; did you mean {close[0]!r}?" if close else f" (known: {', '.join(SIGNALS)})"
        raise FieldError(key, f"no signal {name!r}{hint}")


def derived(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``columns`` with the derived signals of :data:`SIGNALS` added where their sources are."""

    def known(name: str) -> bool:
        return name in columns and bool(np.isfinite(columns[name]).any())

    out = dict(columns)
    for name, first, second in (
        ("position", "x", "x_meas"),
        ("speed", "v", "v_hat"),
        ("current", "i", "i_meas"),
    ):
        source = first if known(first) else second
        if source in columns:
            out[name] = columns[source]
    if "position" in out and "target" in out:
        out["error"] = out["position"] - out["target"]
    return out


@dataclass
class RunView:
    """A run's trace as assessments see it.

    Attributes
    ----------
    columns : dict of str to ndarray
        Every signal of :data:`SIGNALS` (SI units), one row a period.
    units : dict of str to str
        Each signal's unit on this run's drive.
    """

    columns: dict[str, np.ndarray]
    units: dict[str, str]

    @classmethod
    def of(cls, columns: dict[str, np.ndarray], command_unit: str) -> RunView:
        """The view of a run's trace ``columns`` (``command_unit``: ``"V"``, or ``"A"`` for a
        current set-point), less its last row: the stop, the final zero command with the sample
        marked stale, is no control period (taken for one, it answered a trigger that never
        came: a brake-on-sensor-loss check passed a run without sensor loss)."""
        units = dict(SIGNALS, u=command_unit, u_demand=command_unit)
        periods = {name: values[:-1] for name, values in columns.items()}
        return cls(derived(periods), units)

    @property
    def t(self) -> np.ndarray:
        return self.columns["t"]

    @property
    def dt(self) -> float:
        """The period (s): the median step of ``t``."""
        return float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.0

    def rows(self, window: Window) -> np.ndarray:
        """The rows in ``window`` (a boolean mask); the run's periods only (not its stop)."""
        end = np.inf if window.t_end is None else window.t_end
        return (self.t >= window.t_start - 1e-9) & (self.t <= end + 1e-9)


def spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """The runs of ``True`` in ``mask`` as ``(first, last)`` row indices."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


class AssessmentKind:
    """An assessment kind: its ``Params`` and how it judges a run. Subclasses set ``Params``
    and implement :meth:`evaluate`; :meth:`prepare` checks signals named by ``signal`` keys."""

    Params: ClassVar[type]
    #: The ``Params`` fields that name signals.
    signal_keys: ClassVar[tuple[str, ...]] = ("signal",)

    @classmethod
    def default_name(cls, params: Any) -> str:
        kind = cls.__name__.lower()
        return f"{kind} {getattr(params, 'signal', '')}".strip()

    @classmethod
    def prepare(cls, params: Any, window: Window, reporting: Reporting, run: RunShape) -> Any:
        for key in cls.signal_keys:
            check_signal(key, getattr(params, key))
        return params

    @classmethod
    def evaluate(cls, assessment: Assessment, run: RunView) -> Measurement:
        """The assessment's measurement on ``run``."""
        raise NotImplementedError


def measurement(assessment: Assessment, value: Any, unit: str, **fields: Any) -> Measurement:
    """The measurement of ``assessment``, its name, reporting, source, signal and window filled in."""
    w, p = assessment.window, assessment.params
    signal = p.response.signal if hasattr(p, "response") else getattr(p, "signal", None)
    return Measurement(
        assessment.name,
        value,
        unit,
        reporting=assessment.reporting,
        source=f"assessments: {assessment.kind}",
        signal=signal,
        window=(w.t_start, w.t_end),
        **fields,
    )


def evaluate_assessments(assessments: tuple[Assessment, ...], run: RunView) -> list[Measurement]:
    """Every assessment's measurement on ``run``."""
    from hil.config.assessments import ASSESSMENT_KINDS

    return [ASSESSMENT_KINDS.get(a.kind).evaluate(a, run) for a in assessments]
