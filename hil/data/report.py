"""Runs without a viewer: a figure of one run (``hil plot``) and several compared (``hil compare``).

Both read a run folder as a run leaves it (``trace.csv`` and ``metrics.json``); matplotlib
draws, off screen (Agg), into PNG, PDF or SVG by the file's suffix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import ConfigError
from hil.data.files import save_figure
from hil.data.trace import read_trace_csv

#: Figures a comparison lists: (label, key path in metrics.json, unit, scale to the unit).
COMPARED = (
    ("end", ("end_reason",), "", 1.0),
    ("passed", ("passed",), "", 1.0),
    ("t_f", ("tf_s",), "s", 1.0),
    ("final position error", ("final_position_error_m",), "mm", 1e3),
    ("max |u|", ("max_abs_voltage_v",), "V", 1.0),
    ("max |i|", ("max_abs_current_a",), "A", 1.0),
    ("energy delivered", ("energy_delivered_j",), "J", 1.0),
    ("copper loss", ("copper_loss_j",), "J", 1.0),
    ("cost J (7)", ("cost_j",), "", 1.0),
    ("physical bound", ("min_time_bound_s",), "s", 1.0),
    ("fastest feasible t_f", ("min_feasible_tf_s",), "s", 1.0),
    ("overruns", ("loop", "overruns"), "", 1.0),
    ("controller step p99", ("step_time_us", "controller_p99"), "us", 1.0),
    ("wall time", ("wall_s",), "s", 1.0),
)
FORMATS = ("table", "csv", "json")


@dataclass(frozen=True)
class Run:
    """A run folder read back: its trace columns and its metrics."""

    folder: Path
    trace: dict[str, np.ndarray]
    metrics: dict[str, Any]

    @property
    def label(self) -> str:
        m = self.metrics
        return f"{self.folder.name} ({m['controller']} + {m['estimator']}, {m['drive']})"


def read_run(folder: Path) -> Run:
    """A run folder's ``trace.csv`` and ``metrics.json``.

    Raises
    ------
    ConfigError
        Not a run folder, or an incomplete one.
    """
    import json

    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such run folder")
    for name in ("trace.csv", "metrics.json"):
        if not (folder / name).is_file():
            raise ConfigError(f"{folder}: not a complete run folder (no {name})")
    try:
        metrics = json.loads((folder / "metrics.json").read_text())
    except ValueError as exc:
        raise ConfigError(f"{folder / 'metrics.json'}: not valid JSON: {exc}") from None
    return Run(folder, read_trace_csv(folder / "trace.csv"), metrics)


def value_of(metrics: dict[str, Any], path: tuple[str, ...]) -> Any:
    """The metric at ``path`` (``None`` where a run does not have it)."""
    value: Any = metrics
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def _events(metrics: dict[str, Any]) -> list[tuple[float, str]]:
    safety = metrics.get("safety", {})
    injected = [(e["t"], f"{e['kind']} {e['edge']}") for e in safety.get("injected", [])]
    return injected + [(e["t"], e["kind"]) for e in safety.get("events", [])]


def caption(metrics: dict[str, Any]) -> str:
    """The run's headline figures, one line."""

    def fmt(key: str, unit: str, scale: float = 1.0) -> str:
        v = metrics.get(key)
        return "-" if not isinstance(v, int | float) else f"{v * scale:.4g} {unit}"

    return (
        f"{metrics['scenario']}: {metrics['end_reason']}; "
        f"final error {fmt('final_position_error_m', 'mm', 1e3)}, "
        f"max |u| {fmt('max_abs_voltage_v', 'V')}, max |i| {fmt('max_abs_current_a', 'A')}, "
        f"t_f {fmt('tf_s', 's')}, bound {fmt('min_time_bound_s', 's')}; "
        f"{'PASS' if metrics.get('passed') else 'FAIL'}"
    )


def _figure(rows: int) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, sharex=True, figsize=(10, 2.3 * rows + 0.8))
    return fig, np.atleast_1d(axes)


#: The panels of a run's figure: (title, unit, scale, [(column, label, style)]).
PANELS = (
    ("position", "mm", 1e3, [("x", "plant", "-"), ("x_meas", "measured", ":"), ("x_hat", "estimate", "--"),
                             ("target", "target", "-.")]),
    ("speed", "mm/s", 1e3, [("v", "plant", "-"), ("v_hat", "estimate", "--")]),
    ("current", "A", 1.0, [("i", "plant", "-"), ("i_meas", "measured", ":"), ("i_hat", "estimate", "--")]),
    ("voltage", "V", 1.0, [("u", "command", "-")]),
)  # fmt: skip


def plot_run(run: Run, out: Path) -> None:
    """Position, speed, current and voltage against time, fault markers, the summary in the title."""
    fig, axes = _figure(len(PANELS))
    t = run.trace["t"]
    for ax, (title, unit, scale, lines) in zip(axes, PANELS, strict=True):
        for column, label, style in lines:
            y = run.trace.get(column)
            if y is not None and np.isfinite(y).any():
                ax.plot(t, y * scale, style, lw=0.9, label=label)
        for when, what in _events(run.metrics):
            ax.axvline(when, color="tab:red", lw=0.8, alpha=0.7)
            if ax is axes[0]:
                ax.annotate(what, (when, 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                            color="tab:red", rotation=90, va="top", ha="right")  # fmt: skip
        ax.set_ylabel(f"{title} ({unit})")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(caption(run.metrics), fontsize=8, wrap=True)
    fig.tight_layout()
    save_figure(fig, out)


def plot_comparison(runs: list[Run], out: Path) -> None:
    """The runs' position, current and voltage overlaid."""
    fig, axes = _figure(3)
    for run in runs:
        t = run.trace["t"]
        truth = np.isfinite(run.trace["x"]).any()
        x = run.trace["x"] if truth else run.trace["x_meas"]
        i = run.trace["i"] if truth else run.trace["i_meas"]
        for ax, y in zip(axes, (x * 1e3, i, run.trace["u"]), strict=True):
            ax.plot(t, y, lw=0.9, label=run.label)
    for ax, label in zip(axes, ("position (mm)", "current (A)", "voltage (V)"), strict=True):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("; ".join(r.metrics["scenario"] for r in runs), fontsize=8)
    fig.tight_layout()
    save_figure(fig, out)


def comparison(runs: list[Run]) -> list[dict[str, Any]]:
    """One row per figure: its value in each run and, for numbers, the difference to the first."""
    rows = []
    for label, path, unit, scale in COMPARED:
        values = [value_of(r.metrics, path) for r in runs]
        row: dict[str, Any] = {"figure": label, "unit": unit, "metric": ".".join(path)}
        for n, v in enumerate(values):
            number = isinstance(v, int | float) and not isinstance(v, bool)
            row[f"run{n + 1}"] = v * scale if number else v
            if n and number and isinstance(values[0], int | float) and not isinstance(values[0], bool):
                row[f"run{n + 1}-run1"] = (v - values[0]) * scale
        rows.append(row)
    return rows


def format_comparison(runs: list[Run], rows: list[dict[str, Any]], fmt: str) -> str:
    """The comparison as an aligned table, CSV or JSON."""
    import csv
    import io
    import json

    if fmt == "json":
        return json.dumps({"runs": [str(r.folder) for r in runs], "figures": rows}, indent=2) + "\n"
    runs_and_diffs = [f"run{n + 1}" for n in range(len(runs))] + [
        f"run{n + 1}-run1" for n in range(1, len(runs))
    ]
    columns = ["figure", "unit", *runs_and_diffs]
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=["metric", *columns], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        return buffer.getvalue()
    header = "\n".join(f"run{n + 1}: {r.folder}  {r.label}" for n, r in enumerate(runs))

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "-" if not math.isfinite(v) else f"{v:.5g}"
        return "-" if v is None else str(v)

    table = [[cell(row.get(c)) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[k]) for r in table)) for k, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in table]
    return header + "\n" + "\n".join(lines) + "\n"
