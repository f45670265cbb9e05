"""Optional real-time scheduling of the control process: SCHED_FIFO and locked memory.

On a PREEMPT_RT PC this is what keeps the 1 kHz loop's jitter down; on a shared VM it
measured no gain here (ticks late by more than 1 ms a few times in 5,000 with or without it),
so the bench never depends on it: the missed-tick policy of :mod:`hil.bench.loop` is what
makes a loaded machine safe.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
from collections.abc import Iterator
from typing import Any

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


@contextlib.contextmanager
def realtime_priority(priority: int) -> Iterator[dict[str, Any]]:
    """Run the block at SCHED_FIFO ``priority`` with the memory locked, where the OS allows;
    the ordinary scheduler is restored after it. Yields what was applied, for ``metrics.json``:
    ``priority``, ``scheduler``, ``memory_locked`` and a one-line ``note`` where refused.

    Parameters
    ----------
    priority : int
        1-99; 0 asks for nothing.
    """
    report: dict[str, Any] = {
        "priority": priority,
        "scheduler": "ordinary",
        "memory_locked": False,
        "note": None,
    }
    if priority <= 0:
        yield report
        return
    previous = None
    notes = []
    try:
        previous = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        report["scheduler"] = "SCHED_FIFO"
    except (AttributeError, OSError) as exc:
        previous = None
        notes.append(f"SCHED_FIFO refused ({exc})")
    libc = _libc()
    if libc is not None and _lock_memory(libc):
        report["memory_locked"] = True
    else:
        notes.append(f"mlockall refused ({os.strerror(ctypes.get_errno()) if libc else 'no libc'})")
    if notes:
        report["note"] = "; ".join(notes) + ": running on the ordinary scheduler"
    try:
        yield report
    finally:
        if report["memory_locked"] and libc is not None:
            libc.munlockall()
        if previous is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, previous[0], previous[1])


def _libc() -> ctypes.CDLL | None:
    """The C library this process runs on (its own symbols: no ``find_library``, which starts
    ``ldconfig``), else ``None`` (no ``mlockall`` there)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.mlockall  # noqa: B018 - raises AttributeError where there is none
    except (OSError, AttributeError):
        return None
    return libc


def _lock_memory(libc: ctypes.CDLL) -> bool:
    """Lock the pages this process has touched and will touch (``MCL_ONFAULT``: each as it is
    first touched); a kernel older than Linux 4.4 locks every mapping at once instead.

    Without ``MCL_ONFAULT``, ``mlockall`` commits every mapping, what is only reserved
    included: pyarrow's allocator (mimalloc) reserves 1 GiB, and locking it took 2.7 s before
    the loop's first period and held 1.5 GB of RAM. The loop touches a new page of its trace
    every 25 periods (a first write: 1.9 us at p99 here).
    """
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        return True
    return ctypes.get_errno() == errno.EINVAL and libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0
