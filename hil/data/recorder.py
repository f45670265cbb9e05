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
ends when its input does (the run's process ending or gone), after it has written everything it
was sent. Until then it waits for the next recording: a process that records many runs (a
suite, the pytest plugin, a test session) imports rerun once, not once a run.
"""

from __future__ import annotations

import atexit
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
import time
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


class _Process:
    """A recording process, what it says on stdout (a line a state, :data:`READY`, :data:`DONE`)
    and the file its stderr goes to."""

    def __init__(self) -> None:
        # (a file, not a pipe: rerun's warnings never fill it; read with pread, the child's
        # offset untouched)
        self.said = tempfile.TemporaryFile()  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, *(["-P"] if sys.flags.safe_path else []), "-m", "hil.data.recorder"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self.said,
            start_new_session=True,  # (a Ctrl-C to the run reaches the run, which finishes this)
        )
        self._heard = b""

    def line(self, timeout: float) -> bytes | None:
        """The next line the process says, within ``timeout`` (s): b"" if it has ended, None if
        it said nothing in time. (Its pipe's own fd, unbuffered: a buffered reader would keep a
        second line where ``select`` does not see it.)"""
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        while b"\n" not in self._heard:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.proc.stdout], [], [], left)[0]:
                return None
            heard = os.read(self.proc.stdout.fileno(), 4096)
            if not heard:
                return b""
            self._heard += heard
        line, _, self._heard = self._heard.partition(b"\n")
        return line + b"\n"

    def end(self, timeout: float, said_from: int = 0) -> tuple[bool, str]:
        """Close its input and wait, at most ``timeout`` (s), until it has ended (else kill it):
        whether it ended by itself, and what it wrote on stderr from byte ``said_from`` on."""
        with contextlib.suppress(OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout)
            ended = True
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            ended = False
        size = os.fstat(self.said.fileno()).st_size
        said = os.pread(self.said.fileno(), max(0, size - said_from), said_from)
        for stream in (self.proc.stdout, self.said):
            if stream is not None:
                stream.close()
        return ended, said.decode(errors="replace").strip()


#: What the recording process says on stdout once a recording is open, and once it is complete.
READY = b"ready\n"
DONE = b"done\n"
#: Recording processes that finished a recording and wait for the next (a process that runs
#: many, a suite or a test session, imports rerun once: 0.3-0.4 s of CPU a process); one
#: started ahead of its run (:func:`prestart`) waits here too. Unused, they end with this process.
_IDLE: list[_Process] = []
_IDLE_LOCK = threading.Lock()


def _take() -> _Process:
    """An idle recording process that is still alive, else a new one."""
    with _IDLE_LOCK:
        while _IDLE:
            process = _IDLE.pop()
            if process.proc.poll() is None:
                return process
            process.end(timeout=0.0)  # (killed, or failed at its start: its pipe and file closed)
    return _Process()


def prestart() -> None:
    """Start the next :class:`Recorder`'s process now, so that it imports rerun while the run
    is still being set up (``hil run`` starts it before its own imports:
    :data:`hil.cli.options.COMMAND_HELPERS`); unused, it ends with this process."""
    with _IDLE_LOCK:
        if not _IDLE:
            _IDLE.append(_Process())


@atexit.register
def _end_idle() -> None:
    # Ended here, not left running to the interpreter's teardown, which warns of them. Each
    # ends at its input's end, within milliseconds; a Ctrl-C meanwhile only cuts the wait.
    with _IDLE_LOCK:
        idle = _IDLE[:]
        _IDLE.clear()
    for process in idle:
        with contextlib.suppress(BaseException):
            process.end(timeout=5.0)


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
        self._process = _take()
        self._proc = self._process.proc
        self._said_from = os.fstat(self._process.said.fileno()).st_size  # (an earlier recording's said)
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
        if not self._ready:
            # (no select on a pipe here: the run starts all the same)
            with contextlib.suppress(OSError, ValueError):
                self._ready = self._process.line(timeout) == READY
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
        """End the recording and wait until it is complete on disk (again: nothing); its
        process then waits for this process's next recording.

        Raises
        ------
        RecordingError
            The recording process failed or did not finish within ``timeout`` (s).
        """
        if self._closed:
            return
        self._closed = True
        self._send("end")
        self._queue.put(None)  # (the writer's end)
        self._writer.join(timeout)
        heard: bytes | None = READY
        try:
            while heard == READY:  # ("ready" unread when the run did not wait for it)
                heard = self._process.line(timeout) if self._lost is None else b""
        except (OSError, ValueError):
            heard = b""
        if heard == DONE:
            with _IDLE_LOCK:
                _IDLE.append(self._process)
            return
        ended, said = self._process.end(timeout if heard is not None else 0.0, self._said_from)
        if not ended:
            raise RecordingError(f"the recording process did not finish within {timeout:g} s")
        why = said.splitlines()[-1] if said else (self._lost or f"exit status {self._proc.returncode}")
        raise RecordingError(why)


def serve(source: BinaryIO) -> None:
    """The recording process: log what arrives on ``source``, one recording after another,
    until it ends."""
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
            sink, ended = recording.RerunSink(rec), False
            rec.flush(timeout_sec=5.0)  # (the layout written before a real-time run starts)
            _say(READY)
        elif kind == "rows" and sink is not None:
            for task in sink.tasks(args[0]):
                task()
        elif kind == "series" and rec is not None:
            recording.log_series(rec, *args)
        elif kind == "events" and rec is not None:
            recording.log_events(rec, args[0])
            ended = True
        elif kind == "end":
            if not ended:
                _close(rec)
            rec = sink = None
            _say(DONE)
    if not ended:
        _close(rec)


def _close(rec: Any) -> None:
    """A recording that its events did not end (a run stopped before them): flushed, closed."""
    if rec is not None:
        rec.flush()
        rec.disconnect()


def _say(line: bytes) -> None:
    sys.stdout.buffer.write(line)
    sys.stdout.buffer.flush()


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
