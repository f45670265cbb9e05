"""Clocks behind the loop: the loop asks for the next tick and never reads wall time itself."""

from __future__ import annotations

import math
import time
from typing import Protocol


class Clock(Protocol):
    """Ticks every ``dt`` seconds. ``now()`` is seconds since :meth:`start`."""

    dt: float
    realtime: bool

    def start(self) -> None: ...

    def now(self) -> float: ...

    def wait_tick(self, k: int) -> float:
        """Block until tick ``k`` (time ``k dt``); return the lateness (s) with which it came."""

    def sleep(self, seconds: float) -> None:
        """Lose ``seconds`` (a stall: a blocking call, the OS taking the CPU away), unless
        :meth:`interrupt` cuts it short."""

    def interrupt(self) -> None:
        """End a :meth:`sleep` in progress now (a signal asks the run to stop). Called from a
        signal handler: it takes no lock."""

    def slack(self) -> float:
        """Seconds left before the next tick (``inf`` in virtual time: no deadline)."""


class VirtualClock:
    """Deterministic simulated time: tick ``k`` is at exactly ``k dt``, reached at once, unless a
    simulated stall (:meth:`sleep`) took the time past it."""

    realtime = False

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self._k = 0
        self._late = 0.0  # time (s) a stall has taken beyond tick _k

    def start(self) -> None:
        self._k = 0
        self._late = 0.0

    def now(self) -> float:
        return self._k * self.dt + self._late

    def wait_tick(self, k: int) -> float:
        lateness = max(self.now() - k * self.dt, 0.0)
        self._k, self._late = k, lateness
        return lateness

    def sleep(self, seconds: float) -> None:
        self._late += seconds

    def interrupt(self) -> None:
        pass  # a virtual sleep takes no time

    def slack(self) -> float:
        return math.inf


#: The longest the real-time clock's :meth:`RealTimeClock.sleep` sleeps before it looks whether
#: it was interrupted (s): the most a signal's stop waits for it.
SLEEP_SLICE_S = 0.02


class RealTimeClock:
    """Wall-clock ticks on ``time.monotonic_ns``: sleep, then spin for the last ``spin_s``.

    Deadlines are absolute (``t0 + k dt``), so the loop never drifts; a late tick does not
    shift the ones after it.
    """

    realtime = True

    def __init__(self, dt: float, spin_s: float = 200e-6) -> None:
        self.dt = dt
        self.spin_s = spin_s
        self._t0: int | None = None  # before start, time stands at 0
        self._next = 0
        self._interrupted = False  # (set by a signal handler: see sleep)

    def start(self) -> None:
        self._t0 = time.monotonic_ns()
        self._interrupted = False

    def now(self) -> float:
        return 0.0 if self._t0 is None else (time.monotonic_ns() - self._t0) * 1e-9

    def wait_tick(self, k: int) -> float:
        assert self._t0 is not None, "start() the clock first"
        deadline = self._t0 + round(k * self.dt * 1e9)
        self._next = deadline + round(self.dt * 1e9)
        remaining = (deadline - time.monotonic_ns()) * 1e-9
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while (now := time.monotonic_ns()) < deadline:
            pass
        return (now - deadline) * 1e-9

    def sleep(self, seconds: float) -> None:
        # In slices, then a look at a plain flag. interrupt() runs in a signal handler and takes
        # no lock (an Event's set() takes the Event's own: one that landed while this wait held
        # it waited for itself, for ever). A signal that another thread receives (the
        # recorder's writer, python-can's notifier) wakes no wait of the main thread, whose
        # handler runs only once it runs Python again: in one long wait, a Ctrl-C in an injected
        # stall went unheard to its end, 29 s later.
        end = time.monotonic() + seconds
        while not self._interrupted and (left := end - time.monotonic()) > 0:
            time.sleep(min(left, SLEEP_SLICE_S))

    def interrupt(self) -> None:
        self._interrupted = True

    def slack(self) -> float:
        return (self._next - time.monotonic_ns()) * 1e-9
