"""What a run folder's ``metrics.json`` must hold for the summary, the reports and ``hil
compare`` to read it: checked once as it is read, so that a damaged file is one line naming
the file and the key, never a ``KeyError`` or a ``TypeError`` of a report's code.

The schema is of the keys the readers use, with their types; other keys pass as they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from hil.config.toml import ConfigError

Number = float | int | None


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow", strict=False)

    @field_validator("*", mode="before")
    @classmethod
    def _text_is_unicode(cls, value: Any) -> Any:
        """A text with a lone surrogate (``"\\ud800"`` in JSON) cannot be written or drawn."""
        if isinstance(value, str):
            try:
                value.encode()
            except UnicodeEncodeError:
                raise ValueError("not valid Unicode text") from None
        return value


class MeasurementRecord(_Open):
    name: str
    value: Any = None
    unit: str = ""
    limit: str = ""
    outcome: Literal["PASS", "MARGINAL", "FAIL"]
    passed: bool
    requirements: list[str] = Field(default_factory=list)
    at_s: float | None = None
    detail: str = ""
    source: str = ""
    description: str = ""
    low: Number = None
    high: Number = None
    marginal_low: Number = None
    marginal_high: Number = None
    margin: Number = None


class LoopRecord(_Open):
    rate_hz: float
    steps: int
    overruns: int
    skipped_periods: int
    longest_stall_ms: float
    jitter_p50_us: Number = None
    jitter_p99_us: Number = None
    jitter_max_us: Number = None


class ProvenanceRecord(_Open):
    bench: str = ""
    bench_chosen_by: str = ""


class RunMetrics(_Open):
    scenario: str
    controller: str
    estimator: str
    drive: str
    end_reason: str
    verdict: Literal["PASS", "MARGINAL", "FAIL"]
    passed: bool
    measurements: list[MeasurementRecord]
    loop: LoopRecord
    faults: list[str] = Field(default_factory=list)
    recorder_errors: list[str] = Field(default_factory=list)
    provenance: ProvenanceRecord = Field(default_factory=ProvenanceRecord)
    tf_s: Number = None
    wall_s: Number = None
    final_position_error_m: Number = None
    max_abs_voltage_v: Number = None
    max_abs_current_a: Number = None
    energy_delivered_j: Number = None
    copper_loss_j: Number = None
    cost_j: Number = None
    step_time_us: dict[str, Number] = Field(default_factory=dict)


def check_run_metrics(metrics: Any, path: Path) -> dict[str, Any]:
    """``metrics`` (a run's ``metrics.json`` at ``path``) as read, if it holds what the readers
    use.

    Raises
    ------
    ConfigError
        One line: the file, the key and what is wrong with it.
    """
    try:
        RunMetrics.model_validate(metrics)
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(part) for part in error["loc"]) or "(the file)"
        raise ConfigError(f"{path}: {where}: {error['msg'].lower()}: not a metrics.json hil wrote") from None
    return dict(metrics)
