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


def _passed(table: pa.Table) -> np.ndarray | None:
    """Each run's verdict (MARGINAL passes), or ``None`` without a ``passed`` column."""
    if "passed" not in table.column_names:
        return None
    return np.array([bool(v) for v in table.column("passed").to_pylist()])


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


def _limit(table: pa.Table, name: str) -> float | None:
    """The first finite value of a column (a limit every run shares), else ``None``."""
    values = _column(table, name)
    values = values[np.isfinite(values)]
    return float(values[0]) if values.size else None


def _names(table: pa.Table, name: str) -> list[str]:
    return [str(v) for v in table.column(name).to_pylist()] if name in table.column_names else []


def plot_histograms(table: pa.Table, folder: Path) -> Path:
    """Histograms of the arrival error and the peak current, each titled, its limit marked."""
    fig, axes = _figure(2)
    error = "arrival_error_m" if "arrival_error_m" in table.column_names else "final_position_error_m"
    panels = (
        (error, "arrival error (mm)", 1e3, _limit(table, "arrival_limit_m"), "arrival limit"),
        ("max_abs_current_a", "peak |i| (A)", 1.0, _limit(table, "clutch_current_a"), "clutch"),
    )
    for ax, (name, label, scale, limit, limit_label) in zip(axes, panels, strict=True):
        values = _column(table, name) * scale
        values = values[np.isfinite(values)]
        if values.size:
            ax.hist(values, bins=min(50, max(5, values.size // 5)), color="tab:blue")
        if limit is not None:
            ax.axvline(limit * scale, color="tab:red", ls="--", label=f"{limit_label} {limit * scale:.3g}")
            ax.legend(fontsize=8)
        ax.set_title(f"{label.split(' (')[0]} of {values.size} runs", fontsize=9)
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        ax.grid(alpha=0.3)
    return _save(fig, folder / "histograms.png")


#: Units of swept parameters, by the key's last part.
PARAM_UNITS = {
    "tf": "s", "duration": "s", "supply_voltage": "V", "clutch_current": "A", "M": "kg", "beta": "N s/m",
    "Fc": "N", "Fm": "N", "R": "ohm", "L": "H", "kf": "N/A", "ke": "V s/m", "alpha": "s/m",
    "noise_std": "m", "latency": "s", "rate_hz": "Hz", "target": "m",
}  # fmt: skip


def _axis_label(param: str) -> str:
    key = param.removeprefix("param.")
    unit = PARAM_UNITS.get(key.rsplit(".", 1)[-1])
    return f"{key} ({unit})" if unit else key


def plot_against_parameters(table: pa.Table, folder: Path) -> list[Path]:
    """The arrival error against each swept number (one PNG each; none against a seed): a
    panel per controller, a colour per supply voltage where that is swept, the limit drawn,
    failed runs as crosses."""
    out = []
    error_name = "arrival_error_m" if "arrival_error_m" in table.column_names else "final_position_error_m"
    error = _column(table, error_name) * 1e3
    limit = _limit(table, "arrival_limit_m")
    passed = _passed(table)
    controllers = _names(table, "controller") or [""] * table.num_rows
    panels = sorted(set(controllers))
    supply = _column(table, "param.limits.supply_voltage")
    for param in params_of(table):
        raw = table.column(param).to_pylist()
        if "seed" in param or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in raw):
            continue  # a seed (no physics along it), a name (a controller's)
        if len(set(raw)) < 2:
            continue  # a value the sweep holds fixed
        x = np.array(raw, dtype=float)
        by_supply = param != "param.limits.supply_voltage" and np.unique(supply[np.isfinite(supply)]).size > 1
        fig, axes = _figure(len(panels))
        for ax, name in zip(axes, panels, strict=True):
            rows = np.array([c == name for c in controllers])
            for n, g in enumerate(np.unique(supply[rows]) if by_supply else [None]):
                sel = rows & (supply == g) if g is not None else rows
                colour = f"C{n}"
                ok = sel & passed if passed is not None else sel
                label = f"{g:g} V" if g is not None else "passed"
                ax.scatter(x[ok], error[ok], s=12, color=colour, label=label)
                ax.scatter(x[sel & ~ok], error[sel & ~ok], s=22, marker="x", color=colour)
            if limit is not None:
                ax.axhline(limit * 1e3, color="tab:red", ls="--", lw=1, label=f"limit {limit * 1e3:g} mm")
            ax.set_title(name or "all runs", fontsize=9)
            ax.set_xlabel(_axis_label(param))
            ax.set_ylabel("arrival error (mm); x: failed")
            ax.set_yscale("log")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        out.append(_save(fig, folder / f"final-error-vs-{param.removeprefix('param.')}.png"))
    return out


def plot_feasibility_map(table: pa.Table, folder: Path, bounds: dict[float, float | None]) -> Path | None:
    """t_f x supply voltage: each cell coloured by its runs' own verdict (green: every run
    arrived within tolerance at t_f and stayed; red: not), its worst arrival error written
    in it, the pass/fail contour and the physical bound drawn, the axes kept to the grid."""
    tf_key, v_key = "param.moves.tf", "param.limits.supply_voltage"
    if tf_key not in table.column_names or v_key not in table.column_names:
        return None
    from matplotlib.colors import ListedColormap

    tf = _column(table, tf_key)
    supply = _column(table, v_key)
    error_name = "arrival_error_m" if "arrival_error_m" in table.column_names else "final_position_error_m"
    error = _column(table, error_name)
    passed = _passed(table)
    if passed is None:
        return None
    tfs, volts = np.unique(tf), np.unique(supply)
    verdict = np.full((volts.size, tfs.size), np.nan)
    worst = np.full((volts.size, tfs.size), np.nan)
    for a, b, e, ok in zip(tf, supply, error, passed, strict=True):
        r, c = np.searchsorted(volts, b), np.searchsorted(tfs, a)
        verdict[r, c] = min(verdict[r, c], float(ok)) if np.isfinite(verdict[r, c]) else float(ok)
        worst[r, c] = np.nanmax([worst[r, c], e])
    fig, axes = _figure()
    ax = axes[0]
    cells_x, cells_y = np.arange(tfs.size), np.arange(volts.size)
    ax.pcolormesh(cells_x, cells_y, verdict, shading="nearest", cmap=ListedColormap(["#f4a6a6", "#a8dba8"]),
                  vmin=0, vmax=1)  # fmt: skip
    for r in range(volts.size):
        for c in range(tfs.size):
            if np.isfinite(worst[r, c]):
                ax.text(c, r, f"{worst[r, c] * 1e3:.2g}", ha="center", va="center", fontsize=6)
    if np.nanmin(verdict) < 1 <= np.nanmax(verdict):
        ax.contour(cells_x, cells_y, np.nan_to_num(verdict), levels=[0.5], colors="k", linewidths=1.2)
    known = sorted((v, b) for v, b in bounds.items() if b is not None and v in volts)
    if known:
        # The bound in cell coordinates (t_f interpolated between the grid's columns).
        xs = [float(np.interp(b, tfs, cells_x, left=-0.5, right=tfs.size - 0.5)) for _, b in known]
        ys = [float(np.searchsorted(volts, v)) for v, _ in known]
        ax.plot(xs, ys, "b-o", lw=1.5, ms=3, label="physical bound")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xticks(cells_x, [f"{v:g}" for v in tfs], fontsize=7)
    ax.set_yticks(cells_y, [f"{v:g}" for v in volts], fontsize=7)
    ax.set_xlim(-0.5, tfs.size - 0.5)
    ax.set_ylim(-0.5, volts.size - 0.5)
    ax.set_xlabel("t_f (s)")
    ax.set_ylabel("supply voltage (V)")
    limit = _limit(table, "arrival_limit_m")
    within = f"within {limit * 1e3:g} mm " if limit is not None else ""
    ax.set_title(f"green: arrived {within}at t_f and stayed (the run's verdict); cell: worst error (mm)",
                 fontsize=8)  # fmt: skip
    return _save(fig, folder / "feasibility-map.png")


def read_results(folder: Path) -> pa.Table | None:
    """``results.parquet`` of a sweep folder (``None`` where no chunk finished)."""
    from hil.data.arrow import read_parquet

    path = folder / "results.parquet"
    return read_parquet(path) if path.is_file() else None


def plot_all(table: pa.Table, folder: Path, bounds: dict[float, float | None]) -> list[Path]:
    """Every plot the sweep's axes allow."""
    plots = [plot_histograms(table, folder), *plot_against_parameters(table, folder)]
    feasibility = plot_feasibility_map(table, folder, bounds)
    return plots + ([feasibility] if feasibility is not None else [])
