"""The signals that ask hil to stop, and holding them back over code that must not be cut.

Below the configuration, which parses under :func:`held_back`: pydantic-core turns an exception
raised inside the schema it is building (a ``KeyboardInterrupt`` from a Ctrl-C) into a
``SchemaError``, a traceback instead of the stop; held back, the signal is acted on after it.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

#: The signals that ask hil to stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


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
