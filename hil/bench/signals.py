"""Signals: SIGINT and SIGTERM end a run through the loop's safe stop, never mid-step, and
never inside an import.

An exception raised from a handler lands wherever the main thread is. Inside an import (hil
and its libraries import lazily: rerun, canopen, filterpy, scipy.ndimage) it breaks a library
half-way: a module that survives the error without the names it was importing (seen: a
``NameError`` traceback from ``scipy.ndimage``), or a compiled extension whose initialisation
turns it into an ``ImportError`` that a library takes for a missing optional dependency (the
stop is lost). So a handler that raises first asks :func:`importing`; if so, the signal is
delivered again every :data:`RETRY_S` until the import is over (:func:`acted_on_later`).
Inside the configuration's parsing, which pydantic-core's callbacks would swallow it in, the
signal is raised again at the parsing's end (:func:`hil.stop_signals.stops_after`).
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

from hil.stop_signals import STOP_SIGNALS, deliver_kept, keep, kept_for_later

#: How often a signal that arrived inside an import is delivered again (s).
RETRY_S = 0.005


def importing(frame: FrameType | None) -> bool:
    """Whether ``frame`` (a signal handler's) is inside an import: the import system's own
    frames are on its stack."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def acted_on_later(signum: int, frame: FrameType | None) -> bool:
    """In a handler about to raise: ``True`` if the signal is acted on later. Inside a block of
    :func:`hil.stop_signals.stops_after` (the configuration's parsing) it is raised again at
    the block's end; inside an import it is delivered again (to whichever handler is in by
    then) shortly.

    The retry is a ``SIGALRM`` timer, signal-safe where a thread is not. Where something else
    owns ``SIGALRM`` (a test runner's timeout), the signal is acted on at once, as before."""
    if kept_for_later(signum):
        return True
    if not importing(frame):
        return False
    if signal.getsignal(signal.SIGALRM) not in (signal.SIG_DFL, _deliver_again):
        return False
    keep(signum)
    signal.signal(signal.SIGALRM, _deliver_again)
    signal.setitimer(signal.ITIMER_REAL, RETRY_S)
    return True


def _deliver_again(_signum: int, _frame: FrameType | None) -> None:
    deliver_kept()


def interrupt(signum: int, frame: FrameType | None) -> None:
    """SIGINT's handler outside a run: ``KeyboardInterrupt``, as Python's own, but not inside
    an import."""
    if not acted_on_later(signum, frame):
        raise KeyboardInterrupt


class StopRunError(BaseException):
    """Raised to end a run early; the run stops safely.

    A ``BaseException``, as ``KeyboardInterrupt`` is: an ``except Exception`` that guards a
    writer or a sink must not swallow the stop and let the run go on.
    """


class SignalGuard:
    """What SIGTERM and SIGINT do, in the four phases of a run.

    - Before the loop: the handler raises :class:`StopRunError` at once (a start-up waiting
      on a drive ends now).
    - In the loop (:meth:`poll`): the handler only records the signal; the loop raises
      :class:`StopRunError` itself at the top of its next period. Raised from the handler, the
      stop could land anywhere, for instance inside a recording's ``send_columns``, and lose
      that chunk of the recording.
    - From the safe stop on (:meth:`defer`): ignored, so that the safe stop and the outputs of
      an ended run are finished whole.
    - After the loop's outputs are closed (:meth:`resume`): raised again, so that a signal cuts
      the after-loop analysis short (the runner then writes the metrics without it).
    """

    def __init__(self) -> None:
        self.deferred = False
        self.polled = False
        #: The name of the first signal that arrived while polled, else ``None``.
        self.requested: str | None = None
        #: The name of the first signal that arrived while deferred (not acted on), else ``None``.
        self.late: str | None = None
        #: The name of the first signal that arrived at all, whatever was done with it: a signal
        #: that cut the analysis short was raised and noted nowhere else (a suite ran on).
        self.received: str | None = None
        #: Called when a signal is recorded: it cuts short what would delay the loop's stop
        #: (the clock's injected stall). It runs in the handler, so it takes no lock.
        self.on_request: Callable[[], None] | None = None

    def poll(self, on_request: Callable[[], None] | None = None) -> None:
        self.polled = True
        self.on_request = on_request

    def defer(self) -> None:
        self.deferred = True

    def resume(self) -> None:
        self.deferred = self.polled = False

    def handler(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        self.received = self.received or name
        if self.deferred:
            self.late = self.late or name
            return
        if not self.polled:
            if acted_on_later(signum, frame):
                return
            raise StopRunError(name)
        self.requested = self.requested or name
        if self.on_request is not None:
            self.on_request()


@contextmanager
def stop_on_signals() -> Iterator[SignalGuard]:
    """SIGTERM (and SIGINT) end the run through the loop's safe stop, not mid-step."""
    guard = SignalGuard()
    previous = {s: signal.signal(s, guard.handler) for s in STOP_SIGNALS}
    try:
        yield guard
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
