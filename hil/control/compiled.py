"""Compiled (numba) parts of controllers that must plan a move inside one control period.

Imported by a controller when it is built, not by the registry's discovery: numba's own import
costs about 0.2 s, which a run with another controller does not pay.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from drivers.plant import stribeck_magnitude

_stribeck = numba.njit(cache=True)(stribeck_magnitude)


@numba.njit(cache=True)
def friction_feedforward(
    e0: np.ndarray,
    Ad: np.ndarray,
    Bd: np.ndarray,
    Ed: np.ndarray,
    K: np.ndarray,
    H: np.ndarray,
    P_next: np.ndarray,
    closed: np.ndarray,
    friction: np.ndarray,
    u_max: float,
    iterations: int,
    f: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba); tested through FrictionLQR against the optimum
    """The feedforward ``f`` (V) of the finite-horizon LQR with the friction of eq. (3) as a known
    disturbance ``d_k = Ed a(v_k)``, ``a = -Fcm(v) sign(v) / M`` (``friction``: Fc, Fm, alpha, M),
    along the move's own predicted closed loop: predict forward with the current ``f``, then
    ``f_k = Bd^T (P_{k+1} d_k + s_{k+1}) / H_k``, ``s_k = (Ad - Bd K_k)^T (P_{k+1} d_k + s_{k+1})``
    backward from ``s_N = 0`` (see ``hil.control.optimum.affine_terms``), ``iterations`` times."""
    N = f.shape[0]
    a = np.zeros(N)
    e = e0.copy()
    for _ in range(iterations):
        e[:] = e0
        for k in range(N):
            u = -(K[k, 0] * e[0] + K[k, 1] * e[1] + K[k, 2] * e[2]) - f[k]
            u = min(max(u, -u_max), u_max)
            v = e[1]
            a[k] = (
                -_stribeck(friction[0], friction[1], friction[2], v) * math.copysign(1.0, v) / friction[3]
                if v != 0.0
                else 0.0
            )
            nxt = Ad @ e + Bd * u + Ed * a[k]
            e[:] = nxt
        s0 = s1 = s2 = 0.0
        for k in range(N - 1, -1, -1):
            P = P_next[k]
            d0, d1, d2 = Ed[0] * a[k], Ed[1] * a[k], Ed[2] * a[k]
            g0 = P[0, 0] * d0 + P[0, 1] * d1 + P[0, 2] * d2 + s0
            g1 = P[1, 0] * d0 + P[1, 1] * d1 + P[1, 2] * d2 + s1
            g2 = P[2, 0] * d0 + P[2, 1] * d1 + P[2, 2] * d2 + s2
            f[k] = (Bd[0] * g0 + Bd[1] * g1 + Bd[2] * g2) / H[k]
            C = closed[k]
            s0 = C[0, 0] * g0 + C[1, 0] * g1 + C[2, 0] * g2
            s1 = C[0, 1] * g0 + C[1, 1] * g1 + C[2, 1] * g2
            s2 = C[0, 2] * g0 + C[1, 2] * g1 + C[2, 2] * g2
