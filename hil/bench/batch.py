"""The batch path: many simulated runs of the fixed-rate loop stepped together, as arrays.

:func:`~hil.bench.loop.run_loop` runs one scenario against one drive through the protocols,
about 20 us of Python a period. A sweep's simulated runs in virtual time need none of that
generality, so here ``N`` runs advance one period together: :class:`drivers.batch.SimulatedDrives`,
the estimator's and the controller's batch forms (``BATCH_ESTIMATORS``, ``BATCH_CONTROLLERS``,
registered beside the scalar ones and built from each run's own design) and
:class:`~hil.bench.safety.BatchSupervisor`. A period is the loop's period, in the same order::

    truth -> read -> predict(u_{k-1}) -> sample checks -> update -> plan due moves
    -> plant checks -> command -> envelope -> brake if tripped -> drive command -> row k

and each run's trace, metrics and verdict come from the same code as a protocol run's. A run
the batch path cannot reproduce exactly (see :func:`refusal`, and the batch forms'
``unsupported``: a retreat, a KF whose gain schedule breaks) is run again on the protocol loop.
A test runs sweep points both ways and compares traces to 1e-9 m and metrics to 1e-9.
"""

from __future__ import annotations

import math
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from drivers import batch as drive_batch
from estimators.base import BATCH_ESTIMATORS
from hil.bench.periods import RECORDED, CompiledPeriods
from hil.bench.runner import (
    RunOptions,
    RunParts,
    build_controller,
    estimator_setup,
    feasibility_design,
    horizon_for,
    run_metrics,
    simulate_run,
)
from hil.bench.safety import BatchSupervisor, estimate_cause
from hil.bench.signals import SignalGuard
from hil.config import Move, Scenario
from hil.control import BATCH_CONTROLLERS, Controller
from hil.control.feasibility import NominalLoop
from hil.data.outcome import LoopResult
from hil.data.trace import COLUMNS, INDEX, TraceBuffer

#: Memory for a batch's recorded columns; larger groups are split (bytes).
BATCH_BYTES = 512 * 2**20


class _Pool:
    """Buffers reused from batch to batch in a process: on this VM, memory touched for the
    first time costs about 4 ms/MB (page faults), 20x the cost of writing it again."""

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """An uninitialised array of ``shape`` over the buffer ``name`` (grown if need be)."""
        size = math.prod(shape)
        buffer = self._buffers.get(name)
        if buffer is None or buffer.size < size:
            buffer = self._buffers[name] = np.empty(size)
        return buffer[:size].reshape(shape)


_POOL = _Pool()


def refusal(scenario: Scenario, options: RunOptions) -> str | None:
    """Why this run needs the protocol loop (``None``: the batch path runs it)."""
    if options.drive != "sim":
        return f"--drive {options.drive}"
    if options.realtime:
        return "real time"
    if scenario.faults:
        return "injected faults"
    if scenario.is_open_loop:
        return "open loop"
    if scenario.bench.drive.interface != "voltage":
        return "a current-commanded drive"
    if options.controller not in BATCH_CONTROLLERS:
        return f"controller {options.controller} has no batch form"
    if options.estimator not in BATCH_ESTIMATORS:
        return f"estimator {options.estimator} has no batch form"
    return drive_batch.refusal(scenario.bench.sensor)


def compiled_refusal(scenario: Scenario, options: RunOptions) -> str | None:
    """Why this run cannot take the compiled path of :func:`run_compiled` (``None``: it can)."""
    reason = refusal(scenario, options)
    if reason is None and not hasattr(BATCH_CONTROLLERS.get(options.controller), "compiled_command"):
        reason = f"controller {options.controller} has no compiled command"
    if reason is None and not hasattr(BATCH_ESTIMATORS.get(options.estimator), "kernel_arrays"):
        reason = f"estimator {options.estimator} has no compiled form"
    return reason


def run_compiled(
    scenario: Scenario,
    options: RunOptions,
    trace: TraceBuffer,
    signals: SignalGuard | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> tuple[LoopResult, RunParts] | None:
    """One run of ``hil run`` on the batch path, its ordinary periods compiled: the same run as
    the protocol loop's (to 1e-9, ``tests/test_batch.py``), at a few microseconds a period.

    Its rows go to ``trace`` (and its sinks) chunk by chunk once the run has been stepped, and
    ``trace`` is closed; ``wall_s`` counts both. ``None``: a run that left what the batch path
    reproduces (:func:`_run_group`), with nothing written: the protocol loop runs it. The run
    is one that :func:`compiled_refusal` passes.
    """
    t0 = time.perf_counter()
    guard = signals or SignalGuard()
    guard.poll()  # (from here a signal ends the run at the top of a period, as in the loop)
    with threadpool_limits(limits=1):
        (run,) = _run_group([scenario], [options], BatchStats(runs=1), guard)
    if run is None:
        guard.resume()  # (the protocol loop starts from the beginning: its own phases)
        return None
    guard.defer()
    computed, result, parts = run
    try:
        trace.extend(computed.table(), on_progress)
        result.wall_s = time.perf_counter() - t0
    finally:
        trace.close()
    return result, parts


@dataclass
class BatchStats:
    """How a set of runs went through the batch path.

    Attributes
    ----------
    runs : int
        Runs asked for.
    batched : int
        Runs whose results come from the batch path.
    protocol : dict
        Runs that went through the protocol loop, by reason.
    periods : int
        Run-periods stepped by the batch path.
    step_s : float
        Time in the batch path's periods (s): ``periods / step_s`` is its throughput.
    event_steps : int
        Run-periods handed to a run's own plant integrator (stick-slip, end stops, clutch).
    compiled_periods : int
        Run-periods stepped in compiled code (:mod:`hil.bench.periods`), not period by
        period in Python.
    period_ns : list of ndarray
        Each batch group's wall time per period (ns), for the benchmark.
    """

    runs: int = 0
    batched: int = 0
    protocol: dict[str, int] = field(default_factory=dict)
    periods: int = 0
    step_s: float = 0.0
    event_steps: int = 0
    compiled_periods: int = 0
    period_ns: list[np.ndarray] = field(default_factory=list)

    def note(self, reason: str) -> None:
        self.protocol[reason] = self.protocol.get(reason, 0) + 1


Result = tuple[dict[str, Any], TraceBuffer]


def simulate_batch(
    scenarios: Sequence[Scenario],
    options: Sequence[RunOptions],
    max_batch: int | None = None,
    compiled: bool = True,
) -> tuple[list[Result], BatchStats]:
    """Every run's metrics and trace, as :func:`~hil.bench.runner.simulate_run` computes them:
    on the batch path where it can, on the protocol loop where not.

    ``max_batch`` caps the runs stepped together (default: what :data:`BATCH_BYTES` holds);
    ``compiled``: step the ordinary periods in compiled code (:mod:`hil.bench.periods`).

    Raises
    ------
    ConfigError
        An option the bench cannot serve (as :func:`simulate_run`).
    """
    stats = BatchStats(runs=len(scenarios))
    results: list[Result | None] = [None] * len(scenarios)
    groups: dict[tuple[Any, ...], list[int]] = {}
    for r, (s, o) in enumerate(zip(scenarios, options, strict=True)):
        reason = refusal(s, o)
        if reason is not None:
            stats.note(reason)
            results[r] = simulate_run(s, o)
            continue
        dt = s.bench.loop.dt
        key = (
            dt,
            round(s.duration / dt),
            o.controller,
            o.estimator,
            max(2, round(s.bench.safety.stall_time / dt)),
        )
        groups.setdefault(key, []).append(r)
    for (_, periods, *_), members in groups.items():
        size = max_batch or max(1, BATCH_BYTES // ((periods + 1) * len(RECORDED) * 8))
        for start in range(0, len(members), size):
            part = members[start : start + size]
            with threadpool_limits(limits=1):
                done = _run_group(
                    [scenarios[r] for r in part], [options[r] for r in part], stats, compiled=compiled
                )
            for r, run in zip(part, done, strict=True):
                if run is None:
                    stats.note("left the batch path's envelope")
                    results[r] = simulate_run(scenarios[r], options[r])
                    continue
                stats.batched += 1
                trace, result, parts = run
                metrics = run_metrics(scenarios[r], options[r], parts, trace, result, options[r].analysis)
                results[r] = metrics, trace
    return [r for r in results if r is not None], stats


#: Controllers and feasibility designs built so far in this process, by their design inputs.
_DESIGNS: dict[bytes, tuple[Controller, NominalLoop | None]] = {}


def _design(scenario: Scenario, name: str, estimator: str) -> tuple[Controller, NominalLoop | None]:
    """The run's controller and feasibility design, shared by the runs with the same inputs
    (plant, settings, period, horizon, limits): one backward Riccati solve per design."""
    b = scenario.bench
    key = pickle.dumps(
        (name, estimator, b.plant, b.controller, b.loop.dt, horizon_for(scenario), b.limits, b.estimator)
    )
    found = _DESIGNS.get(key)
    if found is None:
        if len(_DESIGNS) >= 256:
            _DESIGNS.clear()
        controller = build_controller(scenario, name)
        found = _DESIGNS[key] = (controller, feasibility_design(scenario, controller, name, estimator))
    return found


Run = tuple[TraceBuffer, LoopResult, RunParts]


def _run_group(
    scenarios: list[Scenario],
    options: list[RunOptions],
    stats: BatchStats,
    stop: SignalGuard | None = None,
    compiled: bool = True,
) -> list[Run | None]:
    """Runs with one period, length, controller and estimator, stepped together (``None``: a
    run the batch path cannot reproduce). A signal that ``stop`` records ends them at the top
    of the next period, as it ends the protocol loop; ``compiled``: step the ordinary periods
    in compiled code (:mod:`hil.bench.periods`)."""
    n = len(scenarios)
    benches = [s.bench for s in scenarios]
    dt = benches[0].loop.dt
    n_steps = round(scenarios[0].duration / dt)
    t_wall = time.perf_counter()
    drives = drive_batch.SimulatedDrives(
        [b.simulated_plant for b in benches],
        [b.limits for b in benches],
        [b.sensor for b in benches],
        dt,
        np.array([s.initial_state for s in scenarios], dtype=float),
        [b.substeps for b in benches],
    )
    z0, i0, _, _ = drives.read()  # the first measurement, that the estimator starts from
    setups = [estimator_setup(b, None, float(z0[r]), float(i0[r])) for r, b in enumerate(benches)]
    estimator = BATCH_ESTIMATORS.get(options[0].estimator)(setups, drives)
    designs = [_design(s, o.controller, o.estimator) for s, o in zip(scenarios, options, strict=True)]
    controller = BATCH_CONTROLLERS.get(options[0].controller)([d[0] for d in designs])
    supervisor = BatchSupervisor(
        [b.safety for b in benches], [b.plant for b in benches], [b.limits for b in benches], dt
    )
    supply = np.array([b.limits.supply_voltage for b in benches])
    drives.enable()

    rec_all = _POOL.get("by period", (len(RECORDED), n_steps + 1, n))
    rec = dict(zip(RECORDED, rec_all, strict=True))
    schedule = _Moves([list(s.moves) for s in scenarios])
    u = np.zeros(n)
    period_ns = np.empty(n_steps, dtype=np.int64)
    no_run = np.zeros(n, dtype=bool)
    fast = (
        CompiledPeriods.of(drives, estimator, supervisor, controller, rec_all, drive_batch.NOISE_BLOCK)
        if compiled
        else None
    )
    perf = time.perf_counter_ns
    t_loop = time.perf_counter()
    k = 0
    while k < n_steps:
        if stop is not None and stop.requested:
            break
        if fast:
            # The ordinary periods in one compiled call; their time is shared out evenly.
            p0, k0 = perf(), k
            k = fast.run(k, schedule.next_due, u, schedule.target)
            if k > k0:
                period_ns[k0:k] = (perf() - p0) // (k - k0)
                stats.compiled_periods += (k - k0) * n
            if k == n_steps:
                break
        p0 = perf()
        t = k * dt
        rec["x"][k], rec["v"][k], rec["i"][k] = drives.x, drives.v, drives.i
        z, current, overcurrent, end_stop = drives.read()
        if k:
            estimator.predict(u)
        use, reacquire = supervisor.use_measurement(t, z, estimator.state()[0])
        if reacquire.any():
            estimator.reset(reacquire, z)
        estimator.update(z, use)
        xh, vh, ih = estimator.state()
        if t + 1e-12 >= schedule.next_due:
            schedule.start_due(t, supervisor, controller, xh, vh, ih)
        supervisor.check_plant(t, (overcurrent, end_stop), current, u, supply)
        bad = ~np.isfinite(xh + vh + ih)  # (a sum is finite where all three are)
        if bad.any():
            estimates: list[list[float]] = np.column_stack([xh, vh, ih]).tolist()
            supervisor.trip(t, bad, "software", _cause_of(estimates))
        # (the loop asks no command of a run braked before it)
        braked = supervisor.braked.copy() if supervisor.braked.any() else no_run
        u_demand = controller.command(t, xh, vh, ih)
        u = supervisor.envelope(t, u_demand, vh, xh, supply)  # 0 V where it trips
        if braked is not no_run or supervisor.braked.any():
            u_demand = np.where(braked, 0.0, u_demand)
            u = np.where(braked, 0.0, u)
            newly = supervisor.braked & drives.enabled
            if newly.any():
                drives.disable(newly)
                estimator.brake(newly)
        drives.command(u)
        row = rec
        row["u"][k], row["target"][k], row["x_meas"][k], row["i_meas"][k] = u, schedule.target, z, current
        row["x_hat"][k], row["v_hat"][k], row["i_hat"][k] = xh, vh, ih
        row["stale"][k], row["u_demand"][k] = ~use, u_demand
        drives.step()
        period_ns[k] = perf() - p0
        k += 1
    end = k  # (n_steps, or the period a signal stopped the runs at)
    stats.step_s += time.perf_counter() - t_loop
    stats.periods += n * end
    stats.event_steps += drives.event_steps
    stats.period_ns.append(period_ns[:end])
    # The safe stop's row: 0 V, the state the last period ended in, the estimate not predicted.
    drives.disable(np.ones(n, dtype=bool))
    rec["x"][end], rec["v"][end], rec["i"][end] = drives.x, drives.v, drives.i
    rec["u"][end], rec["u_demand"][end], rec["stale"][end] = 0.0, 0.0, 1.0
    rec["x_meas"][end], rec["i_meas"][end] = np.nan, np.nan
    rec["target"][end] = [m.target if m is not None else math.nan for m in schedule.planned]
    rec["x_hat"][end], rec["v_hat"][end], rec["i_hat"][end] = estimator.state()
    by_run = dict(zip(RECORDED, _POOL.get("by run", (len(RECORDED), n, end + 1)), strict=True))
    for name in RECORDED:
        by_run[name][...] = rec[name][: end + 1].T  # (each run's rows contiguous, for its trace)
    wall_each = (time.perf_counter() - t_wall) / n
    unsupported = supervisor.unsupported | estimator.unsupported | controller.unsupported
    out: list[Run | None] = []
    for r in range(n):
        if unsupported[r]:
            out.append(None)
            continue
        trace = TraceBuffer.from_table(_table(by_run, r, end, dt))
        result = LoopResult(steps=end, wall_s=wall_each, planning_us=schedule.planning_us[r])
        events = supervisor.events[r]
        result.faults = [f"{e.t:.3f} s {e.kind}: {e.cause} -> {e.reaction}" for e in events]
        if end < n_steps:
            result.reason = f"interrupted by {stop.requested if stop is not None else 'a stop'}"
        elif events:
            result.reason = f"safe stop: {events[0].kind} at {events[0].t:.3f} s"
        parts = RunParts(
            controller_name=designs[r][0].name,
            drive_name="sim",
            design=designs[r][1],
            energy=drives.energy(r),
            events=events,
            counts={
                "rejected_samples": int(supervisor.rejected_samples[r]),
                "stale_samples": 0,
                "envelope_clamps": int(supervisor.envelope_clamps[r]),
            },
            has_truth=True,
        )
        out.append((trace, result, parts))
    return out


def _cause_of(estimates: list[list[float]]) -> Callable[[int], str]:
    """The software fault's cause of run ``r``: its estimate."""
    return lambda r: estimate_cause(estimates[r])


class _Moves:
    """Each run's moves: which is next, which was planned last, the target it drives to."""

    def __init__(self, moves: list[list[Move]]) -> None:
        n = len(moves)
        self.moves = moves
        self.next = [0] * n
        self.next_start = np.array([m[0].t_start if m else math.inf for m in moves])
        self.next_due = float(self.next_start.min())  # the earliest start still to come (s)
        self.planned: list[Move | None] = [None] * n
        self.planning_us: list[list[float]] = [[] for _ in range(n)]
        self.target = np.full(n, np.nan)

    def start_due(
        self,
        t: float,
        supervisor: BatchSupervisor,
        controller: Any,
        xh: np.ndarray,
        vh: np.ndarray,
        ih: np.ndarray,
    ) -> None:
        """Plan the moves that start now, as the loop does: a move starting before the last
        ended replaces it, within this period; a braked run plans nothing."""
        for r in np.flatnonzero(self.next_start <= t + 1e-12).tolist():
            moves = self.moves[r]
            while self.next[r] < len(moves) and moves[self.next[r]].t_start <= t + 1e-12:
                move = moves[self.next[r]]
                self.planned[r] = move
                self.next[r] += 1
                if not supervisor.braked[r]:
                    t0 = time.perf_counter_ns()
                    controller.plan(r, move, np.array([xh[r], vh[r], ih[r]]))
                    self.planning_us[r].append((time.perf_counter_ns() - t0) * 1e-3)
                    self.target[r] = move.target
            self.next_start[r] = moves[self.next[r]].t_start if self.next[r] < len(moves) else math.inf
        self.next_due = float(self.next_start.min())


def _table(rec: dict[str, np.ndarray], r: int, n_steps: int, dt: float) -> np.ndarray:
    """Run ``r``'s trace as the protocol loop writes it (``rec``: each column by run, then row;
    the timing columns are not measured per run)."""
    table = np.full((n_steps + 1, len(COLUMNS)), np.nan)
    table[:, INDEX["t"]] = np.arange(n_steps + 1) * dt
    for name in RECORDED:
        table[:, INDEX[name]] = rec[name][r]
    table[:, INDEX["skipped"]] = 0.0
    table[:-1, INDEX["jitter_us"]] = 0.0  # virtual time: every tick on time
    return table


def warm_kernels() -> None:
    """Every registered batch controller and estimator, on the batch path and on its compiled
    periods, for 20 ms, J* of a 20 ms move and an identification experiment's closed loop for
    20 periods: numba compiles the kernels they call into its on-disk cache (about 6 s of CPU
    on a fresh install) or loads them from it (0.2 s). A process that is about to start many
    that use them (a test session) calls this first, so that they load the kernels rather
    than each compile them."""
    import dataclasses

    from drivers.batch import SimulatedDrives
    from drivers.simulated import SensorConfig
    from hil.config import load_scenario
    from hil.config.bench import builtin_bench
    from hil.control.optimum import optimal_move
    from hil.ident.kernels import pd_steps

    short = dataclasses.replace(load_scenario("paper-tf2", builtin_bench()), duration=0.02)
    options = [
        RunOptions(controller=controller, estimator=estimator, analysis=False, record=False)
        for controller in BATCH_CONTROLLERS.names()
        for estimator in BATCH_ESTIMATORS.names()
    ]
    for compiled in (True, False):
        simulate_batch([short] * len(options), options, compiled=compiled)
    b = short.bench  # (definite weights: the paper's S has no optimum)
    optimal_move(b.simulated_plant, b.limits, np.eye(3), 1.0, np.eye(3), (0.05, 0, 0), 0.06, 0.02, b.loop.dt)
    dt, rest = b.loop.dt, np.zeros((1, 3))
    one = SimulatedDrives([b.simulated_plant], [b.limits], [SensorConfig()], dt, rest, [b.substeps])
    states, voltages = np.empty((21, 3)), np.empty(20)
    pd_steps(np.full(20, 0.06), (1.0, 1.0, 24.0, dt), 0.05, one.period_from((0.05, 0, 0)), states, voltages)
