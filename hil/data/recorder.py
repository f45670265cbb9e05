"""A run's rerun recording, written by a process of its own.

rerun's SDK costs a run about 0.6 s to import (it brings pyarrow, and pyarrow pandas) and 0.2
ms a ``send_columns`` call, twelve calls a chunk of rows. In the control process both come out
of what the user waits for and out of the loop's slack; in a process of its own (started when
the run starts, importing while the run sets up, or in virtual time while the loop runs on the
other core) they cost the loop a pickled chunk on a pipe. A real-time run waits until the
recording is open (:meth:`Recorder.wait_ready`). The recording is the same
(:mod:`hil.data.recording` writes it, in the child): the parent's :class:`Recorder` sends it
what to log, in order, and :meth:`Recorder.finish` waits until the file is complete. The run
waits for the child, so the child's own costs are cut too: it runs without pandas (which
pyarrow would import, 0.3 s, the first time rerun encodes a list) and leaves without the
interpreter's teardown (0.15 s).

The child runs in a session of its own, so a Ctrl-C to the run does not cut its file short; it
ends when its input does (the run closing it, or the run's process gone), after it has written
everything it was sent.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import io
import os
import pickle
import queue
import select
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, cast

import numpy as np

NO_DISPLAY = "no display for the native rerun viewer (DISPLAY and WAYLAND_DISPLAY unset)"


def has_display() -> bool:
    """Can a native viewer window open here? (Linux needs X11 or Wayland; others have one.)"""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


#: URL schemes rerun's gRPC sink accepts.
VIEWER_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def check_viewer_url(url: str) -> None:
    """A viewer URL rerun can stream to, else a :class:`ConfigError` (before anything starts)."""
    from urllib.parse import urlsplit

    from hil.config.toml import ConfigError

    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018 - raises ValueError for a bad port
    except ValueError as exc:
        raise ConfigError(f"--connect {url}: {exc}") from None
    if not url.startswith(VIEWER_SCHEMES) or not parts.hostname:
        raise ConfigError(f"--connect {url}: not a viewer URL (rerun+http://HOST:PORT/proxy)")
    import socket

    # rerun itself retries a viewer that is not there for the whole run, printing warnings.
    port = parts.port or (443 if url.startswith("rerun+https") else 80)
    try:
        socket.create_connection((parts.hostname, port), timeout=2).close()
    except OSError as exc:
        raise ConfigError(f"--connect {url}: no viewer answers at {parts.hostname}:{port} ({exc})") from None


def _start() -> tuple[subprocess.Popen[bytes], BinaryIO]:
    """A recording process, waiting for what to record, and the file its stderr goes to."""
    # (a file, not a pipe: rerun's warnings never fill it; closed in Recorder.finish)
    said = tempfile.TemporaryFile()  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, *(["-P"] if sys.flags.safe_path else []), "-m", "hil.data.recorder"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,  # (one line: "ready", :meth:`Recorder.wait_ready`)
        stderr=said,
        start_new_session=True,  # (a Ctrl-C to the run reaches the run, which finishes this)
    )
    return proc, said


#: What the recording process says on stdout once its recording is open.
READY = b"ready\n"
#: A recording process started ahead of its run (:func:`prestart`).
_STARTED: tuple[subprocess.Popen[bytes], BinaryIO] | None = None


def prestart() -> None:
    """Start the next :class:`Recorder`'s process now, so that it imports rerun while the run
    is still being set up (``hil run`` starts it before its own imports:
    :data:`hil.cli.options.COMMAND_HELPERS`); unused, it ends with this process."""
    global _STARTED
    if _STARTED is None:
        _STARTED = _start()


class RecordingError(RuntimeError):
    """The recording process failed (one line: why); the run's other files are kept."""


class Recorder:
    """The parent's side: a :class:`~hil.data.trace.TraceSink` of the run's rows, and the
    recording's other series and events, sent to the recording process in order.

    Parameters
    ----------
    name : str
        The recording's name (the scenario's).
    rrd : Path or None
        The file to write.
    spawn : bool
        Also stream to a native viewer it starts.
    connect : str or None
        Also stream to the viewer at this URL (checked first: :func:`check_viewer_url`).
    """

    def __init__(self, name: str, rrd: Path | None, spawn: bool = False, connect: str | None = None) -> None:
        global _STARTED
        self._proc, self._said = _STARTED or _start()
        _STARTED = None
        self._queue: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
        self._lost: str | None = None
        self._closed = False
        self._ready = False
        self._writer = threading.Thread(target=self._write, name="recorder", daemon=True)
        self._writer.start()
        self._send("open", name, None if rrd is None else str(rrd), spawn, connect)

    def wait_ready(self, timeout: float) -> bool:
        """Wait, at most ``timeout`` (s), until the recording process has imported rerun and
        opened the recording (:func:`serve`); False if it did not say so in time.

        A real-time run starts its loop only after this: beside the loop's first periods,
        rerun's import and the recording's layout (0.3-0.5 s and 0.25 s of CPU, the layout's
        ``rrb.Blueprint`` built in Python) made 2-23 ms stalls, most runs one at the first
        chunk."""
        stdout = self._proc.stdout
        if stdout is None or self._ready:
            return self._ready
        try:
            if select.select([stdout], [], [], timeout)[0]:  # (EOF too: a process that ended)
                self._ready = stdout.readline() == READY
        except (OSError, ValueError):  # (no select on a pipe here: the run starts all the same)
            pass
        return self._ready

    def _send(self, *message: Any) -> None:
        if self._lost is None:  # (a recorder that is gone is not sent a run's worth of rows)
            self._queue.put(message)

    def _write(self) -> None:
        # A thread of its own: a pipe that is full (the child still importing) blocks here, in
        # the write, with the GIL released, never in the loop.
        stdin = self._proc.stdin
        assert stdin is not None
        try:
            while (message := self._queue.get()) is not None:
                pickle.dump(message, stdin, protocol=pickle.HIGHEST_PROTOCOL)
                stdin.flush()  # (not left in the pipe's buffer: "open" fits in it, and waited there)
            stdin.close()
        except (OSError, ValueError) as exc:  # the child is gone: what it said is its reason
            self._lost = str(exc)

    def tasks(self, rows: np.ndarray) -> list[Callable[[], None]]:
        # (rows is a full chunk the trace keeps and never writes again: no copy)
        return [lambda: self._send("rows", rows)]

    def series(self, entity: str, t: np.ndarray, values: np.ndarray) -> None:
        """One more scalar series (``/optimal/x``) on the ``time`` timeline."""
        self._send("series", entity, np.asarray(t), np.asarray(values))

    def events(self, events: list[tuple[float, str, str, float]]) -> None:
        """The run's events (:func:`hil.data.recording.log_events`); they end the recording."""
        self._send("events", events)

    def close(self) -> None:
        """The trace's end (a sink's close): the stream stays open for the events and the
        optimum; :meth:`finish` ends it."""

    def finish(self, timeout: float = 120.0) -> None:
        """End the recording and wait until it is complete on disk (again: nothing).

        Raises
        ------
        RecordingError
            The recording process failed or did not finish within ``timeout`` (s).
        """
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)  # (the writer's end)
        self._writer.join(timeout)
        try:
            self._proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
            raise RecordingError(f"the recording process did not finish within {timeout:g} s") from None
        if self._proc.stdout is not None:
            self._proc.stdout.close()
        self._said.seek(0)
        said = self._said.read().decode(errors="replace").strip()
        self._said.close()
        if self._proc.returncode != 0 or self._lost:
            why = said.splitlines()[-1] if said else (self._lost or f"exit status {self._proc.returncode}")
            raise RecordingError(why)


def serve(source: BinaryIO) -> None:
    """The recording process: log what arrives on ``source`` until it ends."""
    from hil.data import recording

    rec = sink = None
    ended = False
    while True:
        try:
            kind, *args = pickle.load(source)
        except EOFError:
            break
        if kind == "open":
            rec = recording.open_recording(*args)
            sink = recording.RerunSink(rec)
            rec.flush(timeout_sec=5.0)  # (the layout written before a real-time run starts)
            sys.stdout.buffer.write(READY)
            sys.stdout.buffer.flush()
        elif kind == "rows" and sink is not None:
            for task in sink.tasks(args[0]):
                task()
        elif kind == "series" and rec is not None:
            recording.log_series(rec, *args)
        elif kind == "events" and rec is not None:
            recording.log_events(rec, args[0])
            ended = True
    if rec is not None and not ended:
        rec.flush()
        rec.disconnect()


def _import_recording() -> None:
    with contextlib.suppress(Exception):
        importlib.import_module("hil.data.recording")


class _WithoutPandas(importlib.abc.MetaPathFinder):
    """An import of pandas fails, as where it is not installed. pyarrow imports it (0.3 s, the
    recording's largest cost after rerun) only to ask whether what rerun hands it is a pandas
    object, which nothing here is; without it, pyarrow knows that none is."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> None:
        if fullname.partition(".")[0] == "pandas":
            raise ModuleNotFoundError(f"no pandas in the recording process: {fullname}", name=fullname)


def main() -> None:
    """``python -m hil.data.recorder``: one line on stderr and exit status 1 on failure."""
    sys.meta_path.insert(0, _WithoutPandas())
    # rerun is imported beside the wait for the first message: a run that ends before it
    # records anything (bad input, most often) ends this process at once, not after 0.5 s of
    # imports of a CPU the machine may need. (A failed import is raised again by serve.)
    importer = threading.Thread(target=_import_recording, name="import", daemon=True)
    importer.start()
    source = cast(io.BufferedReader, sys.stdin.buffer)
    if not source.peek(1):
        os._exit(0)
    importer.join()
    try:
        serve(source)
    except Exception as exc:
        sys.stderr.write(f"{type(exc).__name__}: {exc}\n")
        sys.exit(1)
    # The file is closed (the stream disconnected): the interpreter's teardown, rerun's SDK
    # shutting down, would cost the run's user 0.15 s more for nothing.
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
