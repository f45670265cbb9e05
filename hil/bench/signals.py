"""Signals: SIGINT and SIGTERM end a run through the loop's safe stop, never mid-step."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager


class StopRunError(BaseException):
    """Raised (by a signal handler) to end a run early; the run stops safely.

    A ``BaseException``, as ``KeyboardInterrupt`` is: an ``except Exception`` that guards a
    writer or a sink must not swallow the stop and let the run go on.
    """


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
