"""Running a sweep: its points in chunks, in this process, a local pool or a Dask cluster.

Each chunk's rows are written, as the chunk finishes, to ``chunks/chunk-NNNNNNN.parquet`` in the
sweep folder (atomically: a chunk is on disk whole or not at all), so an interrupted sweep
keeps what finished and ``--resume`` runs only the rest. At the end the chunks are joined, in
point order, into ``results.parquet``. A point's result depends on nothing but the point (the
same seed, the same draws; virtual time), so every executor and worker count gives the same
rows.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from drivers.registry import Registry
from estimators.base import BATCH_ESTIMATORS, ESTIMATORS
from hil.bench.batch import refusal, simulate_batch
from hil.bench.runner import RunOptions, simulate_run
from hil.bench.signals import SignalGuard, StopRunError, stop_on_signals
from hil.config import ConfigError
from hil.config.sweep import Point, Sweep
from hil.control import CONTROLLERS
from hil.data.arrow import read_parquet, rows_table
from hil.data.files import write_json
from hil.data.trace import CsvSink, TraceBuffer
from hil.stop_signals import STOP_SIGNALS, held_back

CHUNKS = "chunks"
RESULTS = "results.parquet"
#: Chunks per worker: enough to balance the load and to lose little to a killed worker, few
#: enough that scheduling stays well under 5 % of the work (a run takes 10 ms or more) and
#: that the batch path steps many runs together.
CHUNKS_PER_WORKER = 4
#: The most runs in a chunk (a batch's memory, and the work a killed worker loses).
MAX_CHUNK = 500
#: How long a stopped sweep waits for its workers to hand back the runs they finished (s).
STOP_GRACE_S = 30.0
#: How long a Dask scheduler has to answer the client's handshake (s).
CONNECT_TIMEOUT_S = 10.0


class _WorkerStop:
    """A worker's stop request: set by a signal (a pool process, which the sweep's process
    signals on Ctrl-C) or by the sweep's Dask event (``event``)."""

    #: A plain flag, not an Event: set in a signal handler, where an Event's lock, held by the
    #: main thread when the handler landed (in another handler's set(), say, as a terminal's
    #: Ctrl-C and the parent's passed-on SIGINT come together), would never be released.
    requested = False
    in_job = False
    event: str | None = None

    @classmethod
    def handler(cls, signum: int, frame: object) -> None:
        cls.interrupt(signal.Signals(signum).name)

    @classmethod
    def interrupt(cls, name: str = "SIGINT") -> None:
        first = not cls.requested
        cls.requested = True
        # Cut the run short (it is not kept: see _rows_until_stopped), once: a second signal
        # must not land in the handing back of the runs that finished.
        if cls.in_job and first:
            raise StopRunError(name)

    @classmethod
    def is_set(cls) -> bool:
        if cls.requested:
            return True
        if cls.event is not None:
            from distributed import Event

            if Event(cls.event).is_set():
                cls.requested = True
                return True
        return False


def _pool_worker_start() -> None:
    """A pool process: SIGINT and SIGTERM ask it to stop, and hand back what it finished
    (one that came while it started, held back until now, too)."""
    for s in STOP_SIGNALS:
        signal.signal(s, _WorkerStop.handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # (started under held_back)


def _rows_until_stopped(points: list[Point], one: Callable[[Point], dict[str, Any]]) -> list[dict[str, Any]]:
    """Each point's row until a stop is requested; a run the stop cut short is not kept."""
    rows: list[dict[str, Any]] = []
    for point in points:
        if _WorkerStop.is_set():
            break
        try:
            row = one(point)
        except StopRunError:
            break
        if _WorkerStop.requested:
            break  # the loop may have ended early on it: not a finished run
        rows.append(row)
    return rows


def check_names(sweep: Sweep) -> None:
    """Every point's controller and estimator is a registered one.

    Raises
    ------
    ConfigError
        One line naming the sweep file.
    """
    for kind, registry, attribute in (
        ("controller", CONTROLLERS, "controller"),
        ("estimator", ESTIMATORS, "estimator"),
    ):
        reg: Registry[Any] = registry
        for name in sorted({getattr(p, attribute) for p in sweep.points}):
            if name not in reg:
                raise ConfigError(f"{sweep.source}: {kind}: {name!r} is not one of {', '.join(reg.names())}")


def flatten(metrics: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The scalar figures of ``metrics.json`` as columns (``loop.overruns``); lists are left out
    (per-move figures, faults, criteria), except the criteria's verdicts."""
    row: dict[str, Any] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            row.update(flatten(value, f"{name}."))
        elif isinstance(value, bool | int | float | str) or value is None:
            row[name] = value
    if not prefix:
        for criterion in metrics.get("criteria", []):
            row[f"criteria.{criterion['criterion']}"] = criterion["passed"]
    return row


def _options(point: Point, analysis: bool) -> RunOptions:
    return RunOptions(controller=point.controller, estimator=point.estimator, analysis=analysis, record=False)


def _row(
    point: Point, metrics: dict[str, Any], trace: TraceBuffer, run_s: float, keep: Path | None
) -> dict[str, Any]:
    """A point's row: its axis values (``param.KEY``), how long it took, its metrics; with
    ``keep``, its ``trace.csv`` and ``metrics.json`` in ``keep/NNNNNNN/`` too."""
    if keep is not None:
        folder = keep / f"{point.index:07d}"
        folder.mkdir(parents=True, exist_ok=True)
        csv = CsvSink(folder / "trace.csv", rows_per_task=max(trace.rows, 1))
        for task in csv.tasks(trace.table()):
            task()
        csv.close()
        write_json(folder / "metrics.json", {"point": point.values, **metrics})
    params = {f"param.{k}": v for k, v in point.values.items()}
    # The run's own arrival measurement (the implicit one, or final_error_max), for the plots.
    arrival = next((x for x in metrics.get("measurements", []) if x.get("signal") == "error"), None)
    judged = {"arrival_error_m": arrival["value"], "arrival_limit_m": arrival["high"]} if arrival else {}
    return {"index": point.index, **params, "run_s": run_s, "error": None, **flatten(metrics), **judged}


def run_point(point: Point, analysis: bool, keep: Path | None = None) -> dict[str, Any]:
    """One point, run on the protocol loop: its row (see :func:`_row`)."""
    t0 = time.perf_counter()
    try:
        metrics, trace = simulate_run(point.scenario, _options(point, analysis))
    except ConfigError as exc:
        params = {f"param.{k}": v for k, v in point.values.items()}
        return {
            "index": point.index,
            **params,
            "error": str(exc),
            "passed": False,
            "run_s": time.perf_counter() - t0,
        }
    # run_s: assembly, loop and metrics, the worker's time
    return _row(point, metrics, trace, time.perf_counter() - t0, keep)


def run_chunk(
    points: list[Point],
    analysis: bool,
    keep: Path | None = None,
    batch: bool = True,
    stop_event: str | None = None,
) -> list[dict[str, Any]]:
    """A chunk of points, in a worker (a pool process or a Dask worker): on the batch path
    (:mod:`hil.bench.batch`) where it can, else one by one on the protocol loop.

    A stop request (a signal; on Dask, the event named ``stop_event``) ends it early with the
    rows of the runs that finished: fewer rows than points.
    """
    _WorkerStop.event = stop_event
    _WorkerStop.in_job = True
    try:
        one = functools.partial(run_point, analysis=analysis, keep=keep)
        if not batch or _WorkerStop.is_set():
            return _rows_until_stopped(points, one)
        # The runs the batch path refuses go one by one, so that a stop keeps those finished.
        alone = [p for p in points if refusal(p.scenario, _options(p, analysis)) is not None]
        together = [p for p in points if p not in alone]
        rows = _rows_until_stopped(alone, one)
        if not together or _WorkerStop.is_set():
            return rows
        t0 = time.perf_counter()
        try:
            outcomes, _stats = simulate_batch(
                [p.scenario for p in together], [_options(p, analysis) for p in together]
            )
        except ConfigError:
            return rows + _rows_until_stopped(together, one)  # (each point's own error row)
        except StopRunError:
            return rows  # the batch's runs finish together: none had
        if _WorkerStop.requested:
            return rows  # a run of the batch may have been cut short
        share = (time.perf_counter() - t0) / max(len(together), 1)  # a batched run's time is a share
        return rows + [
            _row(p, m, trace, share, keep) for p, (m, trace) in zip(together, outcomes, strict=True)
        ]
    finally:
        _WorkerStop.in_job = False


def done_indices(folder: Path) -> set[int]:
    """Indices of the points whose chunk is on disk."""
    done: set[int] = set()
    for path in sorted((folder / CHUNKS).glob("chunk-*.parquet")):
        done.update(read_parquet(path, columns=["index"]).column("index").to_pylist())
    return done


def write_chunk(folder: Path, rows: list[dict[str, Any]]) -> None:
    """A finished chunk, whole or not at all."""
    target = folder / CHUNKS / f"chunk-{min(r['index'] for r in rows):07d}.parquet"
    tmp = target.with_suffix(".tmp")
    pq.write_table(rows_table(rows), tmp)  # (pa.Table.from_pylist's, without pandas)
    tmp.replace(target)


def join_chunks(folder: Path) -> pa.Table | None:
    """Every chunk's rows, in point order, as ``results.parquet`` (``None``: no chunk yet)."""
    tables = [read_parquet(p) for p in sorted((folder / CHUNKS).glob("chunk-*.parquet"))]
    if not tables:
        return None
    table = pa.concat_tables(tables, promote_options="default").sort_by("index")
    tmp = folder / (RESULTS + ".tmp")
    pq.write_table(table, tmp)
    tmp.replace(folder / RESULTS)
    return table


@dataclass
class SweepRun:
    """How a sweep went: runs done now and before, whether it was interrupted, its wall time,
    the workers' time running points, how many workers there were, and a signal that came
    once every run had finished (while the results were joined: acted on after)."""

    done: int
    skipped: int
    interrupted: bool
    wall_s: float
    worker_s: float
    workers: int
    late_signal: str | None = None

    @property
    def busy_fraction(self) -> float | None:
        """The share of the workers' time spent running points (the rest: start-up, scheduling)."""
        return self.worker_s / (self.wall_s * self.workers) if self.wall_s else None


def chunks_of(points: list[Point], workers: int) -> list[list[Point]]:
    """Contiguous chunks, about :data:`CHUNKS_PER_WORKER` per worker."""
    size = min(MAX_CHUNK, max(1, math.ceil(len(points) / (max(workers, 1) * CHUNKS_PER_WORKER))))
    return [points[k : k + size] for k in range(0, len(points), size)]


def execute(
    sweep: Sweep,
    folder: Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    resume: bool = False,
    keep: Path | None = None,
    batch: bool = True,
    on_progress: Callable[[int], None] | None = None,
) -> SweepRun:
    """Run the points not yet on disk (all of them unless ``resume``) and join the results.

    ``workers`` processes of a local pool (1: this process), or the Dask cluster at
    ``scheduler``; in each, a chunk's simulated runs on the batch path unless ``batch`` is
    false. SIGINT and SIGTERM stop it: the finished chunks stay and are joined.

    Raises
    ------
    ConfigError
        The cluster cannot be reached.
    """
    (folder / CHUNKS).mkdir(parents=True, exist_ok=True)
    done = done_indices(folder) if resume else set()
    todo = [p for p in sweep.points if p.index not in done]
    slots = workers if scheduler is None else cluster_workers(scheduler)
    chunks = chunks_of(todo, slots)
    t0 = time.perf_counter()
    finished = 0
    worker_s = 0.0
    with stop_on_signals() as guard:
        guard.poll()  # a signal is recorded; the executor stops its workers and hands back their runs
        try:
            job = functools.partial(run_chunk, analysis=sweep.analysis, keep=keep, batch=batch)
            for rows in _results(chunks, job, workers, scheduler, guard):
                if rows:
                    write_chunk(folder, rows)
                finished += len(rows)
                worker_s += sum(float(r.get("run_s") or 0.0) for r in rows)
                if on_progress is not None:
                    on_progress(len(rows))
        except StopRunError:
            guard.requested = guard.requested or "SIGINT"
        guard.defer()
        join_chunks(folder)
    interrupted = guard.requested is not None
    wall_s = time.perf_counter() - t0
    return SweepRun(finished, len(done), interrupted, wall_s, worker_s, slots, guard.late)


def _results(
    chunks: list[list[Point]],
    job: Callable[..., list[dict[str, Any]]],
    workers: int,
    scheduler: str | None,
    guard: SignalGuard,
) -> Iterator[list[dict[str, Any]]]:
    """Each chunk's rows as it finishes (in completion order). After a signal (``guard``), the
    rows each chunk finished before its worker stopped, then nothing more."""
    if not chunks:
        return
    if scheduler is not None:
        yield from _dask(chunks, job, scheduler, guard)
    elif workers <= 1:
        # This process runs the points: a signal cuts its run short, as a pool worker's.
        _WorkerStop.requested = False
        guard.on_request = _WorkerStop.interrupt
        for chunk in chunks:
            if guard.requested:
                return
            yield job(chunk)
    else:
        yield from _pool(chunks, job, workers, guard)


#: A local pool started ahead of its sweep (:func:`warm_pool`), and its size.
_WARM: tuple[ProcessPoolExecutor, int] | None = None


def warm_pool(workers: int) -> None:
    """Start the local pool of ``workers`` processes now, while the sweep file is still being
    read: each worker imports the batch path (0.6 s, more on a busy machine) meanwhile instead
    of after its first chunk is handed out. The sweep's :func:`execute` takes it over; unused,
    it ends with this process."""
    global _WARM
    if workers > 1 and _WARM is None:
        pool = _new_pool(workers)
        _WARM = (pool, workers)
        with held_back():
            for _ in range(workers):  # (one task a process: each spawns one)
                pool.submit(_warm_up)


def _warm_up() -> None:
    """A worker's share of the start-up: the batch path and every registered batch form, and a
    20 ms run on it, which loads numba's kernels from its cache (0.2 s of a first chunk)."""
    from hil.config import load_scenario
    from hil.config.bench import builtin_bench
    from hil.control import BATCH_CONTROLLERS

    BATCH_CONTROLLERS.names()  # (imports the controllers)
    BATCH_ESTIMATORS.names()
    short = dataclasses.replace(load_scenario("paper-tf2", builtin_bench()), duration=0.02)
    options = RunOptions(controller="fast-sdre", estimator="kf", analysis=False, record=False)
    simulate_batch([short], [options])


def _new_pool(workers: int) -> ProcessPoolExecutor:
    import multiprocessing

    # spawn: a fresh interpreter per worker (a forked copy of a process with threads, such
    # as a rerun or python-can one, is not safe).
    return ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=_pool_worker_start
    )


def _pool(
    chunks: list[list[Point]], job: Callable[..., list[dict[str, Any]]], workers: int, guard: SignalGuard
) -> Iterator[list[dict[str, Any]]]:
    """The chunks on a local pool (the warm one if it has ``workers``). A signal is passed on
    to every worker, which then hands back the runs it finished and takes no more."""
    from concurrent.futures.process import BrokenProcessPool

    global _WARM
    warm, _WARM = _WARM, None
    if warm is not None and warm[1] == workers:
        pool = warm[0]
    else:
        if warm is not None:  # (a warm pool of another size: the workers were capped since)
            warm[0].shutdown(wait=False, cancel_futures=True)
        pool = _new_pool(workers)
    processes = pool._processes  # the workers' PIDs, to pass a signal on to

    def stop() -> None:  # in the signal handler: no locks, only signals
        for process in list(processes.values()):
            if process.pid is not None:
                with contextlib.suppress(OSError):  # (it has just exited)
                    os.kill(process.pid, signal.SIGINT)

    guard.on_request = stop
    try:
        with held_back():  # (workers not started yet start now)
            futures: list[Future[list[dict[str, Any]]]] = [pool.submit(job, c) for c in chunks]

        def first_done(pending: set[Any], timeout: float) -> set[Any]:
            return futures_wait(pending, timeout, return_when=FIRST_COMPLETED).done

        # A signal during the submission found no worker to pass itself on to: pass it now.
        for future in _as_finished(futures, first_done, guard, on_stop=stop if guard.requested else None):
            try:
                yield future.result()
            except BrokenProcessPool:
                if guard.requested:
                    return
                raise
    finally:
        pool.shutdown(wait=guard.requested is None, cancel_futures=True)


def _as_finished(
    futures: list[Any],
    first_done: Callable[[set[Any], float], set[Any]],
    guard: SignalGuard,
    on_stop: Callable[[], Any] | None,
) -> Iterator[Any]:
    """The futures (a pool's or Dask's) as they finish. Once a signal is recorded (``guard``),
    ``on_stop`` is called and the workers have :data:`STOP_GRACE_S` to hand back their runs."""
    pending = set(futures)
    deadline: float | None = None
    while pending:
        if guard.requested and deadline is None:
            if on_stop is not None:
                on_stop()
            deadline = time.monotonic() + STOP_GRACE_S
        left = 0.2 if deadline is None else deadline - time.monotonic()
        if left <= 0:
            return
        for future in first_done(pending, min(left, 0.2)):
            pending.discard(future)
            yield future


def cluster_workers(scheduler: str) -> int:
    """The number of workers of the Dask cluster at ``scheduler`` (at least 1).

    Raises
    ------
    ConfigError
        Nothing answers there.
    """
    client = _client(scheduler)
    try:
        return max(1, len(client.scheduler_info()["workers"]))
    finally:
        client.close()


def _client(scheduler: str) -> Any:
    import socket
    from urllib.parse import urlsplit

    from distributed import Client

    try:
        address = urlsplit(scheduler if "://" in scheduler else f"tcp://{scheduler}")
        # A quick look first: Client() waits its whole timeout for an address with nothing on it.
        socket.create_connection((address.hostname or "127.0.0.1", address.port or 8786), timeout=3).close()
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--scheduler {scheduler}: cannot reach the Dask scheduler: {exc}") from None
    # Something answers, but it may not speak Dask (an HTTP server keeps the handshake waiting
    # past Client's own timeout): the client is made in a thread, with a deadline of our own.
    made: list[Any] = []
    failed: list[BaseException] = []

    def connect() -> None:
        try:
            made.append(Client(scheduler, timeout=CONNECT_TIMEOUT_S))
        except BaseException as exc:  # handed to the caller
            failed.append(exc)

    thread = threading.Thread(target=connect, name="dask-connect", daemon=True)
    thread.start()
    thread.join(CONNECT_TIMEOUT_S + 2.0)
    if made:
        return made[0]
    why = f"{failed[0]}" if failed else f"no Dask handshake within {CONNECT_TIMEOUT_S:g} s"
    raise ConfigError(f"--scheduler {scheduler}: not a Dask scheduler ({why})")


def _dask(
    chunks: list[list[Point]],
    job: Callable[..., list[dict[str, Any]]],
    scheduler: str,
    guard: SignalGuard,
) -> Iterator[list[dict[str, Any]]]:
    """The chunks on a Dask cluster: a chunk whose worker dies is run again elsewhere (Dask's
    own rescheduling), so no run is lost. A signal sets the sweep's Dask event: each worker
    hands back the runs it finished, and chunks not started return none."""
    import uuid

    from distributed import Event, wait

    client = _client(scheduler)
    name = f"hil-sweep-stop-{uuid.uuid4().hex}"
    stop = Event(name, client=client)
    try:
        futures = [client.submit(job, c, stop_event=name, pure=False, retries=2) for c in chunks]

        def first_done(pending: set[Any], timeout: float) -> set[Any]:
            try:
                return set(wait(list(pending), timeout=timeout, return_when="FIRST_COMPLETED").done)
            except TimeoutError:
                return set()

        try:
            # The event is set here, not in the signal handler: the client's calls take locks.
            for future in _as_finished(futures, first_done, guard, on_stop=stop.set):
                yield future.result()
        finally:
            client.cancel(futures)
    finally:
        client.close()


def map_bounds(sweep: Sweep) -> dict[float, float | None]:
    """The physical bound (s) of the first move at each supply voltage of the sweep (for the
    feasibility map), on the first point with that supply."""
    from hil.control.feasibility import bound_of

    bounds: dict[float, float | None] = {}
    for point in sweep.points:
        bench, scenario = point.scenario.bench, point.scenario
        supply = bench.limits.supply_voltage
        if supply in bounds or not scenario.moves:
            continue
        move = scenario.moves[0]
        bound = bound_of(
            bench.plant, bench.limits, scenario.initial_state, move.target, bench.loop.dt, bench.substeps
        )
        bounds[supply] = bound.time_s if bound is not None else None
    return bounds
