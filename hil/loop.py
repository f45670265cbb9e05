"""The fixed-rate control loop: measurement -> estimator -> controller -> command.

One period ``k`` at ``t_k = k dt``::

    wait for tick k (clock) -> read measurement -> predict(u_{k-1}); update(z_k) -> x_hat
    -> (re-)plan if a new move starts -> u_k = clamp(command(t_k, x_hat)) -> drive.command(u_k)
    -> record row k (state at t_k, command held over [t_k, t_k+1)) -> hand full chunks to sinks

Whatever ends the run (its end, an exception, Ctrl-C, SIGTERM), the ``finally`` commands
0 V, disables the drive (its brake holds) and records that final 0 V command as the last
row before the sinks close.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.base import Drive, DriveError, Measurement, TrueStateSource
from estimators.base import Estimator
from hil.clock import Clock
from hil.config import Move, Scenario
from hil.controllers import Controller
from hil.trace import TraceBuffer


class StopRunError(Exception):
    """Raised (by a signal handler) to end a run early; the run stops safely."""


@dataclass
class LoopResult:
    """How the run ended and what the loop counted."""

    steps: int = 0
    overruns: int = 0
    reason: str = "completed"
    faults: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    planning_us: list[float] = field(default_factory=list)


def run_loop(
    scenario: Scenario,
    drive: Drive,
    make_estimator: Callable[[Measurement], Estimator],
    controller: Controller,
    clock: Clock,
    trace: TraceBuffer,
    *,
    truth: TrueStateSource | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> LoopResult:
    """Run ``scenario`` to its end (or to a stop) and leave the drive at 0 V, disabled.

    ``make_estimator`` builds the estimator from the drive's first measurement.
    """
    dt = clock.dt
    u_max = scenario.bench.limits.supply_voltage
    n_steps = round(scenario.duration / dt)
    result = LoopResult()
    perf = time.perf_counter_ns
    slack = clock.slack if clock.realtime else None
    planned: Move | None = None
    u = 0.0
    k = 0
    wall0 = time.perf_counter()
    nan = math.nan
    moves = scenario.moves
    next_move = 0
    target = nan
    estimator: Estimator | None = None
    try:
        drive.open()
        estimator = make_estimator(drive.read())
        drive.enable()
        clock.start()
        for k in range(n_steps):
            lateness = clock.wait_tick(k)
            if lateness > dt:
                result.overruns += 1
            t = k * dt
            t0 = perf()
            m = drive.read()
            t1 = perf()
            if k:
                estimator.predict(u)
            estimator.update(m.position)
            x_hat = estimator.state
            t2 = perf()
            while next_move < len(moves) and moves[next_move].t_start <= t + 1e-12:
                # A move that starts before the last one ended re-plans it, within this period.
                planned = moves[next_move]
                next_move += 1
                tp = perf()
                controller.plan(planned, x_hat)
                result.planning_us.append((perf() - tp) * 1e-3)
                target = planned.target
            u_raw = controller.command(t, x_hat)
            if not math.isfinite(u_raw):
                raise DriveError(f"controller produced {u_raw} at t = {t:.3f} s")
            u = min(max(u_raw, -u_max), u_max)
            t3 = perf()
            drive.command(u)
            t4 = perf()
            x, v, i = truth.true_state() if truth is not None else (nan, nan, nan)
            i_meas = nan if m.current is None else m.current
            if trace.append(
                (t, x, v, i, u, target, m.position, x_hat[0], x_hat[1], x_hat[2], i_meas,
                 lateness * 1e6, (t4 - t0) * 1e-3, (t2 - t1) * 1e-3, (t3 - t2) * 1e-3)
            ):  # fmt: skip
                trace.flush()
                if on_progress is not None:
                    on_progress(k + 1)
            trace.drain(slack)  # recording only in the period's slack
        k = n_steps
    except (KeyboardInterrupt, StopRunError) as exc:
        result.reason = f"interrupted ({type(exc).__name__})"
    except DriveError as exc:
        result.reason = f"drive fault: {exc}"
        result.faults.append(str(exc))
    finally:
        _safe_stop(drive, trace, truth, k * dt, planned, estimator)
        result.steps = k
        result.wall_s = time.perf_counter() - wall0
        trace.close()
    return result


def _safe_stop(
    drive: Drive,
    trace: TraceBuffer,
    truth: TrueStateSource | None,
    t: float,
    planned: Move | None,
    estimator: Estimator | None,
) -> None:
    """0 V, disable, close; then record the final row. Each part runs even if one fails."""
    for action in (lambda: drive.command(0.0), drive.disable, drive.close):
        with contextlib.suppress(Exception):
            action()
    nan = math.nan
    x = x_hat = (nan, nan, nan)
    try:
        if truth is not None:
            x = truth.true_state()
        if estimator is not None:
            x_hat = tuple(float(v) for v in estimator.state)
    except Exception:
        pass
    target = planned.target if planned is not None else nan
    trace.append((t, *x, 0.0, target, nan, *x_hat, nan, nan, nan, nan, nan))
