"""``hil soak``: hours of simulated operation in virtual time, with a random set-point every few
seconds; checks memory, lost samples and that every move arrives."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from hil.bench.runner import RunOptions, assemble
from hil.bench.signals import stop_on_signals
from hil.config import Bench, Move, Scenario
from hil.data.trace import INDEX, CsvSink, TraceBuffer


def rss_bytes() -> int:
    """Resident memory of this process (Linux ``/proc``)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


def soak_scenario(bench: Bench, seconds: float, seed: int = 11) -> Scenario:
    """Random set-points in the stroke every 3-5 s, each reached in t_f = 2 s at 100 V."""
    rng = np.random.default_rng(seed)
    moves = []
    t = 0.5
    while t + 2.5 < seconds:
        moves.append(Move(t, float(rng.uniform(0.02, 0.13)), 2.0))
        t += float(rng.uniform(3.0, 5.0))
    limits = dataclasses.replace(bench.limits, supply_voltage=100.0)
    return Scenario(
        name="soak",
        description=f"{seconds:g} s of random set-points",
        duration=seconds,
        initial_state=(0.05, 0.0, 0.0),
        moves=tuple(moves),
        open_loop=(),
        bench=bench.replace(limits=limits),
    )


class SoakCheck:
    """A trace sink that checks the trace as it streams by, keeping nothing.

    Counts rows, finds gaps in time, records each move's arrival error at t_f and samples
    the process's memory once per chunk.
    """

    def __init__(self, scenario: Scenario, dt: float) -> None:
        self.dt = dt
        self.rows = 0
        self.gaps = 0
        self._t_last: float | None = None
        self._ends = {round(m.t_end / dt): m for m in scenario.moves}
        self.errors: list[float] = []
        self.rss: list[int] = []

    def tasks(self, rows: np.ndarray) -> list[Callable[[], None]]:
        return [lambda: self._check(rows)]

    def _check(self, rows: np.ndarray) -> None:
        t = rows[:, INDEX["t"]]
        joined = t if self._t_last is None else np.concatenate([[self._t_last], t])
        self.gaps += int(np.count_nonzero(np.abs(np.diff(joined) - self.dt) > 1e-9))
        self._t_last = float(t[-1])
        self.rows += len(rows)
        for n, tk in enumerate(t):
            move = self._ends.get(round(tk / self.dt))
            if move is not None:
                self.errors.append(abs(float(rows[n, INDEX["x"]]) - move.target))
        self.rss.append(rss_bytes())

    def close(self) -> None:
        pass


def soak(
    bench: Bench, seconds: float, out: Path, write_trace: bool = True, tolerance: float = 0.5e-3
) -> dict[str, Any]:
    """Run the soak; returns (and the CLI writes) its report."""
    scenario = soak_scenario(bench, seconds)
    dt = scenario.bench.loop.dt
    check = SoakCheck(scenario, dt)
    trace = TraceBuffer(chunk_rows=2000, keep=False)
    trace.sinks.append(check)
    if write_trace:
        trace.sinks.append(CsvSink(out / "trace.csv", rows_per_task=2000))
    rss0 = rss_bytes()
    # SIGTERM or Ctrl-C ends the soak through the loop's safe stop; its report is still written.
    with (
        stop_on_signals() as signals,
        threadpool_limits(limits=1),
        assemble(scenario, RunOptions(), out) as rig,
    ):
        result = rig.run(trace, signals=signals)
    warm = check.rss[min(len(check.rss) - 1, 10)] if check.rss else rss0
    reached = sum(e <= tolerance for e in check.errors)
    return {
        "simulated_s": seconds,
        "wall_s": result.wall_s,
        "realtime_factor": seconds / result.wall_s if result.wall_s else math.inf,
        "end_reason": result.reason,
        "faults": result.faults,
        "steps": result.steps,
        "rows": check.rows,
        "rows_expected": result.steps + 1,
        "time_gaps": check.gaps,
        "moves": len(scenario.moves),
        "moves_checked": len(check.errors),
        "moves_reached": int(reached),
        "worst_arrival_error_m": max(check.errors, default=None),
        "rss_start_mb": rss0 / 2**20,
        "rss_after_warmup_mb": warm / 2**20,
        "rss_max_mb": max(check.rss, default=rss0) / 2**20,
        "rss_growth_after_warmup_mb": (max(check.rss, default=warm) - warm) / 2**20,
    }


def soak_passed(report: dict[str, Any], memory_bound_mb: float) -> bool:
    """Every row written, no time gap, every move arrived, memory bounded, no fault."""
    return bool(
        report["rows"] == report["rows_expected"]
        and report["time_gaps"] == 0
        and report["moves_reached"] == report["moves_checked"] == report["moves"]
        and report["rss_growth_after_warmup_mb"] <= memory_bound_mb
        and not report["faults"]
    )
