"""Is a move's ``t_f`` reachable within the supply and clutch limits, and what is the fastest?

The answer is for the paper's controller: the fast SDRE's nominal move (true state, no
noise) on the full plant model, with the command saturated at ``supply_voltage`` as the
drive does. A ``t_f`` is feasible when that move arrives within ``tolerance`` of the target
at ``t_f`` and its current never exceeds ``clutch_current`` (the clutch would slip). The
unsaturated peak voltage is reported too: with the paper's weights it is often a
last-millisecond braking kick that saturation costs nothing, which is why feasibility is
judged on arrival rather than on peak voltage. Arrival error grows as ``t_f`` shrinks, so
the fastest feasible ``t_f`` is found by bisection.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from drivers.plant import Limits, PlantIntegrator, PlantParams
from hil.config import Move
from hil.control.controllers.fast_sdre import FastSDRE

_MAX_TF = 120.0


@dataclass(frozen=True)
class NominalMove:
    """A nominal move: peak demanded voltage (V), peak current (A), error at ``t_f`` (m)."""

    tf: float
    peak_voltage: float
    peak_current: float
    final_error: float

    def feasible(self, limits: Limits, tolerance: float) -> bool:
        return self.final_error <= tolerance and self.peak_current <= limits.clutch_current


def nominal_move(
    controller: FastSDRE,
    params: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    tf: float,
    substeps: int = 20,
) -> NominalMove:
    """Simulate the fast-SDRE move from ``x0`` to ``target`` in ``tf`` seconds, saturated."""
    dt = controller.dt
    # No clutch, so that a current beyond it is seen rather than clipped.
    plant = PlantIntegrator(params, dataclasses.replace(limits, clutch_current=np.inf), dt, substeps)
    controller.plan(Move(0.0, target, tf), np.array(x0))
    x = x0
    u_peak = i_peak = 0.0
    u_max = limits.supply_voltage
    for k in range(round(tf / dt)):
        u = controller.command(k * dt, np.array(x))
        u_peak = max(u_peak, abs(u))
        x = plant.step(x, min(max(u, -u_max), u_max))
        i_peak = max(i_peak, abs(x[2]))
    return NominalMove(tf, u_peak, i_peak, abs(x[0] - target))


def fastest_feasible_tf(
    controller: FastSDRE,
    params: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    tf_guess: float,
    tolerance: float,
    substeps: int = 20,
    rel_tol: float = 0.01,
) -> float | None:
    """Smallest feasible ``t_f`` to 1 % (``None``: none below 120 s)."""

    def ok(tf: float) -> bool:
        return nominal_move(controller, params, limits, x0, target, tf, substeps).feasible(limits, tolerance)

    lo, hi = 0.0, tf_guess
    while not ok(hi):
        lo, hi = hi, hi * 2.0
        if hi > _MAX_TF:
            return None
    lo = max(lo, 10 * controller.dt)
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi
