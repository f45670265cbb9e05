"""The batch path's ordinary periods in compiled code (numba): many periods in one call.

A period of :func:`hil.bench.batch.simulate_batch` is a dozen kernel calls from Python, about
30 us however few the runs. Most periods are ordinary: every sample is used, nothing trips, no
move starts, and each run's plant either slides smoothly or stays stuck. For those,
:func:`ordinary_periods` chains the same kernels (``drivers.kernels``, the controller's own)
in the same order in one compiled loop, so a single run steps in about 1 us a period.

It stops, and Python takes the period, wherever a period is not ordinary:

- before it: a move is due, a run's block of noise is used up, a run is braked;
- inside it: a sample is rejected, a plant check or the envelope trips, an estimate is not
  finite. What the period changed so far is put back, and Python runs it from its start;
- after it: a run's plant met an event (stick-slip, an end stop, the clutch). The period is
  complete but for that run's step, which the compiled event steps take
  (:func:`drivers.kernels.event_steps`).

Nothing here is a second implementation: the kernels are the ones the Python period calls.
``tests/test_batch.py`` compares the two to 1e-9, and both with the protocol loop.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

from drivers.kernels import (
    drive_read,
    envelope,
    kf_predict,
    kf_update,
    plant_checks,
    saturate,
    trial_steps,
    use_samples,
)
from hil.control.compiled import run_command

#: Columns the batch path records per period (the others are constant or timing), in the
#: order of its record's rows.
RECORDED = ("x", "v", "i", "u", "target", "x_meas", "i_meas", "x_hat", "v_hat", "i_hat", "stale", "u_demand")
_X, _V, _I, _U, _TARGET, _X_MEAS, _I_MEAS, _X_HAT, _V_HAT, _I_HAT, _STALE, _U_DEMAND = range(len(RECORDED))
#: Rows of the float work space: the plant's state before its step (for the runs left to the
#: event steps), the estimate and the stall window's slot before the period, the period's
#: sample, current, demand and command.
FLOAT_ROWS = 11
#: Rows of the integer work space: the counters a period that stops half-way puts back (the
#: stall window's fill is row 5).
INT_ROWS, _RING_USED = 8, 5


@numba.njit(cache=True)
def ordinary_periods(
    k: int,
    n_steps: int,
    dt: float,
    next_due: float,
    block: int,
    drive: Any,
    kf: Any,
    checks: Any,
    tables: Any,
    u: np.ndarray,
    target: np.ndarray,
    rec: np.ndarray,
    work: np.ndarray,
    saved: np.ndarray,
    bits: np.ndarray,
) -> tuple[int, int]:  # pragma: no cover - compiled (numba); tested against the Python period
    """Step the ordinary periods from ``k``; return the period Python takes next and how many
    runs' plant steps of the period before it are left to the event steps (listed first in
    the drive's ``events``; their state before the step in ``work`` rows 0-2).

    ``drive``, ``kf``, ``checks``: the arrays of the drives, the estimator and the supervisor
    (their ``kernel_arrays``), stepped in place; ``tables``: the controller's, for its compiled
    command (:func:`hil.control.compiled.run_command`). ``u``: the loop's command of each run
    (V), in and out. ``work`` (float, :data:`FLOAT_ROWS`), ``saved`` (int, :data:`INT_ROWS`) and
    ``bits`` (bool, 2): work space of a column per run."""
    (x, v, i, u_applied, enabled, load, plant, zoh, moments, totals, noise_std, resolution,
     current_noise_std, flags, noise, noise_used, supply, events) = drive  # fmt: skip
    xh, vh, ih, F, Bu, Ea, friction, decay, kf_braked, since, updates, last, unsupported, gains, offset = kf
    (gate, limit, braked, implausible, rejected, reacquired, ring, ring_used, use, reacquire,
     persistent, clutch, fraction, motion, pushing, verdict, moved, ke, span, soft_min, soft_max,
     clamps) = checks  # fmt: skip
    n = x.shape[0]
    window = ring.shape[0]
    z, current, u_demand, u_new, slot = work[6], work[7], work[8], work[9], work[10]
    overcurrent, end_stop = bits[0], bits[1]
    # The counters a period changes before its last check (all int64, in ``saved``'s rows).
    counters = (noise_used, since, updates, implausible, rejected, ring_used, pushing, clamps)
    while k < n_steps:
        t = k * dt
        if t + 1e-12 >= next_due:
            return k, 0
        for r in range(n):
            if braked[r] or noise_used[r] >= block:
                return k, 0
        for r in range(n):  # what a period that stops half-way puts back
            for j in range(INT_ROWS):
                saved[j, r] = counters[j][r]
            work[3, r], work[4, r], work[5, r] = xh[r], vh[r], ih[r]
            slot[r] = ring[ring_used[r] % window, r]
        drive_read(
            x, i, plant, noise_std, resolution, current_noise_std, flags, noise, noise_used, z,
            current, overcurrent, end_stop,
        )  # fmt: skip
        if k:
            kf_predict(
                xh, vh, ih, u, F, Bu, Ea, friction, decay, kf_braked, since, updates, last, unsupported
            )
        stop = use_samples(
            z, xh, gate, limit, braked, implausible, rejected, reacquired, ring, ring_used, use,
            reacquire, persistent,
        )  # fmt: skip
        if not stop:
            kf_update(xh, vh, ih, z, use, kf_braked, gains, offset, last, updates, since)
            stop = plant_checks(
                braked, overcurrent, end_stop, current, u, supply, clutch, fraction, motion,
                pushing, ring, ring_used, verdict, moved,
            )  # fmt: skip
        for r in range(n):
            stop = stop or not np.isfinite(xh[r] + vh[r] + ih[r])
        if not stop:
            run_command(tables, t, dt, xh, vh, ih, u_demand)
            stop = envelope(u_demand, vh, xh, supply, ke, span, soft_min, soft_max, braked, clamps, u_new)
        if stop:  # Python takes this period, from its start
            for r in range(n):
                ring[saved[_RING_USED, r] % window, r] = slot[r]
                for j in range(INT_ROWS):
                    counters[j][r] = saved[j, r]
                xh[r], vh[r], ih[r] = work[3, r], work[4, r], work[5, r]
            return k, 0
        saturate(u_new, supply, enabled, u_applied)
        for r in range(n):
            u[r] = u_new[r]
            rec[_X, k, r], rec[_V, k, r], rec[_I, k, r] = x[r], v[r], i[r]
            rec[_U, k, r], rec[_TARGET, k, r], rec[_X_MEAS, k, r] = u[r], target[r], z[r]
            rec[_I_MEAS, k, r], rec[_X_HAT, k, r], rec[_V_HAT, k, r] = current[r], xh[r], vh[r]
            rec[_I_HAT, k, r], rec[_STALE, k, r], rec[_U_DEMAND, k, r] = ih[r], 0.0, u_demand[r]
            work[0, r], work[1, r], work[2, r] = x[r], v[r], i[r]
        k += 1
        count = trial_steps(x, v, i, u_applied, enabled, load, plant, zoh, moments, totals, dt, events)
        if count:
            return k, count
    return k, 0


class CompiledPeriods:
    """:func:`ordinary_periods` over one batch: its parts' arrays and the work space.

    Parameters
    ----------
    drives, estimator, supervisor, controller : objects
        The batch's parts: :class:`drivers.batch.SimulatedDrives`, an estimator's batch form
        with ``kernel_arrays``, :class:`~hil.bench.safety.BatchSupervisor`, and a controller's
        batch form with ``compiled_command``.
    rec : (12, n_steps + 1, N) array
        The batch's record by period (``RECORDED``).
    block : int
        Noise values a run draws at a time.
    """

    def __init__(
        self, drives: Any, estimator: Any, supervisor: Any, controller: Any, rec: np.ndarray, block: int
    ) -> None:
        n = drives.n
        self._parts = drives, estimator, supervisor, controller
        self._rec, self._block, self._dt = rec, block, drives.dt
        self._n_steps = rec.shape[1] - 1
        self._work = np.zeros((FLOAT_ROWS, n))
        self._saved = np.zeros((INT_ROWS, n), dtype=np.int64)
        self._bits = np.zeros((2, n), dtype=bool)

    @classmethod
    def of(
        cls, drives: Any, estimator: Any, supervisor: Any, controller: Any, rec: np.ndarray, block: int
    ) -> CompiledPeriods | None:
        """The compiled periods of a batch whose estimator and controller have compiled forms
        (``None``: every period is Python's)."""
        if not (hasattr(estimator, "kernel_arrays") and hasattr(controller, "compiled_command")):
            return None
        return cls(drives, estimator, supervisor, controller, rec, block)

    def run(self, k: int, next_due: float, u: np.ndarray, target: np.ndarray) -> int:
        """Step the ordinary periods from ``k`` (``next_due``: the next move's start, s;
        ``u``: each run's last command, V, updated in place); return the period Python takes."""
        drives, estimator, supervisor, controller = self._parts
        while True:
            _, tables = controller.compiled_command()
            k, count = ordinary_periods(
                k, self._n_steps, self._dt, next_due, self._block, drives.kernel_arrays(),
                estimator.kernel_arrays(), supervisor.kernel_arrays(), tables, u, target,
                self._rec, self._work, self._saved, self._bits,
            )  # fmt: skip
            if not count:
                return int(k)
            drives.event_steps_of(count, self._work[0], self._work[1], self._work[2])
