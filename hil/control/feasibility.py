"""Is a move's ``t_f`` reachable, and what is the fastest? Judged for the run's own controller and
estimator, next to the physical bound that no controller can beat (:mod:`hil.control.bound`).

**Feasible** means arrived and stopped: the nominal move (:class:`NominalLoop`: the run's
controller on its estimator's estimate of noise-free position samples) on the full plant
model, the command saturated at ``supply_voltage`` as the drive does it, is
within ``tolerance`` of the target at ``t_f`` *and stays* within it for :data:`SETTLE_S`
afterwards under the controller's hold gain; and its current never exceeds
``clutch_current`` (the clutch would slip). One definition, used by every report.

The arrival error is not monotone in ``t_f`` near the boundary, so the fastest feasible
``t_f`` is not found by bisection from the scenario's own ``t_f`` (which made the same move
report different figures from different scenarios). It is found by a scan that starts at the
physical bound, in steps of :data:`COARSE_STEP` of it, up to the first feasible ``t_f``; then
in steps of :data:`SCAN_STEP` from the coarse step before it (or, when the bound itself is
feasible, down to the last: the bound is arrival exactly at rest, the tolerance allows a little
less), then refined by bisection between that and the neighbouring infeasible point to one
period. (A feasible island narrower than the coarse step before the first feasible coarse
point is missed.) The figure depends only on the move, and the method and its resolution
are reported with it.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.plant import Limits, PlantIntegrator, PlantParams
from estimators.base import Estimator
from hil.config import Move
from hil.control.base import Controller
from hil.control.bound import MinimumTime, minimum_time

#: After ``t_f`` the stroke must stay within tolerance this long (s).
SETTLE_S = 0.5
#: The scan's steps, relative to the physical bound: coarse, then fine.
COARSE_STEP = 0.05
SCAN_STEP = 0.01
#: The scan gives up at this multiple of the bound.
MAX_BOUND_RATIO = 3.0


@dataclass(frozen=True)
class NominalLoop:
    """The run's own loop as feasibility simulates it.

    Attributes
    ----------
    controller : Controller
        A copy of the run's controller (planned afresh for each nominal move).
    dt : float
        The control period (s).
    estimator : callable or None
        Builds the run's estimator at a state ``[x, v, i]``; ``None``: the controller sees the
        true state (``--estimator none``).
    name : str
        ``"CONTROLLER + ESTIMATOR"``, for the reports.
    scan : bool
        Scan for the fastest feasible t_f (not for a controller that solves an equation each
        period: :func:`hil.control.base.solves_each_period`).
    inputs : tuple
        Everything the controller and estimator were built from (picklable), for a cache of
        what is computed with them; empty: not to be cached.
    """

    controller: Controller
    dt: float
    estimator: Callable[[np.ndarray], Estimator] | None = None
    name: str = ""
    scan: bool = True
    inputs: tuple[object, ...] = ()


@dataclass(frozen=True)
class NominalMove:
    """A nominal move of the run's loop, saturated as the drive saturates it.

    Attributes
    ----------
    tf : float
        Its ``t_f`` (s).
    peak_voltage : float
        Peak demanded voltage (V), before saturation.
    peak_current : float
        Peak current (A).
    final_error : float
        |position - target| at ``t_f`` (m).
    settled_error : float
        Largest |position - target| from ``t_f`` to ``t_f + SETTLE_S`` (m).
    final_speed : float
        Speed at ``t_f`` (m/s).
    """

    tf: float
    peak_voltage: float
    peak_current: float
    final_error: float
    settled_error: float
    final_speed: float

    def feasible(self, limits: Limits, tolerance: float) -> bool:
        """Arrived within ``tolerance`` (m) at ``t_f`` and stayed, the clutch not slipping."""
        return self.settled_error <= tolerance and self.peak_current <= limits.clutch_current


@dataclass(frozen=True)
class FastestTf:
    """The fastest feasible ``t_f`` (s) of a move, how it was found and how good it is."""

    tf_s: float
    resolution_s: float
    method: str


def nominal_move(
    loop: NominalLoop,
    params: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    tf: float,
    substeps: int = 20,
    minimum_time: bool = False,
) -> NominalMove:
    """Simulate the loop's move from ``x0`` to ``target`` in ``tf`` s (planned as a minimum-time
    move where ``minimum_time``), then its hold; each period as the bench runs it: the
    estimator predicts with the applied command and corrects with the sampled position."""
    dt = loop.dt
    controller = loop.controller
    # No clutch, so that a current beyond it is seen rather than clipped.
    plant = PlantIntegrator(params, dataclasses.replace(limits, clutch_current=np.inf), dt, substeps)
    estimator = loop.estimator(np.array(x0)) if loop.estimator is not None else None
    controller.plan(Move(0.0, target, tf, minimum_time=minimum_time), np.array(x0))
    x = x0
    u_peak = i_peak = 0.0
    u_max = limits.supply_voltage
    n_tf = round(tf / dt)
    final = x
    settled = 0.0
    applied = 0.0
    for k in range(n_tf + round(SETTLE_S / dt)):
        if k == n_tf:
            final = x
        if k >= n_tf:
            settled = max(settled, abs(x[0] - target))
        if estimator is None:
            x_hat = np.array(x)
        else:
            if k:
                estimator.predict(applied)
            estimator.update(x[0])
            x_hat = estimator.state
        u = controller.command(k * dt, x_hat)
        if k < n_tf:
            u_peak = max(u_peak, abs(u))
        applied = min(max(u, -u_max), u_max)
        x = plant.step(x, applied)
        i_peak = max(i_peak, abs(x[2]))
    settled = max(settled, abs(x[0] - target))
    return NominalMove(tf, u_peak, i_peak, abs(final[0] - target), settled, final[1])


@functools.lru_cache(maxsize=256)
def bound_of(
    params: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    dt: float,
    substeps: int,
) -> MinimumTime | None:
    """:func:`~hil.control.bound.minimum_time`, once per distinct move in a process; a similar
    move's answer (same plant, direction and distance to the millimetre) is its first guess."""
    similar = (params, limits, dt, round(target - x0[0], 3))
    bound = minimum_time(params, limits, x0, target, dt, substeps, guess=_HORIZONS.get(similar))
    if bound is not None:
        _HORIZONS[similar] = round(bound.time_s / dt)
    return bound


#: The last minimum-time horizon (periods) of moves alike (:func:`bound_of`).
_HORIZONS: dict[tuple[PlantParams, Limits, float, float], int] = {}


def fastest_feasible_tf(
    loop: NominalLoop,
    params: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    tolerance: float,
    bound_s: float,
    substeps: int = 20,
    minimum_time: bool = False,
) -> FastestTf | None:
    """The fastest feasible ``t_f`` of ``loop``, scanned up from ``bound_s`` (``None``: none
    below ``MAX_BOUND_RATIO`` times the bound)."""
    dt = loop.dt

    def ok(tf: float) -> bool:
        move = nominal_move(loop, params, limits, x0, target, tf, substeps, minimum_time)
        return move.feasible(limits, tolerance)

    step = max(SCAN_STEP * bound_s, dt)
    hi = max(bound_s, dt)
    if ok(hi):
        # The bound is arrival exactly at rest; the tolerance may let a move pass a little
        # sooner: scan down until it does not.
        lo = hi - step
        while lo > dt and ok(lo):
            hi, lo = lo, lo - step
        lo = max(lo, dt)
    else:
        coarse = max(COARSE_STEP * bound_s, dt)
        lo, hi = hi, hi + coarse
        while not ok(hi):
            lo, hi = hi, hi + coarse
            if hi > MAX_BOUND_RATIO * bound_s:
                return None
        # The first feasible point at the fine step, between the two coarse ones.
        fine = lo + step
        while fine < hi - 1e-12 and not ok(fine):
            lo, fine = fine, fine + step
        hi = min(fine, hi)
    while hi - lo > 1.5 * dt:
        mid = round(0.5 * (lo + hi) / dt) * dt
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return FastestTf(
        tf_s=round(hi / dt) * dt,
        resolution_s=dt,
        method=(
            f"scan from the physical bound in steps of {COARSE_STEP:.0%} then {SCAN_STEP:.0%} of it "
            f"to the boundary of feasibility, then bisection to {dt * 1e3:g} ms; feasible = within "
            f"the arrival tolerance at t_f and for {SETTLE_S:g} s after, clutch not slipping; of {loop.name}"
        ),
    )
