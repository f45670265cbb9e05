"""The signals that ask hil to stop, and the blocks that a stop must not cut.

Below the configuration, which parses under :func:`stops_after`: pydantic-core swallows an
exception raised inside a callback of its own (a ``KeyboardInterrupt`` from a Ctrl-C, raised
by a handler that ran while pydantic-core hashed a value), or turns it into a ``SchemaError``,
a traceback instead of the stop. Inside the block the handlers keep the signal, and it is
raised again at the block's end.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

#: The signals that ask hil to stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_depth = 0  # (blocks of stops_after entered and not left)
#: Signals a handler kept for later (inside :func:`stops_after`, or an import).
_waiting: set[int] = set()


def keep(signum: int) -> None:
    """Keep ``signum`` for :func:`deliver_kept`."""
    _waiting.add(signum)


def deliver_kept() -> None:
    """Raise again the signals kept so far (their handlers run now)."""
    waiting = sorted(_waiting)
    _waiting.clear()
    for signum in waiting:
        signal.raise_signal(signum)


@contextmanager
def stops_after() -> Iterator[None]:
    """A stop signal whose handler would raise inside the block is raised again at its end.

    Not a signal mask: a mask is per thread, and a process-directed signal goes to a thread
    that does not block it, while Python runs the handler in the main thread, wherever it is.
    """
    global _depth
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if not _depth:
            deliver_kept()


def kept_for_later(signum: int) -> bool:
    """In a handler about to raise: ``True`` inside :func:`stops_after`, which raises the
    signal again at its end."""
    if _depth:
        keep(signum)
    return bool(_depth)


@contextmanager
def held_back() -> Iterator[None]:
    """The stop signals held back (blocked, not ignored: kept pending) for the block, and acted
    on after it. A process started in the block inherits the mask and unblocks them once its
    own handler is in (a pool worker: a Ctrl-C during its start-up would kill it and break the
    pool). Ignored instead, a Ctrl-C in that window was lost."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
