"""The run's trace: a chunked in-memory table the loop fills, and the sinks that drain it.

The loop writes one row per period into preallocated numpy chunks (a few array stores). A
full chunk becomes small writing tasks (a CSV slice, one rerun entity), and the loop runs them
*after* the period's command has been sent, only while the period has slack left
(:meth:`TraceBuffer.drain`): recording is never on the path from measurement to command and
never makes a tick late. In virtual time everything is written at once. A sink that fails is
reported and dropped; it never stops the actuator's safe stop.
"""

from __future__ import annotations

import functools
import io
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv

from hil.data.arrow import float_column

#: Columns of ``trace.csv``, SI units: ``t`` (s, the period's time on the control grid), true
#: state ``x, v, i`` (simulation only), the command ``u`` (V, held until the next row), the
#: move's ``target`` (m), the measured ``x_meas`` (m) and ``i_meas`` (A), the estimate ``x_hat,
#: v_hat, i_hat``; ``skipped``: periods the loop skipped before this one after a stall;
#: ``stale``: 1 where the period's sample was not used (stale, lost or rejected); ``wall_time``:
#: when the period's measurement was read (UNIX time, s).
TRACE_COLUMNS = (
    "t", "x", "v", "i", "u", "target", "x_meas", "i_meas", "x_hat", "v_hat", "i_hat",
    "skipped", "stale", "wall_time",
)  # fmt: skip
#: Extra per-period columns kept for metrics and the recording.
EXTRA_COLUMNS = ("jitter_us", "step_us", "estimator_us", "controller_us", "u_demand")
COLUMNS = TRACE_COLUMNS + EXTRA_COLUMNS
INDEX = {name: n for n, name in enumerate(COLUMNS)}


class TraceSink(Protocol):
    """Receives full chunks of rows, ``(rows, len(COLUMNS))`` arrays, in order."""

    def tasks(self, rows: np.ndarray) -> list[Callable[[], None]]:
        """The writing of ``rows``, cut into pieces of a few hundred microseconds each."""

    def close(self) -> None: ...


class TraceBuffer:
    """Rows of :data:`COLUMNS`; ``NaN`` marks a value the drive does not know.

    Parameters
    ----------
    chunk_rows : int
        Rows per chunk handed to the sinks.
    keep : bool
        Keep all rows in memory for metrics (the soak run turns it off).
    """

    def __init__(self, chunk_rows: int = 250, keep: bool = True) -> None:
        self.chunk_rows = chunk_rows
        self.keep = keep
        self.sinks: list[TraceSink] = []
        self.errors: list[str] = []
        self._chunks: list[np.ndarray] = []
        self._chunk = np.full((chunk_rows, len(COLUMNS)), np.nan)
        self._n = 0
        self.rows_written = 0
        self._pending: deque[tuple[TraceSink, Callable[[], None]]] = deque()
        self.max_backlog_chunks = 4
        self._tasks_per_chunk = 1
        self.forced_tasks = 0  # tasks run without slack because the backlog was too long

    @classmethod
    def from_table(cls, table: np.ndarray) -> TraceBuffer:
        """A finished trace holding ``table`` (rows of :data:`COLUMNS`), with no sinks."""
        trace = cls(chunk_rows=1)
        trace._chunks.append(table)
        trace.rows_written = len(table)
        return trace

    def append(self, row: tuple[float, ...]) -> bool:
        """Add a row of :data:`COLUMNS`; return True when a chunk is full and :meth:`flush` is due."""
        self._chunk[self._n] = row
        self._n += 1
        return self._n == self.chunk_rows

    def extend(self, table: np.ndarray, on_progress: Callable[[int], None] | None = None) -> None:
        """Append the rows of ``table`` (a run computed ahead, in virtual time), each full chunk
        handed to the sinks and written at once, as the loop writes its chunks in virtual time;
        ``on_progress``: called with the rows so far after each."""
        assert self._n == 0, "a table is appended at a chunk's start"
        for start in range(0, len(table), self.chunk_rows):
            rows = table[start : start + self.chunk_rows]
            self._chunk[: len(rows)] = rows
            self._n = len(rows)
            if self._n == self.chunk_rows:
                self.flush()
                if on_progress is not None:
                    on_progress(self.rows)
                self.drain()

    @property
    def rows(self) -> int:
        """Rows appended so far (flushed or not)."""
        return self.rows_written + self._n

    def flush(self) -> None:
        """Queue the filled rows' writing tasks and start a new chunk."""
        if self._n == 0:
            return
        rows = self._chunk[: self._n]
        queued = len(self._pending)
        for sink in self.sinks:
            try:
                self._pending.extend((sink, task) for task in sink.tasks(rows))
            except Exception as exc:
                self._fail(sink, exc)
        self._tasks_per_chunk = max(1, len(self._pending) - queued)
        self.rows_written += self._n
        if self.keep:
            self._chunks.append(rows)
        self._chunk = np.full((self.chunk_rows, len(COLUMNS)), np.nan)
        self._n = 0

    def drain(self, slack: Callable[[], float] | None = None, margin: float = 500e-6) -> None:
        """Run queued writing tasks while ``slack()`` (s to the next tick) exceeds ``margin``;
        all of them when ``slack`` is ``None``.

        If slack stays short (a loaded machine), work queues up; beyond ``max_backlog_chunks``
        chunks of it, one task a period runs anyway: the files on disk never fall more than
        that far behind, at the price of a late tick (counted as an overrun), and memory is
        bounded."""
        pending = self._pending
        if len(pending) > self.max_backlog_chunks * self._tasks_per_chunk:
            self.forced_tasks += 1
            self._run(*pending.popleft())
        while pending and (slack is None or slack() > margin):
            self._run(*pending.popleft())

    def _run(self, sink: TraceSink, task: Callable[[], None]) -> None:
        if sink not in self.sinks:
            return
        try:
            task()
        except Exception as exc:
            self._fail(sink, exc)

    def _fail(self, sink: TraceSink, exc: Exception) -> None:
        self.errors.append(f"{type(sink).__name__}: {exc}")
        if sink in self.sinks:
            self.sinks.remove(sink)

    def close(self) -> None:
        self.flush()
        self.drain()
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:
                self.errors.append(f"{type(sink).__name__}: {exc}")

    def table(self) -> np.ndarray:
        """All committed rows as one array (flushed ones and the open chunk)."""
        if len(self._chunks) == 1 and not self._n:
            return self._chunks[0]  # (a finished trace of one piece: no copy)
        parts = [*self._chunks, self._chunk[: self._n]]
        return np.vstack(parts) if parts else np.empty((0, len(COLUMNS)))

    def columns(self) -> dict[str, np.ndarray]:
        """All committed rows by column name (views into :meth:`table`)."""
        data = self.table()
        return {name: data[:, n] for n, name in enumerate(COLUMNS)}


class CsvSink:
    """Writes ``trace.csv`` as chunks arrive; every row on disk is complete.

    pyarrow formats the numbers (shortest round-trip form, NaN as an empty cell), about 5x
    faster than Python's ``repr`` per value.
    """

    def __init__(self, path: Path, rows_per_task: int = 125) -> None:
        self.path = path
        self.rows_per_task = rows_per_task  # 125 rows: about 0.5 ms of formatting
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._file.write((",".join(TRACE_COLUMNS) + "\n").encode())
        self._n = len(TRACE_COLUMNS)
        self._options = pa_csv.WriteOptions(include_header=False, quoting_style="none")
        self._complete = self._file.tell()  # bytes of whole rows on disk
        # arrow's first table and CSV write cost 1.4 ms more than the next (1.75 ms for 125
        # rows, against 0.35): paid here, not by a real-time loop's first chunk (an overrun).
        pa_csv.write_csv(self._table(np.full((1, self._n), np.nan)), io.BytesIO(), self._options)

    def tasks(self, rows: np.ndarray) -> list[Callable[[], None]]:
        n = self.rows_per_task
        return [functools.partial(self._write, rows[s : s + n]) for s in range(0, len(rows), n)]

    def _table(self, rows: np.ndarray) -> pa.Table:
        columns = [float_column(rows[:, n]) for n in range(self._n)]
        return pa.Table.from_arrays(columns, names=list(TRACE_COLUMNS))

    def _write(self, rows: np.ndarray) -> None:
        table = self._table(rows)
        try:
            pa_csv.write_csv(table, self._file, self._options)
            self._file.flush()
        except OSError:
            # A full filesystem: cut the file back to its last whole row (truncating needs no
            # space), so that a reader never meets half a row; the sink is then dropped.
            self._file.seek(self._complete)
            self._file.truncate()
            raise
        self._complete = self._file.tell()

    def close(self) -> None:
        try:
            self._file.close()
        except OSError:  # buffered bytes that no longer fit: keep the whole rows
            with open(self.path, "r+b") as f:
                f.truncate(self._complete)


def read_trace_csv(path: Path) -> dict[str, np.ndarray]:
    """Read a ``trace.csv`` back into columns (empty cells become NaN)."""
    from hil.data.readers.csv import read_csv

    return read_csv(path)
