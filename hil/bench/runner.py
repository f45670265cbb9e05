"""Assemble a bench from its configuration, run a scenario and write the run folder."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import math
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from threadpoolctl import threadpool_limits

from drivers.base import (
    DRIVES,
    BusFigures,
    CommandInterface,
    Drive,
    DriveError,
    DriveKind,
    DriveSetup,
    Measurement,
    TrueStateSource,
)
from drivers.cache import cached
from drivers.registry import Registry, UnknownNameError
from drivers.simulated import SimulatedDrive
from estimators.base import ESTIMATORS, Estimator, EstimatorSetup
from hil.bench.clock import Clock, RealTimeClock, VirtualClock
from hil.bench.faults import FaultInjector, FaultyController, FaultyDrive, FaultyEstimator
from hil.bench.loop import run_loop
from hil.bench.priority import realtime_priority
from hil.bench.safety import Supervisor
from hil.bench.signals import SignalGuard, StopRunError, stop_on_signals
from hil.config import Bench, ConfigError, Scenario, model_bench
from hil.config.scenario import DEFAULT_CONTROLLER
from hil.control import (
    CONTROLLERS,
    Controller,
    FastSDRE,
    OpenLoop,
    make_controller,
    plans_minimum_time,
    solves_each_period,
)
from hil.control.controllers.friction_lqr import FrictionLQR
from hil.control.feasibility import NominalLoop
from hil.control.optimum import optimal_move
from hil.data.assessments import RunView, evaluate_assessments
from hil.data.criteria import evaluate_criteria, refuse_expired
from hil.data.files import check_free_space, claim_file, write_json, write_text
from hil.data.measurements import FAIL, verdict
from hil.data.metrics import compute_metrics
from hil.data.outcome import LoopResult, SafetyEvent
from hil.data.provenance import records, start_folder, write_resolved
from hil.data.recorder import Recorder, RecordingError, check_viewer_url
from hil.data.trace import INDEX, CsvSink, TraceBuffer, TraceSink


@dataclass
class RunOptions:
    """What ``hil run`` was asked for."""

    #: ``""``: the scenario's ``default_controller``, else fast-sdre (:func:`with_controller`).
    controller: str = ""
    estimator: str = "kf"
    realtime: bool = False
    out: Path | None = None
    drive: str = "sim"
    bus: str | None = None
    rrd: Path | None = None  # default: run.rrd in the run folder
    spawn: bool = False
    connect: str | None = None
    record: bool = True
    #: The physical bound and the fastest feasible t_f of every move (LPs and nominal moves:
    #: up to a few seconds a move); off for bulk runs such as fuzzing.
    analysis: bool = True
    #: Replace an existing output folder of hil at ``out``.
    force: bool = False
    #: Also write each move's optimal trajectory (``optimal.csv``, ``/optimal/*`` in run.rrd).
    optimum: bool = False
    #: Also write ``trace.mf4`` (and a bus run's ``can.mf4``): :mod:`hil.data.mf4`.
    mf4: bool = False
    #: The bench file, and how it was chosen (``--bench``, ``./bench.toml``, the packaged
    #: default); the scenario's bench may override some of its tables.
    bench_file: str = ""
    bench_origin: str = "given"
    #: Who runs the test (``--operator``; ``None``: ``$HIL_OPERATOR`` or the login name).
    operator: str | None = None
    #: Which loop steps a run in virtual time (:mod:`hil.bench.compiled_path`): ``auto``,
    #: ``compiled`` or ``protocol``.
    loop: str = "auto"

    def details(self) -> dict[str, Any]:
        """The options that shape the run, for its provenance."""
        keys = (
            "controller",
            "estimator",
            "realtime",
            "drive",
            "bus",
            "record",
            "analysis",
            "optimum",
            "mf4",
            "loop",
        )
        return {k: getattr(self, k) for k in keys}


#: The longest a real-time run waits for its recording process to be ready (s): a slower
#: one (a machine far busier than this one's 1-2 s) records all the same, started beside it.
RECORDER_READY_S = 10.0
#: Bytes a period of each output takes (measured on paper-tf3: 219, 378 and about 130).
BYTES_PER_ROW = {"trace.csv": 230, "run.rrd": 400, "can.asc": 150}


class FastPath(Protocol):
    """Another way to step a run than the protocol loop (:class:`hil.bench.compiled_path.CompiledLoop`)."""

    def chosen(self, scenario: Scenario, options: RunOptions) -> bool:
        """Whether it takes this run (raises ``ConfigError`` for one it was asked for and cannot)."""

    def run(
        self,
        scenario: Scenario,
        options: RunOptions,
        trace: TraceBuffer,
        signals: SignalGuard,
        on_progress: Callable[[int], None] | None,
    ) -> tuple[LoopResult, RunParts] | None:
        """The run's result and parts, its rows in ``trace`` (closed); ``None``: a run it
        turned out not to reproduce, with nothing written (the protocol loop runs it)."""


@dataclass
class RunOutcome:
    out: Path
    metrics: dict[str, Any]
    result: LoopResult
    #: The stop signal the run received (``"SIGTERM"``), at any moment of it, else ``None``: one
    #: that came while it wrote its outputs was noted and nothing more (a suite ran on).
    signal: str | None = None


def estimator_setup(
    bench: Bench,
    truth: TrueStateSource | None,
    x0_measured: float,
    i0_measured: float | None = None,
    realtime: bool = False,
) -> EstimatorSetup:
    """What the run's estimator is built from: the bench's model and noise, its initial state
    from ``bench.toml`` or the first measurement: its position, at rest, and its current where
    the drive measures one (a move may start under current: the paper's starts at 2.5 A)."""
    e = bench.estimator
    s = bench.sensor
    i0 = i0_measured if i0_measured is not None and math.isfinite(i0_measured) else 0.0
    return EstimatorSetup(
        params=bench.plant,
        limits=bench.limits,
        dt=bench.loop.dt,
        x0=np.array(e.initial_state if e.initial_state is not None else (x0_measured, 0.0, i0)),
        P0=e.P0,
        q=e.process_noise,
        r=e.measurement_noise or max(s.noise_std**2 + s.resolution**2 / 12.0, 1e-14),
        substeps=bench.substeps,
        truth=truth,
        realtime=realtime,
    )


def make_estimator(
    name: str,
    bench: Bench,
    truth: TrueStateSource | None,
    x0_measured: float,
    i0_measured: float | None = None,
    realtime: bool = False,
) -> Estimator:
    """Build the estimator registered as ``name`` (see :func:`estimator_setup`).

    Raises
    ------
    ConfigError
        An unknown name, or one the drive cannot serve (``none`` without a simulated drive).
    """
    try:
        return ESTIMATORS.get(name)(estimator_setup(bench, truth, x0_measured, i0_measured, realtime))
    except (UnknownNameError, ValueError) as exc:
        raise ConfigError(str(exc)) from None


def horizon_for(scenario: Scenario) -> float:
    """The longest t_f of the scenario's moves (s), the horizon finite-time designs tabulate."""
    return max((m.tf for m in scenario.moves), default=1.0)


def build_controller(scenario: Scenario, name: str) -> Controller:
    """The run's controller: the open-loop steps, or the registered controller ``name``.

    Raises
    ------
    ConfigError
        An unknown name.
    """
    bench = scenario.bench
    if scenario.is_open_loop:
        return OpenLoop(scenario.open_loop)
    try:
        return make_controller(
            name,
            bench.plant,
            bench.controller,
            bench.loop.dt,
            horizon_for(scenario),
            bench.limits,
        )
    except UnknownNameError as exc:
        raise ConfigError(str(exc)) from None


def new_run_dir(root: Path, scenario: str) -> Path:
    """A run folder under ``root`` named after the time and the scenario, not yet existing."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        path = root / (f"{stamp}-{scenario}" + (f"-{n}" if n else ""))
        if not path.exists():
            return path
    raise ConfigError(f"{root}: cannot make a new run folder")


@dataclass
class Assembly:
    """A bench put together for one scenario: what :func:`~hil.bench.loop.run_loop` needs.

    Attributes
    ----------
    drive : Drive
        What the loop talks to (the backend, with the scenario's faults in front of it).
    backend : Drive
        The backend itself.
    truth : TrueStateSource or None
        The true state, in simulation.
    controller : Controller
        The run's controller (faults in front of it, if any).
    estimator_for : callable
        Builds the estimator from the first measurement.
    supervisor : Supervisor
        The run's safety supervisor.
    injector : FaultInjector
        The scenario's faults.
    clock : Clock
        Virtual or real time.
    design : NominalLoop or None
        The run's loop as feasibility simulates it (none in open loop).
    model : Scenario
        The scenario as the controller sees the drive (:func:`~hil.config.model_bench`): the
        one the loop runs and the analysis judges.
    """

    drive: Drive
    backend: Drive
    truth: TrueStateSource | None
    controller: Controller
    estimator_for: Callable[[Measurement], Estimator]
    supervisor: Supervisor
    injector: FaultInjector
    clock: Clock
    design: NominalLoop | None
    model: Scenario

    def run(self, trace: TraceBuffer, **kwargs: Any) -> LoopResult:
        """:func:`~hil.bench.loop.run_loop` on this bench (``kwargs``: its callbacks)."""
        return run_loop(
            self.model,
            self.drive,
            self.estimator_for,
            self.controller,
            self.clock,
            trace,
            self.supervisor,
            truth=self.truth,
            **kwargs,
        )


def drive_kind(name: str) -> DriveKind:
    """The registered drive backend ``name``.

    Raises
    ------
    ConfigError
        No backend of that name.
    """
    try:
        return DRIVES.get(name)
    except UnknownNameError as exc:
        raise ConfigError(str(exc)) from None


def with_controller(options: RunOptions, scenario: Scenario) -> RunOptions:
    """``options`` with the controller resolved: the one asked for, else the scenario's own,
    else :data:`DEFAULT_CONTROLLER`; checked against the scenario.

    Raises
    ------
    ConfigError
        An unknown controller, or ``tf = "min"`` for one that does not plan it.
    """
    name = options.controller or scenario.default_controller or DEFAULT_CONTROLLER
    if not scenario.is_open_loop:
        try:
            plans = plans_minimum_time(name)
        except UnknownNameError as exc:
            where = "--controller" if options.controller else f"{scenario.source}: default_controller"
            raise ConfigError(f"{where}: {exc}") from None
        if not plans and any(m.minimum_time for m in scenario.moves):
            able = ", ".join(n for n in CONTROLLERS.names() if plans_minimum_time(n))
            raise ConfigError(
                f'{scenario.name}: tf = "min" needs a controller that plans a minimum-time move ({able}); '
                f"{name} tracks a fixed-t_f design and would miss it"
            )
    return options if name == options.controller else dataclasses.replace(options, controller=name)


def check_interface(options: RunOptions, scenario: Scenario, interface: CommandInterface) -> None:
    """The controller and estimator work on a drive of ``interface`` (their registrations say).

    Raises
    ------
    ConfigError
        One line: which part, and what it works on.
    """
    parts: list[tuple[Registry[Any], str]] = [(ESTIMATORS, options.estimator)]
    if not scenario.is_open_loop:
        parts.append((CONTROLLERS, options.controller))
    for registry, name in parts:
        try:
            registry.check_interface(name, interface.value)
        except (UnknownNameError, ValueError) as exc:
            raise ConfigError(f"--drive {options.drive}: {exc}") from None


@contextmanager
def assemble(scenario: Scenario, options: RunOptions, out: Path | None) -> Iterator[Assembly]:
    """Start the backend and build controller, estimator, supervisor and faults for ``scenario``;
    leaving the context stops what the backend started.

    Raises
    ------
    ConfigError
        An option or a fault the bench cannot serve.
    """
    options = with_controller(options, scenario)
    bench = scenario.bench
    dt = bench.loop.dt
    kind = drive_kind(options.drive)
    # A drive on its own (real) time needs a real-time loop.
    realtime = options.realtime or kind.realtime
    clock: Clock = RealTimeClock(dt, bench.loop.spin_s) if realtime else VirtualClock(dt)
    try:
        can = bench.can.with_bus(options.bus)
    except ValueError as exc:
        raise ConfigError(f"--bus: {exc}") from None
    setup = DriveSetup(
        bench.simulated_plant,  # the design model unless [simulation] plant says otherwise
        bench.limits,
        bench.sensor,
        can,
        dt,
        clock.now,
        scenario.initial_state,
        bench.substeps,
        out,
        bench.drive,
        bench.cia402,
        bench.loop.spin_s if realtime else 0.0,
    )
    with contextlib.ExitStack() as stack:
        try:
            backend, plant = stack.enter_context(kind.start(setup))
        except DriveError as exc:  # a backend refusing its settings, before any bus traffic
            raise ConfigError(f"--drive {options.drive}: {exc}") from None
        truth = backend if isinstance(backend, TrueStateSource) else None
        if options.estimator == "none" and truth is None:
            raise ConfigError(
                f"--estimator none needs the simulated drive (the true state), not --drive {options.drive}"
            )
        # The physical actuator is the backend's; what follows sees the drive's interface.
        check_interface(options, scenario, backend.interface)
        scenario = dataclasses.replace(scenario, bench=model_bench(bench, backend.interface))
        bench = scenario.bench
        controller = build_controller(scenario, options.controller)
        design = feasibility_design(scenario, controller, options.controller, options.estimator)
        try:
            injector = FaultInjector(
                scenario.faults, plant, seed=bench.sensor.seed + 1, end=scenario.duration
            )
        except ValueError as exc:
            raise ConfigError(f"{scenario.name}: {exc}") from None
        drive: Drive = FaultyDrive(backend, injector, clock) if scenario.faults else backend
        if scenario.faults:
            controller = FaultyController(controller, injector)

        if realtime:
            # What the estimator loads (filterpy, for a KF's hand-over to its full filter) is
            # loaded now: from the drive's first status to the first command is one period.
            make_estimator(options.estimator, bench, truth, scenario.initial_state[0], realtime=True)

        def estimator_for(m: Measurement) -> Estimator:
            est = make_estimator(options.estimator, bench, truth, m.position, m.current, clock.realtime)
            return FaultyEstimator(est, injector) if scenario.faults else est

        supervisor = Supervisor(bench.safety, bench.plant, bench.limits, dt)
        yield Assembly(
            drive, backend, truth, controller, estimator_for, supervisor, injector, clock, design, scenario
        )


def run_scenario(
    scenario: Scenario,
    options: RunOptions,
    *,
    extra_sinks: list[TraceSink] | None = None,
    on_progress: Callable[[int], None] | None = None,
    compiled: FastPath | None = None,
) -> RunOutcome:
    """Run one scenario into its run folder: ``provenance.json``, the resolved bench and
    scenario, ``trace.csv``, ``run.rrd`` (and ``can.asc``) and, last, ``metrics.json``.

    ``compiled``: the compiled path, for the runs that ``options.loop`` puts on it (without
    it, every run is the protocol loop's).

    Raises
    ------
    ConfigError
        Bad options, an output folder that exists or cannot hold the run (checked before
        anything starts), a drive that cannot be reached (the folder is removed again), or an
        output that cannot be written.
    StopRunError
        A signal before the loop began.
    """
    bench = scenario.bench
    options = with_controller(options, scenario)
    refuse_expired(scenario)
    kind = drive_kind(options.drive)
    if not kind.knows_truth:  # (judged, they failed: "no value in the window")
        from hil.data.assessments import truth_signals

        for a in scenario.assessments:
            if named := truth_signals(a):
                raise ConfigError(
                    f"{scenario.source}: assessment {a.name!r}: {named[0]} is the true state, which only a "
                    f"simulated run knows (--drive {options.drive}: position, speed, current are measured)"
                )
    if options.connect is not None:
        check_viewer_url(options.connect)
    if options.rrd is not None:
        claim_file(options.rrd, options.force, "--rrd")
    out = options.out or new_run_dir(Path("runs"), scenario.name)
    rows = round(scenario.duration * bench.loop.rate_hz) + 1
    files = ["trace.csv", *(["run.rrd"] if options.record and options.rrd is None else [])]
    claimed = loop_ran = False
    rec: Recorder | None = None
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    try:
        with stop_on_signals() as signals:
            start_folder(
                out,
                options.force,
                scenario,
                options.bench_origin,
                options.bench_file,
                operator=options.operator,
                options=options.details(),
            )
            claimed = True
            per_row = sum(BYTES_PER_ROW[f] for f in files + (["can.asc"] if kind.uses_bus else []))
            check_free_space(out, rows * per_row)
            write_resolved(out, scenario)
            with threadpool_limits(limits=1), assemble(scenario, options, out) as rig:
                realtime = rig.clock.realtime
                # Virtual time has no deadline: bigger chunks halve the CSV formatting cost per row.
                chunk = 250 if realtime else 1000
                trace = TraceBuffer(chunk_rows=chunk)
                trace.sinks.append(
                    CsvSink(out / "trace.csv", rows_per_task=chunk // 2 if realtime else chunk)
                )
                rrd = None
                if options.record:
                    rrd = options.rrd or out / "run.rrd"
                    rec = Recorder(scenario.name, rrd, options.spawn, options.connect)
                    trace.sinks.append(rec)
                    if realtime:  # (its start-up is not run beside the loop's first periods)
                        rec.wait_ready(RECORDER_READY_S)
                trace.sinks.extend(extra_sinks or [])
                priority = bench.loop.priority if realtime else 0
                fast = None
                if compiled is not None and compiled.chosen(rig.model, options):
                    fast = compiled.run(rig.model, options, trace, signals, on_progress)
                with realtime_priority(priority) as scheduling:
                    # A signal ends the loop at a period boundary; none cuts the safe stop short.
                    result = fast[0] if fast else rig.run(trace, on_progress=on_progress, signals=signals)
            if result.setup_error is not None:
                raise ConfigError(f"--drive {options.drive}: {result.setup_error}")
            loop_ran = True
            scenario = rig.model
            parts = fast[1] if fast else _parts(scenario, rig)
            if options.optimum and rig.truth is not None:
                write_optimum(out, scenario, trace, rec)
            if options.mf4:
                write_mf4(out, scenario, trace, options.operator)
            if rec is not None:
                try:
                    rec.events(run_events(trace, result, parts.events, parts.injected))
                    rec.finish()
                except RecordingError as exc:  # the recording's loss must not lose the metrics
                    trace.errors.append(f"recording: {exc}")
            signals.resume()  # the analysis may take long: a signal ends it (and only it)
            try:
                if signals.requested or signals.late:
                    # The loop was interrupted, or the signal came in its last period or while
                    # its outputs were finished: the user asked to stop, so the analysis (up to
                    # seconds a move) is not started.
                    raise StopRunError(signals.requested or signals.late or "")
                metrics = run_metrics(scenario, options, parts, trace, result, options.analysis)
            except StopRunError as exc:
                signals.defer()
                metrics = run_metrics(scenario, options, parts, trace, result, analysis=False)
                metrics["analysis"] = f"stopped by {exc}: per-move bounds and feasibility not computed"
                if not result.reason.startswith("interrupted"):
                    metrics["end_reason"] = result.reason = f"{result.reason}; analysis interrupted by {exc}"
            signals.defer()
            if trace.errors or "interrupted" in result.reason:
                metrics["passed"], metrics["verdict"] = False, FAIL
            metrics["loop"]["scheduling"] = scheduling
            metrics["loop"]["path"] = "compiled" if fast else "protocol"
            metrics["notes"] = list(scenario.notes)
            metrics["recording"] = str(rrd) if rrd is not None else None
            metrics["provenance"] = {
                "bench": options.bench_file or bench.source,
                "bench_chosen_by": options.bench_origin,
                "scenario_file": scenario.source,
                "description": scenario.description,
                "started_utc": started,
                **records(bench, options.operator),
            }
            write_json(out / "metrics.json", metrics)
    except BaseException:
        # Stopped, refused or failed before the loop ran: nothing ran, leave nothing behind.
        # (After it, signals are handled and a file that cannot be written keeps the rest.)
        if rec is not None:
            with contextlib.suppress(RecordingError):
                rec.finish()  # (what was sent is written: the recording ends complete)
        if claimed and not loop_ran:
            shutil.rmtree(out, ignore_errors=True)
        raise
    return RunOutcome(out, metrics, result, signals.received)


@dataclass
class RunParts:
    """What a run's metrics are computed from, besides its trace and loop result.

    Attributes
    ----------
    controller_name, drive_name : str
        As in ``metrics.json``.
    design : NominalLoop or None
        The loop feasibility is judged on.
    energy : dict or None
        The simulated drive's energy balance (J).
    events : list of SafetyEvent
        Detected faults.
    counts : dict
        The supervisor's ``rejected_samples``, ``stale_samples`` and ``envelope_clamps``.
    injected : list
        Injected faults' ``(t, kind, edge)``.
    has_truth : bool
        The true state is known (simulation).
    can : dict or None
        A CAN drive's figures.
    """

    controller_name: str
    drive_name: str
    design: NominalLoop | None
    energy: dict[str, float] | None
    events: list[SafetyEvent]
    counts: dict[str, int]
    injected: list[tuple[float, str, str]] = dataclasses.field(default_factory=list)
    has_truth: bool = False
    can: dict[str, Any] | None = None


def _parts(scenario: Scenario, rig: Assembly) -> RunParts:
    """A protocol run's :class:`RunParts`, read off its assembly after the loop."""
    backend, supervisor = rig.backend, rig.supervisor
    can = None
    if isinstance(backend, BusFigures):
        from drivers.can_drive import CanDrive  # (python-can: only for a run on a bus)
        from drivers.can_protocol import bus_load

        can = backend.can_metrics()
        if isinstance(backend, CanDrive):
            can["bus_load"] = bus_load(backend.config, scenario.bench.loop.rate_hz)
    return RunParts(
        controller_name=rig.controller.name,
        drive_name=backend.name,
        design=rig.design,
        energy=backend.energy() if isinstance(backend, SimulatedDrive) else None,
        events=supervisor.events,
        counts={
            "rejected_samples": supervisor.rejected_samples,
            "stale_samples": supervisor.stale_samples,
            "envelope_clamps": supervisor.envelope_clamps,
        },
        injected=rig.injector.log,
        has_truth=rig.truth is not None,
        can=can,
    )


def run_metrics(
    scenario: Scenario,
    options: RunOptions,
    parts: RunParts,
    trace: TraceBuffer,
    result: LoopResult,
    analysis: bool,
) -> dict[str, Any]:
    """The run's figures, safety record, criteria and verdict (``metrics.json`` less its
    provenance), from the protocol loop or the batch path alike."""
    metrics = compute_metrics(
        scenario,
        parts.controller_name,
        options.estimator,
        parts.drive_name,
        trace,
        result,
        parts.design,
        analysis=analysis,
        energy=parts.energy,
    )
    metrics["safety"] = {
        "events": [dataclasses.asdict(e) for e in parts.events],
        **parts.counts,
        "injected": [{"t": t, "kind": kind, "edge": edge} for t, kind, edge in parts.injected],
    }
    if analysis and parts.has_truth and not scenario.is_open_loop:
        until = parts.events[0].t if parts.events else math.inf
        noise, peak = command_noise(scenario, options.controller, trace, until)
        metrics["command_noise_v"], metrics["max_abs_command_true_state_v"] = noise, peak
    measured = evaluate_criteria(scenario, trace, result, parts.events, parts.injected, parts.has_truth)
    if scenario.assessments:
        view = RunView.of(trace.columns(), scenario.bench.command_unit)
        measured += evaluate_assessments(scenario.assessments, view)
    metrics["measurements"] = [m.as_dict() for m in measured]
    metrics["verdict"] = verdict(metrics["measurements"])
    metrics["passed"] = metrics["verdict"] != FAIL
    if parts.can is not None:
        metrics["can"] = parts.can
    return metrics


def optimal_trajectories(scenario: Scenario, trace: TraceBuffer) -> np.ndarray:
    """Each move's optimum from the true state it started in (:mod:`hil.control.optimum`), as
    rows ``t, x, v, i, u, move`` (SI units; ``u`` held over the period; NaN ``u`` on a move's
    last row)."""
    bench = scenario.bench
    w = bench.controller.weights
    table = trace.table()
    t = table[:, INDEX["t"]]
    pieces = []
    for n, m in enumerate(scenario.moves):
        if m.t_start > t[-1]:
            break
        start = int(np.argmin(np.abs(t - m.t_start)))
        x, v, i = (float(table[start, INDEX[c]]) for c in ("x", "v", "i"))
        args = (
            bench.simulated_plant, bench.limits, w.Q, float(w.R[0, 0]), w.S, (x, v, i), m.target, m.tf,
            bench.loop.dt, bench.substeps,
        )  # fmt: skip
        best = cached("optimum", args, functools.partial(optimal_move, *args))
        if best is None:
            continue
        rows = np.full((len(best.x), 6), np.nan)
        rows[:, 0] = m.t_start + np.arange(len(best.x)) * bench.loop.dt
        rows[:, 1:4] = best.x
        rows[:-1, 4] = best.u
        rows[:, 5] = n
        pieces.append(rows)
    return np.vstack(pieces) if pieces else np.empty((0, 6))


def write_optimum(out: Path, scenario: Scenario, trace: TraceBuffer, rec: Recorder | None) -> None:
    """``optimal.csv`` and, in the recording, ``/optimal/x`` and ``/optimal/u`` beside the run's own."""
    rows = optimal_trajectories(scenario, trace)
    header = "t,x,v,i,u,move"
    write_text(
        out / "optimal.csv", header + "\n" + "".join(",".join(f"{v:.17g}" for v in r) + "\n" for r in rows)
    )
    if rec is not None and len(rows):
        rec.series("/optimal/x", rows[:, 0], rows[:, 1])
        rec.series("/optimal/u", rows[:, 0], rows[:, 4])


def write_mf4(out: Path, scenario: Scenario, trace: TraceBuffer, operator: str | None = None) -> None:
    """``trace.mf4`` with the resolved inputs attached, and ``can.mf4`` from ``can.asc``, their
    headers naming the DUT, station and operator; a file that cannot be written is a trace
    error (the metrics are kept)."""
    from hil.data.mf4 import Mf4Header, can_log_to_mf4, write_trace_mf4

    unit = scenario.bench.command_unit
    kept = records(scenario.bench, operator)
    dut, station = kept["dut"], kept["station"]
    header = Mf4Header(
        author=kept["operator"]["name"],
        project=scenario.name,
        subject=" ".join(f"{k} {v}" for k, v in dut.items() if v and isinstance(v, str)),
        comment=f"station {station['name'] or '-'} {station['location']}".strip(),
    )
    inputs = {
        n: (out / n).read_text()
        for n in ("bench.resolved.toml", "scenario.resolved.toml")
        if (out / n).is_file()
    }
    try:
        write_trace_mf4(out / "trace.mf4", trace.table(), unit, inputs, header)
        if (out / "can.asc").is_file():
            can_log_to_mf4(out / "can.asc", out / "can.mf4", header)
    except OSError as exc:
        trace.errors.append(f"MF4: {exc}")


def command_noise(
    scenario: Scenario, controller: str, trace: TraceBuffer, until: float
) -> tuple[float, float]:
    """The command's noise: the RMS (V) of the difference between what the controller asked
    for (``u_demand``, on the estimate) and what a copy of it asks for on the true state over
    the same run (planned at the same instants), and the latter's peak |u| (V); up to the first
    detected fault (``until``, s)."""
    table = trace.table()[:-1]  # (the final row is the stop)
    t = table[:, INDEX["t"]]
    rows = t < until - 1e-12
    if not rows.any():
        return math.nan, math.nan
    shadow = build_controller(scenario, controller)
    x_true = table[:, [INDEX["x"], INDEX["v"], INDEX["i"]]]
    u_true = np.empty(int(rows.sum()))
    moves, next_move = scenario.moves, 0
    for k in range(len(u_true)):
        while next_move < len(moves) and moves[next_move].t_start <= t[k] + 1e-12:
            shadow.plan(moves[next_move], x_true[k])
            next_move += 1
        u_true[k] = shadow.command(float(t[k]), x_true[k])
    diff = table[: len(u_true), INDEX["u_demand"]] - u_true
    return float(np.sqrt(np.mean(diff * diff))), float(np.max(np.abs(u_true)))


def simulate_run(scenario: Scenario, options: RunOptions) -> tuple[dict[str, Any], TraceBuffer]:
    """One run in memory, no files and no signal handling (a sweep's worker): its metrics, as
    :func:`run_scenario` computes them, and its trace.

    Raises
    ------
    ConfigError
        An option the bench cannot serve.
    """
    options = with_controller(options, scenario)
    with threadpool_limits(limits=1), assemble(scenario, options, None) as rig:
        trace = TraceBuffer(chunk_rows=1000)
        result = rig.run(trace)
        if result.setup_error is not None:
            raise ConfigError(f"--drive {options.drive}: {result.setup_error}")
        model = rig.model
        return run_metrics(model, options, _parts(model, rig), trace, result, options.analysis), trace


def run_events(
    trace: TraceBuffer,
    result: LoopResult,
    detected: list[SafetyEvent],
    injected: list[tuple[float, str, str]],
) -> list[tuple[float, str, str, float]]:
    """The run's events for its recording: ``(t s, level, text, measured position m)``."""
    table = trace.table()
    t, x = table[:, INDEX["t"]], table[:, INDEX["x_meas"]]
    known = np.isfinite(x)

    def at(when: float) -> float:
        return float(np.interp(when, t[known], x[known])) if known.any() else math.nan

    events = [(when, "INFO", f"fault injected: {kind} ({edge})", at(when)) for when, kind, edge in injected]
    events += [(e.t, "ERROR", f"{e.kind}: {e.cause} -> {e.reaction}", at(e.t)) for e in detected]
    if len(t):
        level = "INFO" if result.reason == "completed" else "WARN"
        events.append((float(t[-1]), level, f"end: {result.reason}", at(float(t[-1]))))
    return sorted(events)


def feasibility_design(
    scenario: Scenario, controller: Controller, controller_name: str, estimator_name: str
) -> NominalLoop | None:
    """The run's own loop as feasibility simulates it (:class:`~hil.control.feasibility.NominalLoop`):
    a copy of its controller and a builder of its estimator (none in open loop)."""
    if scenario.is_open_loop:
        return None
    bench = scenario.bench
    if isinstance(controller, FastSDRE | FrictionLQR):
        # A shallow copy: the design's matrices and gain tables are shared (one backward solve
        # serves both); plan() reassigns the per-move state, so the two plan independently.
        twin: Controller = copy.copy(controller)
    else:
        twin = build_controller(scenario, controller_name)
    estimator: Callable[[np.ndarray], Estimator] | None = None
    if estimator_name != "none":  # (none: the controller sees the true state)
        setup = estimator_setup(bench, None, 0.0)

        def estimator(x0: np.ndarray) -> Estimator:
            return ESTIMATORS.get(estimator_name)(dataclasses.replace(setup, x0=x0))

    name = f"{controller_name} + {estimator_name}"
    # (the bench without its records: who tested which unit does not change the design)
    inputs = (controller_name, estimator_name, horizon_for(scenario), bench.without_records())
    return NominalLoop(
        twin, bench.loop.dt, estimator, name, scan=not solves_each_period(controller_name), inputs=inputs
    )
