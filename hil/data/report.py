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
from hil.data.assessments import derived
from hil.data.files import save_figure
from hil.data.trace import read_trace_csv

#: Figures a comparison lists: (label, key path in metrics.json, SI unit, unit shown in the
#: table, scale from the first to the second). CSV and JSON hold the SI values.
COMPARED = (
    ("end", ("end_reason",), "", "", 1.0),
    ("verdict", ("verdict",), "", "", 1.0),
    ("t_f", ("tf_s",), "s", "s", 1.0),
    ("final position error", ("final_position_error_m",), "m", "mm", 1e3),
    ("max |u|", ("max_abs_voltage_v",), "V", "V", 1.0),
    ("max |i|", ("max_abs_current_a",), "A", "A", 1.0),
    ("energy delivered", ("energy_delivered_j",), "J", "J", 1.0),
    ("copper loss", ("copper_loss_j",), "J", "J", 1.0),
    ("cost J (7)", ("cost_j",), "", "", 1.0),
    ("J / J*", ("cost_ratio",), "", "", 1.0),
    ("physical bound", ("min_time_bound_s",), "s", "s", 1.0),
    ("fastest feasible t_f", ("min_feasible_tf_s",), "s", "s", 1.0),
    ("overruns", ("loop", "overruns"), "", "", 1.0),
    ("controller step p99", ("step_time_us", "controller_p99"), "us", "us", 1.0),
    ("wall time", ("wall_s",), "s", "s", 1.0),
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


def check_run_metrics(metrics: Any, path: Path) -> dict[str, Any]:
    """:func:`hil.data.run_metrics.check_run_metrics` (pydantic imported only here)."""
    from hil.data.run_metrics import check_run_metrics as check

    return check(metrics, path)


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
    metrics = check_run_metrics(metrics, folder / "metrics.json")
    trace = read_trace_csv(folder / "trace.csv")
    missing = [c for c in ("t", "x_meas", "u", "target") if c not in trace]
    if missing:
        raise ConfigError(f"{folder / 'trace.csv'}: no column {', '.join(missing)}: not a trace hil wrote")
    if not len(trace["t"]):
        raise ConfigError(f"{folder / 'trace.csv'} has no rows")
    return Run(folder, trace, metrics)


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


#: The panels of a run's figure: (title, unit, scale, [(column, label, style)]); the command's
#: unit is the drive's (V, or A for a current set-point).
PANELS = (
    ("position", "mm", 1e3, [("x", "plant", "-"), ("x_meas", "measured", ":"), ("x_hat", "estimate", "--"),
                             ("target", "target", "-.")]),
    ("position error", "mm", 1e3, [("error", "position - target", "-")]),
    ("speed", "mm/s", 1e3, [("v", "plant", "-"), ("v_hat", "estimate", "--")]),
    ("current", "A", 1.0, [("i", "plant", "-"), ("i_meas", "measured", ":"), ("i_hat", "estimate", "--")]),
    ("command", "V", 1.0, [("u", "command", "-"), ("u_demand", "demand", ":")]),
)  # fmt: skip
#: The panel each assessed signal is marked on.
PANEL_OF = {
    "x": 0, "x_meas": 0, "x_hat": 0, "target": 0, "position": 0, "error": 1, "v": 2, "v_hat": 2,
    "speed": 2, "i": 3, "i_meas": 3, "i_hat": 3, "current": 3, "u": 4, "u_demand": 4,
}  # fmt: skip


def _label_heights(times: list[float], span: float) -> list[float]:
    """Axes-fraction heights for (horizontal) event labels at ``times``: a label within 20 %
    of the span after the previous one goes a line lower, so that neighbours do not overlap."""
    heights, last, level = [], -math.inf, 0
    for when in times:
        level = level + 1 if when - last < 0.2 * span else 0
        heights.append(0.95 - 0.09 * (level % 8))
        last = when
    return heights


def _moves(run: Run) -> list[dict[str, Any]]:
    return [m for m in run.metrics.get("moves", []) if isinstance(m, dict)]


def _limits_lines(ax: Any, level: float, label: str) -> None:
    for sign in (1.0, -1.0):
        ax.axhline(sign * level, color="0.35", lw=0.8, ls="--", label=label if sign > 0 else None)


def _optimum(folder: Path) -> np.ndarray | None:
    path = folder / "optimal.csv"
    if not path.is_file():
        return None
    rows = np.genfromtxt(path, delimiter=",", skip_header=1, ndmin=2)
    return rows if rows.size else None


def plot_run(run: Run, out: Path) -> None:
    """:func:`run_figure` into ``out`` (.png, .pdf or .svg)."""
    save_figure(run_figure(run), out)


def run_figure(run: Run) -> Any:
    """Position, its error, speed, current and command against time: the targets and t_f
    markers, the supply, clutch and arrival limits, the optimum of an ``--optimum`` run, the
    faults and each measurement's window and worst point (red where it failed); the
    summary in the title.

    Raises
    ------
    ConfigError
        A run without rows (it ended before its first period): nothing to draw.
    """
    trace = derived(run.trace)  # (with position, speed, current and error)
    t = trace["t"]
    if t.size == 0:
        raise ConfigError(
            f"{run.folder}: trace.csv has no rows (the run ended before its first period): no plot"
        )
    m = run.metrics
    by_current = m.get("command_interface") == "current"
    fig, axes = _figure(len(PANELS))
    span = float(t[-1] - t[0]) or 1.0
    for ax, (title, unit, scale, lines) in zip(axes, PANELS, strict=True):
        for column, label, style in lines:
            y = trace.get(column)
            if y is not None and np.isfinite(y).any():
                ax.plot(t, y * scale, style, lw=0.9, label=label)
        if title == "command" and by_current:
            unit = "A"
        ax.set_ylabel(f"{title} ({unit})")
        ax.grid(alpha=0.3)
    for move in _moves(run):
        end = move["t_start_s"] + move["tf_s"]
        for ax in axes:
            ax.axvline(end, color="tab:green", lw=0.8, ls="--")
        axes[0].annotate(
            "t_f", (end, 0.02), xycoords=("data", "axes fraction"), fontsize=7, color="tab:green"
        )
    tolerance = m.get("arrival_tolerance_m")
    if tolerance:
        band = tolerance * 1e3
        axes[1].axhspan(-band, band, color="tab:green", alpha=0.12, label="arrival tolerance")
        axes[1].set_yscale("symlog", linthresh=band)  # a miss of microns and one of centimetres
    if m.get("clutch_current_a"):
        _limits_lines(axes[3], m["clutch_current_a"], "clutch")
    if m.get("supply_voltage_v"):
        _limits_lines(axes[4], m["supply_voltage_v"], "current limit" if by_current else "supply")
    best = _optimum(run.folder)
    if best is not None:
        axes[0].plot(best[:, 0], best[:, 1] * 1e3, color="k", lw=0.8, ls=(0, (1, 2)), label="optimum (J*)")
        axes[4].step(
            best[:, 0], best[:, 4], where="post", color="k", lw=0.8, ls=(0, (1, 2)), label="optimum (J*)"
        )
    events = sorted(_events(m))
    for (when, what), height in zip(events, _label_heights([e[0] for e in events], span), strict=True):
        for ax in axes:
            ax.axvline(when, color="tab:red", lw=0.8, alpha=0.7)
        axes[0].annotate(f" {what}", (when, height), xycoords=("data", "axes fraction"), fontsize=7,
                         color="tab:red", va="top", ha="left",
                         bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 0.5})  # fmt: skip
    _mark_measurements(axes, m, trace)
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(caption(m), fontsize=8, wrap=True)
    fig.tight_layout()
    return fig


def _mark_measurements(axes: Any, metrics: dict[str, Any], trace: dict[str, np.ndarray]) -> None:
    """Each measurement of a signal: its window shaded, its worst point marked and named."""
    t = trace["t"]
    for x in metrics.get("measurements", []):
        panel = PANEL_OF.get(x.get("signal") or "")
        if panel is None:
            continue
        ax = axes[panel]
        scale = PANELS[panel][2]
        colour = {"FAIL": "tab:red", "MARGINAL": "tab:orange"}.get(x["outcome"], "tab:blue")
        if x.get("window"):
            lo, hi = x["window"]
            ax.axvspan(lo, t[-1] if hi is None else hi, color=colour, alpha=0.06)
        if x.get("at_s") is not None and x["signal"] in trace and isinstance(x["value"], int | float):
            k = int(np.argmin(np.abs(t - x["at_s"])))
            y = trace[x["signal"]][k] * scale
            if np.isfinite(y):
                ax.plot([x["at_s"]], [y], "x", color=colour, ms=7, mew=1.5)
                ax.annotate(f"{x['name']}: {x['outcome']}", (x["at_s"], y), fontsize=6, color=colour,
                            xytext=(4, 4), textcoords="offset points")  # fmt: skip


def plot_comparison(runs: list[Run], out: Path) -> None:
    """The runs' position, speed, current and command overlaid, with the target; coinciding
    curves stay visible (each run its own dash and width), and the title says what differs."""
    fig, axes = _figure(4)
    styles = ["-", "--", ":", "-."]
    labels = _distinguishing_labels(runs)
    for n, run in enumerate(runs):
        tr = run.trace
        t = tr["t"]
        truth = np.isfinite(tr["x"]).any()
        x = tr["x"] if truth else tr["x_meas"]
        v = tr["v"] if truth else tr["v_hat"]
        i = tr["i"] if truth else tr["i_meas"]
        style = dict(ls=styles[n % len(styles)], lw=max(0.7, 2.2 - 0.5 * n))
        for ax, y in zip(axes, (x * 1e3, v * 1e3, i, tr["u"]), strict=True):
            ax.plot(t, y, label=labels[n], **style)
    first = runs[0].trace
    axes[0].plot(first["t"], first["target"] * 1e3, color="k", lw=0.8, ls=(0, (1, 2)), label="target")
    for ax, label in zip(
        axes, ("position (mm)", "speed (mm/s)", "current (A)", "command (V or A)"), strict=True
    ):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    scenarios = list(dict.fromkeys(r.metrics["scenario"] for r in runs))
    fig.suptitle(", ".join(scenarios) + f": {len(runs)} runs", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out)


def _distinguishing_labels(runs: list[Run]) -> list[str]:
    """Each run's label: what differs between the runs (scenario, controller, estimator,
    drive), else its folder."""
    keys = ("scenario", "controller", "estimator", "drive")
    differ = [k for k in keys if len({str(r.metrics.get(k)) for r in runs}) > 1]
    if not differ:
        return [r.folder.name for r in runs]
    return [" + ".join(str(r.metrics.get(k)) for k in differ) for r in runs]


def comparison(runs: list[Run]) -> list[dict[str, Any]]:
    """One row per figure: its value in each run and, for numbers, the difference to the
    first, in the SI unit of its metric (``unit``)."""
    rows = []
    for label, path, unit, _, _ in COMPARED:
        values = [value_of(r.metrics, path) for r in runs]
        row: dict[str, Any] = {"figure": label, "unit": unit, "metric": ".".join(path)}
        for n, v in enumerate(values):
            row[f"run{n + 1}"] = v
            if n and _number(v) and _number(values[0]):
                row[f"run{n + 1}-run1"] = v - values[0]
        rows.append(row)
    return rows


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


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

    def cell(v: Any, scale: float) -> str:
        if isinstance(v, float):
            return "-" if not math.isfinite(v) else f"{v * scale:.5g}"
        return "-" if v is None else str(v * scale if _number(v) and scale != 1.0 else v)

    shown = {label: (unit, scale) for label, _, _, unit, scale in COMPARED}
    table = []
    for row in rows:
        unit, scale = shown[row["figure"]]
        table.append([row["figure"], unit, *(cell(row.get(c), scale) for c in runs_and_diffs)])
    widths = [max(len(c), *(len(r[k]) for r in table)) for k, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in table]
    return header + "\n" + "\n".join(lines) + "\n"
