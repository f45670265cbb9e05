"""The table ``hil run`` prints at the end of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from hil.data.measurements import describe


def _fmt(value: Any, unit: str = "", scale: float = 1.0, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, float | int):
        return f"{value * scale:.{digits}g} {unit}".rstrip()
    return str(value)


def _triple(*values: Any) -> str:
    return "/".join(_fmt(v, digits=3) for v in values) + " us"


def _command_row(m: dict[str, Any]) -> tuple[str, str]:
    """The peak command: a voltage and the supply, or a current set-point and its limit."""
    peak, limit = m["max_abs_voltage_v"], m["supply_voltage_v"]
    if m.get("command_interface") == "current":
        return "max |i*|", _fmt(peak, "A") + f"  (current limit {limit:g} A)"
    return "max |u|", _fmt(peak, "V") + f"  (supply {limit:g} V)"


def _why(m: dict[str, Any], key: str) -> str:
    """Why ``key`` was not computed, where the metrics say (older ones do not)."""
    why = (m.get("not_computed") or {}).get(key)
    return f"  ({why})" if why else ""


#: The drive's own events the summary lists (the rest are in ``metrics.json``'s ``can``).
DRIVE_EVENTS_SHOWN = 8


def summary_rows(m: dict[str, Any]) -> list[tuple[str, str]]:
    """The summary of a run's ``metrics.json`` as (label, text) rows."""
    loop, steps = m["loop"], m["step_time_us"]
    rows = [
        ("scenario", f"{m['scenario']}  ({m['controller']} + {m['estimator']}, drive {m['drive']})"),
        ("bench", f"{m['provenance']['bench']}  ({m['provenance']['bench_chosen_by']})"),
        ("ended", m["end_reason"]),
        ("t_f", _fmt(m["tf_s"], "s")),
        ("final position error", _fmt(m["final_position_error_m"], "mm", 1e3)),
        _command_row(m),
        ("max |i|", _fmt(m["max_abs_current_a"], "A")),
        ("energy delivered", _fmt(m["energy_delivered_j"], "J") + _why(m, "energy_delivered_j")),
        ("copper loss", _fmt(m["copper_loss_j"], "J") + _why(m, "copper_loss_j")),
        (
            "cost J (7)",
            _fmt(m["cost_j"])
            + _why(m, "cost_j")
            + (
                f"  (optimum J* {_fmt(m.get('optimal_cost_j'))}:"
                f" J/J* = {_fmt(m.get('cost_ratio'), digits=5)})"
                if m.get("optimal_cost_j") is not None
                else ""
            ),
        ),
        (
            "t_f feasible",
            _fmt(m["tf_feasible"]) + f"  (fastest feasible {_fmt(m['min_feasible_tf_s'], 's', digits=4)})",
        ),
        (
            "physical bound",
            f"{_fmt(m['min_time_bound_s'], 's', digits=4)} (minimum time at rest; t_f is "
            f"{_fmt(m['tf_ratio_to_bound'], 'x', digits=3)} of it)",
        ),
    ]
    if m["estimation_rms"]:
        e = m["estimation_rms"]
        rows.append(
            ("estimation rms", f"x {e['x'] * 1e6:.3g} um, v {e['v'] * 1e3:.3g} mm/s, i {e['i']:.3g} A")
        )
    rows += [
        (
            "loop",
            f"{loop['steps']} steps at {loop['rate_hz']:g} Hz, {loop['overruns']} overruns "
            f"({loop['skipped_periods']} periods skipped, longest stall "
            f"{loop['longest_stall_ms']:.3g} ms), jitter "
            + _triple(loop["jitter_p50_us"], loop["jitter_p99_us"], loop["jitter_max_us"]),
        ),
        (
            "step time p50/p99",
            "controller "
            + _triple(steps["controller_p50"], steps["controller_p99"])
            + ", estimator "
            + _triple(steps["estimator_p50"], steps["estimator_p99"]),
        ),
        ("wall time", _fmt(m["wall_s"], "s", digits=3)),
    ]
    scheduling = loop.get("scheduling") or {}
    if scheduling.get("note"):
        rows.append(("scheduling", scheduling["note"]))
    for fault in m["faults"]:
        rows.append(("FAULT", fault))
    drive_events = (m.get("can") or {}).get("events", [])
    for event in drive_events[:DRIVE_EVENTS_SHOWN]:
        rows.append(("drive event", f"{event['t_s']:.3f} s {event['text']}"))
    if len(drive_events) > DRIVE_EVENTS_SHOWN:
        rows.append(("drive event", f"(and {len(drive_events) - DRIVE_EVENTS_SHOWN} more in metrics.json)"))
    for c in m.get("measurements", []):
        source = f"  <- {c['source']}" if c.get("source") else ""
        rows.append((c["outcome"], describe(c) + source))
    if "verdict" in m:
        rows.append(("verdict", m["verdict"]))
    for err in m["recorder_errors"]:
        rows.append(("recorder error", err))
    return rows


def print_summary(metrics: dict[str, Any], out: Path) -> None:
    """Print the summary table of a run and where its folder is."""
    rows = summary_rows(metrics)
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        click.echo(f"  {key:<{width}}  {value}")
    click.echo(f"  {'run folder':<{width}}  {out}")
