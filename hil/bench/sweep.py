"""Running a sweep: its points in chunks, in this process, a local pool or a Dask cluster.

Each chunk's rows are written, as the chunk finishes, to ``chunks/chunk-NNNNNNN.parquet`` in the
sweep folder (atomically: a chunk is on disk whole or not at all), so an interrupted sweep
keeps what finished and ``--resume`` runs only the rest. At the end the chunks are joined, in
point order, into ``results.parquet``. A point's result depends on nothing but the point (the
same seed, the same draws; virtual time), so every executor and worker count gives the same
rows.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from drivers.registry import Registry
from estimators.base import ESTIMATORS
from hil.bench.batch import simulate_batch
from hil.bench.runner import RunOptions, simulate_run
from hil.bench.signals import StopRunError, stop_on_signals
from hil.config import ConfigError
from hil.config.sweep import Point, Sweep
from hil.control import CONTROLLERS
from hil.data.files import write_json
from hil.data.trace import CsvSink, TraceBuffer

CHUNKS = "chunks"
RESULTS = "results.parquet"
#: Chunks per worker: enough to balance the load and to lose little to a killed worker, few
#: enough that scheduling stays well under 5 % of the work (a run takes 10 ms or more) and
#: that the batch path steps many runs together.
CHUNKS_PER_WORKER = 4
#: The most runs in a chunk (a batch's memory, and the work a killed worker loses).
MAX_CHUNK = 500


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
    return {"index": point.index, **params, "run_s": run_s, "error": None, **flatten(metrics)}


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
    points: list[Point], analysis: bool, keep: Path | None = None, batch: bool = True
) -> list[dict[str, Any]]:
    """A chunk of points, in a worker (a pool process or a Dask worker): on the batch path
    (:mod:`hil.bench.batch`) where it can, else one by one on the protocol loop."""
    if not batch:
        return [run_point(p, analysis, keep) for p in points]
    t0 = time.perf_counter()
    try:
        outcomes, _stats = simulate_batch(
            [p.scenario for p in points], [_options(p, analysis) for p in points]
        )
    except ConfigError:
        return [run_point(p, analysis, keep) for p in points]  # (each point's own error row)
    share = (time.perf_counter() - t0) / max(len(points), 1)  # a batched run's time is a share
    return [_row(p, m, trace, share, keep) for p, (m, trace) in zip(points, outcomes, strict=True)]


def done_indices(folder: Path) -> set[int]:
    """Indices of the points whose chunk is on disk."""
    done: set[int] = set()
    for path in sorted((folder / CHUNKS).glob("chunk-*.parquet")):
        done.update(pq.read_table(path, columns=["index"]).column("index").to_pylist())
    return done


def write_chunk(folder: Path, rows: list[dict[str, Any]]) -> None:
    """A finished chunk, whole or not at all."""
    target = folder / CHUNKS / f"chunk-{min(r['index'] for r in rows):07d}.parquet"
    tmp = target.with_suffix(".tmp")
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    tmp.replace(target)


def join_chunks(folder: Path) -> pa.Table | None:
    """Every chunk's rows, in point order, as ``results.parquet`` (``None``: no chunk yet)."""
    tables = [pq.read_table(p) for p in sorted((folder / CHUNKS).glob("chunk-*.parquet"))]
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
    the workers' time running points, and how many workers there were."""

    done: int
    skipped: int
    interrupted: bool
    wall_s: float
    worker_s: float
    workers: int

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
    interrupted = False
    with stop_on_signals():
        try:
            job = functools.partial(run_chunk, analysis=sweep.analysis, keep=keep, batch=batch)
            for rows in _results(chunks, job, workers, scheduler):
                write_chunk(folder, rows)
                finished += len(rows)
                worker_s += sum(float(r.get("run_s") or 0.0) for r in rows)
                if on_progress is not None:
                    on_progress(len(rows))
        except StopRunError:
            interrupted = True
    join_chunks(folder)
    return SweepRun(finished, len(done), interrupted, time.perf_counter() - t0, worker_s, slots)


def _results(
    chunks: list[list[Point]],
    job: Callable[[list[Point]], list[dict[str, Any]]],
    workers: int,
    scheduler: str | None,
) -> Iterator[list[dict[str, Any]]]:
    """Each chunk's rows as it finishes (in completion order)."""
    if not chunks:
        return
    if scheduler is not None:
        yield from _dask(chunks, job, scheduler)
    elif workers <= 1:
        for chunk in chunks:
            yield job(chunk)
    else:
        import multiprocessing

        # spawn: a fresh interpreter per worker (a forked copy of a process with threads, such
        # as a rerun or python-can one, is not safe).
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures: list[Future[list[dict[str, Any]]]] = [pool.submit(job, c) for c in chunks]
            try:
                for future in as_completed(futures):
                    yield future.result()
            finally:
                for future in futures:
                    future.cancel()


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
        return Client(scheduler, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--scheduler {scheduler}: cannot reach the Dask scheduler: {exc}") from None


def _dask(
    chunks: list[list[Point]], job: Callable[[list[Point]], list[dict[str, Any]]], scheduler: str
) -> Iterator[list[dict[str, Any]]]:
    """The chunks on a Dask cluster: a chunk whose worker dies is run again elsewhere (Dask's
    own rescheduling), so no run is lost."""
    from distributed import as_completed as dask_completed

    client = _client(scheduler)
    try:
        futures = [client.submit(job, c, pure=False, retries=2) for c in chunks]
        try:
            for future in dask_completed(futures):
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
