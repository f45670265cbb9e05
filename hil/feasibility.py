"""Is a move's ``t_f`` reachable within the supply and clutch limits, and what is the fastest?

The answer is for the paper's controller: the fast SDRE's nominal move (true state, no
noise, no saturation) on the full plant model. A ``t_f`` is feasible when that move's peak
voltage stays within ``supply_voltage`` and its peak current within ``clutch_current``.
Peak voltage falls monotonically as ``t_f`` grows, so the fastest feasible ``t_f`` is found
by bisection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.plant import Limits, PlantIntegrator, PlantParams
from hil.config import Move
from hil.controllers import FastSDRE

_MAX_TF = 120.0


@dataclass(frozen=True)
class NominalMove:
    """Peaks of a nominal move: voltage (V), current (A); and its final error (m)."""

    tf: float
    peak_voltage: float
    peak_current: float
    final_error: float

    def within(self, limits: Limits) -> bool:
        return self.peak_voltage <= limits.supply_voltage and self.peak_current <= limits.clutch_current


def nominal_move(
    controller: FastSDRE,
    params: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    tf: float,
    substeps: int = 20,
) -> NominalMove:
    """Simulate the unsaturated fast-SDRE move from ``x0`` to ``target`` in ``tf`` seconds."""
    dt = controller.dt
    free = Limits(limits.stroke_min - 1.0, limits.stroke_max + 1.0, np.inf, np.inf)
    plant = PlantIntegrator(params, free, dt, substeps)
    controller.plan(Move(0.0, target, tf), np.array(x0))
    x = x0
    u_peak = i_peak = 0.0
    for k in range(round(tf / dt)):
        u = controller.command(k * dt, np.array(x))
        u_peak = max(u_peak, abs(u))
        x = plant.step(x, u)
        i_peak = max(i_peak, abs(x[2]))
    return NominalMove(tf, u_peak, i_peak, abs(x[0] - target))


def fastest_feasible_tf(
    controller: FastSDRE,
    params: PlantParams,
    limits: Limits,
    x0: tuple[float, float, float],
    target: float,
    tf_guess: float,
    substeps: int = 20,
    rel_tol: float = 0.01,
) -> float | None:
    """Smallest ``t_f`` whose nominal move respects the limits (``None``: none below 120 s)."""

    def ok(tf: float) -> bool:
        return nominal_move(controller, params, limits, x0, target, tf, substeps).within(limits)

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
