"""The identification experiment's closed loop in compiled code (numba): the PD of
:class:`hil.ident.experiment.PDController` a period, the plant's step in between
(:func:`drivers.kernels.held_period`, the integrator's own physics). An output-error fit
simulates the experiment a few hundred times (218 on ``ident-excitation``); the plant's step in
Python was most of the fit's time."""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

from drivers.kernels import held_period


@numba.njit(cache=True)
def pd_steps(
    reference: np.ndarray, gains: Any, q_prev: float, period: Any, states: np.ndarray, voltages: np.ndarray
) -> None:  # pragma: no cover - compiled (numba); tested against the integrator's steps in Python
    """Each period ``k``: ``u = kp kv (r[k] - q) - kv (q - q_prev) / dt``, saturated at
    ``+-saturation`` (V), held a period by :func:`drivers.kernels.held_period`.

    ``gains``: ``(kp kv, kv, saturation, dt)``; ``q_prev``: the position the FIR saw the period
    before the first (m); ``period``: as :func:`~drivers.kernels.held_period`'s, run 0 at the
    start; ``states`` ``(len(reference) + 1, 3)`` and ``voltages`` ``(len(reference),)``: filled
    with the state before the first period and after each, and each period's command."""
    kp_kv, kv, saturation, dt = gains
    x, v, i = period[0][0], period[0][1], period[0][2]
    before = (np.empty(1), np.empty(1), np.empty(1))
    states[0, 0], states[0, 1], states[0, 2] = x[0], v[0], i[0]
    for k in range(reference.shape[0]):
        q = x[0]
        u = kp_kv * (reference[k] - q) - kv * ((q - q_prev) / dt)
        u = min(max(u, -saturation), saturation)
        q_prev = q
        voltages[k] = u
        held_period(u, period, before)
        states[k + 1, 0], states[k + 1, 1], states[k + 1, 2] = x[0], v[0], i[0]
