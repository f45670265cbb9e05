"""Assemble a bench from its configuration, run a scenario and write the run folder."""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from drivers.base import Drive, Measurement, TrueStateSource
from drivers.can_drive import CanDrive
from drivers.can_protocol import bus_load, parse_bus_spec
from drivers.emulator import DriveEmulator
from drivers.simulated import SimulatedDrive
from estimators.base import Estimator
from estimators.kalman import LinearKF, NonlinearUKF, TrueState
from hil.clock import Clock, RealTimeClock, VirtualClock
from hil.config import Bench, ConfigError, Scenario
from hil.controllers import Controller, FastSDRE, OpenLoop, actuator_sdc, make_controller
from hil.criteria import evaluate_criteria
from hil.faults import FaultInjector, FaultyController, FaultyDrive, FaultyEstimator
from hil.loop import LoopResult, StopRunError, run_loop
from hil.metrics import compute_metrics
from hil.recording import RerunSink, open_recording
from hil.safety import Supervisor
from hil.trace import CsvSink, TraceBuffer, TraceSink


@dataclass
class RunOptions:
    """What ``hil run`` was asked for."""

    controller: str = "fast-sdre"
    estimator: str = "kf"
    realtime: bool = False
    out: Path | None = None
    drive: str = "sim"
    bus: str | None = None
    rrd: Path | None = None  # default: run.rrd in the run folder
    spawn: bool = False
    connect: str | None = None
    record: bool = True


@dataclass
class RunOutcome:
    out: Path
    metrics: dict[str, Any]
    result: LoopResult


def make_estimator(name: str, bench: Bench, drive: Drive, x0_measured: float) -> Estimator:
    """Build an estimator; its initial state from ``bench.toml`` or the first measurement."""
    e = bench.estimator
    x0 = np.array(e.initial_state if e.initial_state is not None else (x0_measured, 0.0, 0.0))
    s = bench.sensor
    r = e.measurement_noise or max(s.noise_std**2 + s.resolution**2 / 12.0, 1e-14)
    dt = bench.loop.dt
    if name == "kf":
        return LinearKF(bench.plant, dt, x0, e.P0, e.process_noise, r)
    if name == "ukf":
        return NonlinearUKF(bench.plant, bench.limits, dt, x0, e.P0, e.process_noise, r, bench.substeps)
    if name == "none":
        if not isinstance(drive, TrueStateSource):
            raise ConfigError(f"--estimator none needs a simulated drive, not {drive.name!r}")
        return TrueState(drive)
    raise ConfigError(f"unknown estimator {name!r}")


def horizon_for(scenario: Scenario) -> float:
    return max((m.tf for m in scenario.moves), default=1.0)


def build_controller(scenario: Scenario, name: str) -> Controller:
    bench = scenario.bench
    if scenario.is_open_loop:
        return OpenLoop(scenario.open_loop)
    return make_controller(
        name, bench.plant, bench.controller, bench.loop.dt, horizon_for(scenario), bench.limits.supply_voltage
    )


def new_run_dir(root: Path, scenario: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for n in range(1000):
        path = root / (f"{stamp}-{scenario}" + (f"-{n}" if n else ""))
        if not path.exists():
            return path
    raise ConfigError(f"{root}: cannot make a new run folder")


class SignalGuard:
    """SIGTERM and SIGINT raise :class:`StopRunError` until :meth:`defer`; after it they are
    ignored, so that the safe stop and the outputs of an ended run are finished whole."""

    def __init__(self) -> None:
        self.deferred = False

    def defer(self) -> None:
        self.deferred = True

    def handler(self, signum: int, frame: object) -> None:
        if not self.deferred:
            raise StopRunError(signal.Signals(signum).name)


@contextmanager
def stop_on_signals() -> Iterator[SignalGuard]:
    """SIGTERM (and SIGINT) end the run through the loop's safe stop, not mid-step."""
    guard = SignalGuard()
    previous = {s: signal.signal(s, guard.handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield guard
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_scenario(
    scenario: Scenario,
    options: RunOptions,
    *,
    extra_sinks: list[TraceSink] | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> RunOutcome:
    """Run one scenario and write ``trace.csv`` and ``metrics.json`` (and ``can.asc``)."""
    bench = scenario.bench
    dt = bench.loop.dt
    if options.estimator == "none" and options.drive != "sim":
        raise ConfigError(
            f"--estimator none needs the simulated drive (the true state), not --drive {options.drive}"
        )
    out = options.out or new_run_dir(Path("runs"), scenario.name)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot create the run folder: {exc}") from None
    # A CAN drive runs on its own (real) time: so must the loop.
    realtime = options.realtime or options.drive == "can"
    clock: Clock = RealTimeClock(dt, bench.loop.spin_s) if realtime else VirtualClock(dt)
    with stop_on_signals() as signals:
        with threadpool_limits(limits=1), _drive(scenario, options, clock, out) as (drive, plant):
            truth = drive if isinstance(drive, TrueStateSource) else None
            controller: Controller = build_controller(scenario, options.controller)
            design = _feasibility_design(scenario, controller)
            try:
                injector = FaultInjector(scenario.faults, plant, seed=bench.sensor.seed + 1)
            except ValueError as exc:
                raise ConfigError(f"{scenario.name}: {exc}") from None
            loop_drive: Drive = FaultyDrive(drive, injector, clock.now) if scenario.faults else drive
            if scenario.faults:
                controller = FaultyController(controller, injector)  # type: ignore[assignment]

            def estimator_for(m: Measurement) -> Estimator:
                est = make_estimator(options.estimator, bench, drive, m.position)
                return FaultyEstimator(est, injector) if scenario.faults else est  # type: ignore[return-value]

            supervisor = Supervisor(bench.safety, bench.plant, bench.limits, dt)
            # Virtual time has no deadline: bigger chunks halve the CSV formatting cost per row.
            rows = 250 if realtime else 1000
            trace = TraceBuffer(chunk_rows=rows)
            trace.sinks.append(CsvSink(out / "trace.csv", rows_per_task=rows // 2 if realtime else rows))
            rrd = None
            if options.record:
                rrd = options.rrd or out / "run.rrd"
                rec = open_recording(scenario.name, rrd, options.spawn, options.connect)
                trace.sinks.append(RerunSink(rec))
            trace.sinks.extend(extra_sinks or [])
            result = run_loop(
                scenario,
                loop_drive,
                estimator_for,
                controller,
                clock,
                trace,
                supervisor,
                truth=truth,
                on_progress=on_progress,
                on_stop=signals.defer,  # from the safe stop on, a signal must not cut it short
            )
        metrics = compute_metrics(
            scenario, controller.name, options.estimator, drive.name, trace, result, design
        )
        metrics["safety"] = {
            "events": [dataclasses.asdict(e) for e in supervisor.events],
            "rejected_samples": supervisor.rejected_samples,
            "stale_samples": supervisor.stale_samples,
            "envelope_clamps": supervisor.envelope_clamps,
            "injected": [{"t": t, "kind": kind, "edge": edge} for t, kind, edge in injector.log],
        }
        metrics["criteria"] = evaluate_criteria(scenario, trace, result, supervisor, injector, bool(truth))
        metrics["passed"] = all(c["passed"] for c in metrics["criteria"])
        if isinstance(drive, CanDrive):
            metrics["can"] = {**drive.can_metrics(), "bus_load": bus_load(drive.config, bench.loop.rate_hz)}
        metrics["notes"] = list(scenario.notes)
        metrics["recording"] = str(rrd) if rrd is not None else None
        write_json(out / "metrics.json", metrics)
    return RunOutcome(out, metrics, result)


@contextmanager
def _drive(
    scenario: Scenario, options: RunOptions, clock: Clock, out: Path
) -> Iterator[tuple[Drive, SimulatedDrive | None]]:
    """The run's drive and, where the bench has it, the simulated plant behind it (for plant
    faults): the simulated drive itself, or for ``--drive can`` on a ``virtual`` bus the
    emulator that runs in a thread of this process."""
    bench = scenario.bench
    if options.drive == "sim":
        sim = SimulatedDrive(
            bench.plant,
            bench.limits,
            bench.sensor,
            bench.loop.dt,
            clock.now,
            scenario.initial_state,
            bench.substeps,
        )
        yield sim, sim
        return
    config = bench.can.with_bus(options.bus)
    try:
        interface, _ = parse_bus_spec(config.bus)
    except ValueError as exc:
        raise ConfigError(f"--bus: {exc}") from None
    stop = threading.Event()
    thread = None
    plant = None
    if interface == "virtual":
        emulator = DriveEmulator(
            bench.plant, bench.limits, bench.sensor, config, scenario.initial_state, bench.substeps
        )
        plant = emulator.drive
        ready = threading.Event()
        thread = threading.Thread(
            target=emulator.serve, args=(stop, None, ready.set), name="drive-emulator", daemon=True
        )
        thread.start()
        ready.wait(5.0)
    try:
        yield CanDrive(config, clock.now, out / "can.asc"), plant
    finally:
        stop.set()
        if thread is not None:
            thread.join(5.0)


def _feasibility_design(scenario: Scenario, controller: Controller) -> FastSDRE | None:
    """The fast-SDRE design used for feasibility (shares tables with the run's, if it is one)."""
    if scenario.is_open_loop:
        return None
    bench = scenario.bench
    if isinstance(controller, FastSDRE):
        design = FastSDRE(controller.sdc, controller.weights, controller.dt, controller.horizon)
        design._tables = controller._tables  # one backward solve serves both
        return design
    sdc = actuator_sdc(bench.plant, bench.controller.sdc_v_min)
    return FastSDRE(sdc, bench.controller.weights, bench.loop.dt, horizon_for(scenario))


def _clean(value: Any) -> Any:
    """JSON has no NaN: write ``null`` for a value that is not a number."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write atomically: a reader never sees half a file."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_clean(data), indent=2) + "\n")
    tmp.replace(path)
