"""The fixed-rate control loop: measurement -> estimator -> controller -> command.

One period ``k`` at ``t_k = k dt``::

    wait for tick k (clock) -> read measurement -> predict(u_{k-1}); update(z_k) -> x_hat
    -> (re-)plan if a new move starts -> u_k = clamp(command(t_k, x_hat)) -> drive.command(u_k)
    -> record row k (state at t_k, command held over [t_k, t_k+1)) -> hand full chunks to sinks

Whatever ends the run (its end, an exception, Ctrl-C, SIGTERM), the ``finally`` commands
0 V, disables the drive (its brake holds) and records that final 0 V command as the last
row before the sinks close.

In real time, Python's cyclic garbage collector runs only in a period's slack
(:class:`SlackCollector`), never inside a step, and not at all from the drive's open to the
end of its safe stop: a full collection of a CAN bench's imports (138,000 objects) took
0.12 s here, six times the rig's 20 ms status timeout.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
import traceback
from collections.abc import Callable

from drivers.base import Drive, DriveError, DriveLostError, Measurement, TrueStateSource
from estimators.base import Estimator
from hil.bench.clock import Clock
from hil.bench.safety import REACQUIRE, Supervisor, estimate_cause
from hil.bench.signals import SignalGuard, StopRunError
from hil.config import Move, Scenario
from hil.control import Controller
from hil.data.outcome import LoopResult
from hil.data.trace import TraceBuffer


def run_loop(
    scenario: Scenario,
    drive: Drive,
    make_estimator: Callable[[Measurement], Estimator],
    controller: Controller,
    clock: Clock,
    trace: TraceBuffer,
    supervisor: Supervisor,
    *,
    truth: TrueStateSource | None = None,
    on_progress: Callable[[int], None] | None = None,
    signals: SignalGuard | None = None,
) -> LoopResult:
    """Run ``scenario`` to its end (or to a stop) and leave the drive at 0 V, disabled.

    ``make_estimator`` builds the estimator from the drive's first measurement. The
    ``supervisor`` checks every measurement and command (:mod:`hil.bench.safety`); a fault it
    detects is reacted to in the same period. A signal that ``signals`` records during the loop
    ends it at the top of the next period (never inside a step or a writing task); from the
    safe stop on, ``signals`` ignores further ones until the outputs are complete.
    """
    dt = clock.dt
    u_max = scenario.bench.limits.supply_voltage
    max_stall = scenario.bench.loop.max_stall_s
    n_steps = round(scenario.duration / dt)
    result = LoopResult()
    perf = time.perf_counter_ns
    slack = clock.slack if clock.realtime else None
    planned: Move | None = None
    u = 0.0
    k = 0
    t_next = 0.0  # the time of the period after the last one recorded
    wall0 = time.perf_counter()
    perf0, wall0_epoch = perf(), time.time()  # wall_time = the epoch at start + monotonic time since
    nan = math.nan
    moves = scenario.moves
    next_move = 0
    target = nan
    estimator: Estimator | None = None
    braked = False
    retreating = False
    signals = signals or SignalGuard()
    garbage = SlackCollector(slack)
    # (before the drive opens: a full collection between its first status and the loop's first
    # read would be a status timeout)
    garbage.pause()
    try:
        try:  # a drive that cannot start is bad set-up (one line, no run), not a failed run
            drive.open()
            first_measurement = drive.read()
            drive.enable()
        except DriveLostError:
            raise  # (it answered, then went silent: the rig failed, the run fails)
        except DriveError as exc:
            result.setup_error = str(exc)
            raise
        estimator = make_estimator(first_measurement)
        clock.start()
        signals.poll(clock.interrupt)
        while k < n_steps:
            lateness = clock.wait_tick(k)
            if signals.requested:
                raise StopRunError(signals.requested)
            skipped = 0
            if lateness >= dt:
                # Missed ticks, as a real-time target handles them: counted, skipped, and the
                # loop resumes on the grid at the latest due tick; no burst of replayed periods.
                stall = lateness
                result.overruns += 1
                skipped = min(int(stall / dt + 1e-9), n_steps - 1 - k)
                result.skipped_periods += skipped
                result.longest_stall_s = max(result.longest_stall_s, stall)
                k += skipped
                lateness = stall - skipped * dt
                for _ in range(skipped):
                    estimator.predict(u)  # the drive held u through the skipped periods
                if stall > max_stall and supervisor.state != "braked":
                    supervisor.trip(
                        k * dt,
                        "loop-stall",
                        f"the loop stalled {stall * 1e3:.1f} ms, beyond "
                        f"[loop] max_stall_s = {max_stall * 1e3:g} ms",
                    )
            t = k * dt
            # The true state at t_k, before anything in the period can take time (a blocking read).
            x, v, i = truth.true_state() if truth is not None else (nan, nan, nan)
            t0 = perf()
            m = drive.read()
            t1 = perf()
            if k:  # (after a skip: the last of the periods predicted through)
                estimator.predict(u)
            x_pred, v_pred = estimator.state[:2].tolist()
            use = supervisor.use_measurement(t, m, x_pred)
            if use:
                if use is REACQUIRE:
                    estimator.reset(m.position)
                lag = t - m.t
                # A sample half a period old or more (a drive's TPDO after its deadline, a
                # sensor's latency) is where the stroke was then: carried to t_k at the
                # predicted speed.
                z = m.position + v_pred * lag if lag > LATE_SAMPLE * dt else m.position
                estimator.update(z)
            x_hat = estimator.state
            xh, vh, ih = x_hat.tolist()  # floats for the loop's own checks (numpy scalars are slow)
            t2 = perf()
            while next_move < len(moves) and moves[next_move].t_start <= t + 1e-12:
                # A move that starts before the last one ended re-plans it, within this period.
                planned = moves[next_move]
                next_move += 1
                if supervisor.state == "normal":
                    tp = perf()
                    controller.plan(planned, x_hat)
                    result.planning_us.append((perf() - tp) * 1e-3)
                    target = planned.target
            if supervisor.state == "retreat" and not retreating:
                retreating = True
                retreat = supervisor.retreat_move(t)
                target = retreat.target
                controller.plan(retreat, x_hat)
            if not braked:
                supervisor.check_plant(t, m, u, u_max)  # u: what was applied up to now
            if not (math.isfinite(xh) and math.isfinite(vh) and math.isfinite(ih)):
                supervisor.trip(t, "software", estimate_cause([xh, vh, ih]))
            if supervisor.state == "retreat" and t >= supervisor.retreat_until:
                supervisor.trip(t, "retreat-done", "the retreat time is over")
            if supervisor.state == "braked":
                u = u_demand = 0.0
            else:
                u_demand = controller.command(t, x_hat)
                u = supervisor.envelope(t, u_demand, vh, xh, u_max)
            if supervisor.state == "braked" and not braked:
                braked = True
                drive.command(0.0)
                drive.disable()  # the brake holds; the run records the safe state to its end
                estimator.brake()
            t3 = perf()
            drive.command(u)
            t4 = perf()
            i_meas = nan if m.current is None else m.current
            full = trace.append(
                (t, x, v, i, u, target, m.position, i_meas, xh, vh, ih, skipped, 0 if use else 1,
                 wall0_epoch + (t0 - perf0) * 1e-9,
                 lateness * 1e6, (t4 - t0) * 1e-3, (t2 - t1) * 1e-3, (t3 - t2) * 1e-3, u_demand)
            )  # fmt: skip
            k += 1
            t_next = k * dt
            if full:
                trace.flush()
                if on_progress is not None:
                    on_progress(k)
                if slack is None:
                    trace.drain()  # virtual time: no deadline, write the chunk now
            if slack is not None:
                trace.drain(slack)  # real time: recording only in the period's slack
                garbage.collect()
    except StopRunError as exc:
        result.reason = f"interrupted by {exc}"
    except KeyboardInterrupt:
        result.reason = "interrupted by Ctrl-C"
    except DriveError as exc:
        result.reason = f"drive fault: {exc}"
        result.faults.append(str(exc))
    except Exception as exc:  # a bug anywhere in the loop still ends in the safe stop
        result.reason = f"error: {type(exc).__name__}: {exc}"
        result.faults.append(result.reason)
        result.error = traceback.format_exc()
    finally:
        signals.defer()
        # The periods that ran are those recorded (a stop may land before or after a row).
        result.steps = trace.rows
        try:
            if result.steps and not clock.realtime:
                clock.wait_tick(round(t_next / dt))  # the last period is integrated before its row
            _safe_stop(drive, trace, truth, t_next, planned, estimator)
        finally:
            garbage.resume()  # (after the drive's 0 V and disable, not before them)
        result.wall_s = time.perf_counter() - wall0
        trace.close()
    result.faults[:0] = [f"{e.t:.3f} s {e.kind}: {e.cause} -> {e.reaction}" for e in supervisor.events]
    if supervisor.events and result.reason == "completed":
        first = supervisor.events[0]
        result.reason = f"safe stop: {first.kind} at {first.t:.3f} s"
    return result


#: A sample older than this many periods is late: the update carries it to the period's time.
LATE_SAMPLE = 0.5
#: A collection this many times past its threshold runs at the end of the period, slack or not.
OVERDUE = 10


class SlackCollector:
    """Python's cyclic garbage collector in a real-time loop's slack, not inside its steps.

    The collector runs whenever enough objects have been allocated, wherever that is, a step
    included (about 25 us here). In a 1 kHz run it took 0.15 ms for its youngest generation
    about every 0.7 s, and 1.2-1.8 ms, an overrun, for the next about every 7 s (it scans what
    survived since it last ran, the run's set-up included). Here it is paused for the loop after
    ``gc.freeze()`` (the objects that exist then are left out of every collection: the next
    generation took 0.16-0.39 ms), and it collects the young generations in a period whose
    slack is at least ``margin`` (s), when the thresholds say a collection is due, or at the end
    of any period once it is :data:`OVERDUE`.

    Parameters
    ----------
    slack : callable or None
        The clock's seconds to the next tick; ``None`` (virtual time): the collector as it is.
    margin : float
        The least slack (s) in which a collection starts.
    """

    def __init__(self, slack: Callable[[], float] | None, margin: float = 300e-6) -> None:
        self._slack = slack
        self._margin = margin
        self._paused = self._froze = False
        self._threshold = gc.get_threshold()  # (read once: collect runs every period)

    def pause(self) -> None:
        """From here, collections happen only in :meth:`collect`."""
        if self._slack is not None and gc.isenabled():
            self._froze = gc.get_freeze_count() == 0  # (what another froze stays frozen)
            if self._froze:
                gc.freeze()
            gc.disable()
            self._paused = True

    def collect(self) -> None:
        """A collection of the generations that are due, if the period's slack allows it."""
        if not self._paused or self._slack is None:
            return
        count, threshold = gc.get_count(), self._threshold
        due = count[0] > threshold[0]
        # (overdue: a loop that never has the slack still collects, before its young generation,
        # and so the collection, grows without bound)
        if due and (self._slack() >= self._margin or count[0] > OVERDUE * threshold[0]):
            gc.collect(1 if count[1] >= threshold[1] else 0)

    def resume(self) -> None:
        """The collector as it was (the loop's end, however it ends)."""
        if self._paused:
            self._paused = False
            gc.enable()
            if self._froze:
                gc.unfreeze()


def _safe_stop(
    drive: Drive,
    trace: TraceBuffer,
    truth: TrueStateSource | None,
    t: float,
    planned: Move | None,
    estimator: Estimator | None,
) -> None:
    """0 V, disable, close; then record the final row. Each part runs even if one fails."""
    for action in (lambda: drive.command(0.0), drive.disable, drive.close):
        with contextlib.suppress(Exception):
            action()
    nan = math.nan
    x: tuple[float, ...] = (nan, nan, nan)
    x_hat: tuple[float, ...] = (nan, nan, nan)
    try:
        if truth is not None:
            x = truth.true_state()
        if estimator is not None:
            x_hat = tuple(float(v) for v in estimator.state)
    except Exception:
        pass
    target = planned.target if planned is not None else nan
    row = (t, *x, 0.0, target, nan, nan, *x_hat, 0, 1, time.time(), nan, nan, nan, nan, 0.0)
    trace.append(row)
