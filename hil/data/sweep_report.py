"""What a sweep reports: ``summary.json`` and PNG plots from its ``results.parquet``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from hil.data.files import save_figure

#: Metrics summarised by percentiles, with their units.
MAIN_METRICS = {
    "final_position_error_m": "m",
    "max_abs_current_a": "A",
    "max_abs_voltage_v": "V",
    "energy_delivered_j": "J",
    "cost_j": "",
}
WORST = 5


def _column(table: pa.Table, name: str) -> np.ndarray:
    if name not in table.column_names:
        return np.full(table.num_rows, np.nan)
    return np.array([np.nan if v is None else v for v in table.column(name).to_pylist()], dtype=float)


def params_of(table: pa.Table) -> list[str]:
    """The swept parameters' columns (``param.KEY``)."""
    return [c for c in table.column_names if c.startswith("param.")]


def summary(table: pa.Table, planned: int) -> dict[str, Any]:
    """Pass rate, percentiles of the main metrics, the worst runs with their parameters."""
    passed = [bool(v) for v in table.column("passed").to_pylist()] if "passed" in table.column_names else []
    errors = [e for e in table.column("error").to_pylist() if e] if "error" in table.column_names else []
    out: dict[str, Any] = {
        "runs_planned": planned,
        "runs_done": table.num_rows,
        "passed": int(sum(passed)),
        "pass_rate": (sum(passed) / len(passed)) if passed else None,
        "errors": len(errors),
        "first_errors": errors[:3],
        "percentiles": {},
    }
    for name, unit in MAIN_METRICS.items():
        values = _column(table, name)
        values = values[np.isfinite(values)]
        if values.size:
            p = np.percentile(values, [5, 50, 95, 99])
            out["percentiles"][name] = {
                "unit": unit, "p5": p[0], "p50": p[1], "p95": p[2], "p99": p[3], "max": float(values.max())
            }  # fmt: skip
    error = _column(table, "final_position_error_m")
    order = np.argsort(np.where(np.isfinite(error), -error, np.inf))[:WORST]
    rows = table.to_pylist()
    out["worst_runs"] = [
        {
            "index": rows[k]["index"],
            "final_position_error_m": rows[k].get("final_position_error_m"),
            "passed": rows[k].get("passed"),
            "end_reason": rows[k].get("end_reason"),
            **{p: rows[k][p] for p in params_of(table)},
        }
        for k in order
        if np.isfinite(error[k])
    ]
    return out


def _figure(n: int = 1) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.2))
    return fig, np.atleast_1d(axes)


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_histograms(table: pa.Table, folder: Path) -> Path:
    """Histograms of the final error and the peak current."""
    fig, axes = _figure(2)
    for ax, (name, label, scale) in zip(
        axes,
        (("final_position_error_m", "final error (mm)", 1e3), ("max_abs_current_a", "peak |i| (A)", 1.0)),
        strict=True,
    ):
        values = _column(table, name) * scale
        values = values[np.isfinite(values)]
        if values.size:
            ax.hist(values, bins=min(50, max(5, values.size // 5)))
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
    return _save(fig, folder / "histograms.png")


def plot_against_parameters(table: pa.Table, folder: Path) -> list[Path]:
    """The final error against each swept parameter (one PNG each)."""
    out = []
    error = _column(table, "final_position_error_m") * 1e3
    passed = (
        np.array([bool(v) for v in table.column("passed").to_pylist()])
        if "passed" in table.column_names
        else None
    )
    for param in params_of(table):
        raw = table.column(param).to_pylist()
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in raw) or len(set(raw)) < 2:
            continue  # a name (a controller's), or a value the sweep holds fixed
        fig, axes = _figure()
        ax = axes[0]
        x = np.array(raw, dtype=float)
        colour = None if passed is None else np.where(passed, "tab:blue", "tab:red")
        ax.scatter(x, error, s=10, c=colour)
        ax.set_xlabel(param.removeprefix("param."))
        ax.set_ylabel("final error (mm); red: failed")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        out.append(_save(fig, folder / f"final-error-vs-{param.removeprefix('param.')}.png"))
    return out


def plot_feasibility_map(table: pa.Table, folder: Path, bounds: dict[float, float | None]) -> Path | None:
    """t_f x supply voltage, coloured by the arrival error (log), the physical bound drawn."""
    tf_key, v_key = "param.moves.tf", "param.limits.supply_voltage"
    if tf_key not in table.column_names or v_key not in table.column_names:
        return None
    import matplotlib.colors

    tf = _column(table, tf_key)
    supply = _column(table, v_key)
    error = np.maximum(_column(table, "final_position_error_m"), 1e-7)
    tfs, volts = np.unique(tf), np.unique(supply)
    grid = np.full((volts.size, tfs.size), np.nan)
    for a, b, e in zip(tf, supply, error, strict=True):
        values = grid[np.searchsorted(volts, b), np.searchsorted(tfs, a)]
        grid[np.searchsorted(volts, b), np.searchsorted(tfs, a)] = e if np.isnan(values) else max(values, e)
    fig, axes = _figure()
    ax = axes[0]
    mesh = ax.pcolormesh(
        tfs, volts, grid * 1e3, shading="nearest", norm=matplotlib.colors.LogNorm(), cmap="viridis_r"
    )
    fig.colorbar(mesh, ax=ax, label="final error (mm, worst of the samples)")
    known = sorted((v, b) for v, b in bounds.items() if b is not None)
    if known:
        ax.plot([b for _, b in known], [v for v, _ in known], "r-o", lw=1.5, ms=3, label="physical bound")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("t_f (s)")
    ax.set_ylabel("supply voltage (V)")
    ax.set_title("arrival error over t_f and supply", fontsize=9)
    return _save(fig, folder / "feasibility-map.png")


def read_results(folder: Path) -> pa.Table | None:
    """``results.parquet`` of a sweep folder (``None`` where no chunk finished)."""
    import pyarrow.parquet as pq

    path = folder / "results.parquet"
    return pq.read_table(path) if path.is_file() else None


def plot_all(table: pa.Table, folder: Path, bounds: dict[float, float | None]) -> list[Path]:
    """Every plot the sweep's axes allow."""
    plots = [plot_histograms(table, folder), *plot_against_parameters(table, folder)]
    feasibility = plot_feasibility_map(table, folder, bounds)
    return plots + ([feasibility] if feasibility is not None else [])
