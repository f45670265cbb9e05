"""Signals: SIGINT and SIGTERM end a run through the loop's safe stop, never mid-step."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager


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
        #: Called when a signal is recorded: it cuts short what would delay the loop's stop
        #: (the clock's injected stall).
        self.on_request: Callable[[], None] | None = None

    def poll(self, on_request: Callable[[], None] | None = None) -> None:
        self.polled = True
        self.on_request = on_request

    def defer(self) -> None:
        self.deferred = True

    def resume(self) -> None:
        self.deferred = self.polled = False

    def handler(self, signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        if self.deferred:
            self.late = self.late or name
            return
        if not self.polled:
            raise StopRunError(name)
        self.requested = self.requested or name
        if self.on_request is not None:
            self.on_request()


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
