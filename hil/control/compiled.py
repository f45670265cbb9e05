"""Compiled (numba) parts of controllers that must plan a move inside one control period.

Imported by a controller when it is built, not by the registry's discovery: numba's own import
costs about 0.2 s, which a run with another controller does not pay.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numba.extending import overload

from drivers.kernels import stribeck


def run_command(
    tables: tuple[np.ndarray, ...],
    t: float,
    dt: float,
    x: np.ndarray,
    v: np.ndarray,
    i: np.ndarray,
    out: np.ndarray,
) -> None:
    """A batch controller's command in compiled code, ``kernel(t, dt, *tables, x, v, i, out)``,
    found by the types of its ``tables`` (:func:`register_command`). A compiled caller that took
    the kernel as an argument could not be cached by numba; this one is."""
    raise TypeError("run_command is called from compiled code only")


#: The registered kernels, by the dtypes and dimensions of their tables.
_COMMANDS: dict[tuple[tuple[str, int], ...], Callable[..., None]] = {}


def _spec(types: Any) -> tuple[tuple[str, int], ...]:
    return tuple((str(a.dtype), a.ndim) for a in types)


def register_command(kernel: Callable[..., None], tables: tuple[np.ndarray, ...]) -> None:
    """Make ``kernel`` the :func:`run_command` of tables like ``tables`` (once per kernel).

    Raises
    ------
    ValueError
        Another kernel has tables of the same types: give one of them another table.
    """
    spec = _spec(numba.typeof(a) for a in tables)
    known = _COMMANDS.get(spec)
    if known is kernel:
        return
    if known is not None:
        raise ValueError(f"{kernel.__name__} and {known.__name__} have tables of the same types")
    _COMMANDS[spec] = kernel

    @overload(run_command)
    def _typed(tables: Any, t: Any, dt: Any, x: Any, v: Any, i: Any, out: Any) -> Any:
        if not isinstance(tables, numba.types.BaseTuple) or _spec(tables) != spec:
            return None

        def command(tables: Any, t: Any, dt: Any, x: Any, v: Any, i: Any, out: Any) -> None:
            kernel(t, dt, *tables, x, v, i, out)

        return command


@numba.njit(cache=True)
def affine_backward(
    d: np.ndarray, Bd: np.ndarray, H: np.ndarray, P_next: np.ndarray, closed: np.ndarray, f: np.ndarray
) -> None:  # pragma: no cover - compiled (numba)
    """The feedforward ``f_k`` of the finite-horizon LQR with a known disturbance ``d_k``
    (``e_{k+1} = Ad e_k + Bd u_k + d_k``): ``g = P_{k+1} d_k + s_{k+1}``, ``f_k = Bd^T g / H_k``,
    ``s_k = (Ad - Bd K_k)^T g``, backward from ``s_N = 0`` (the tables of
    ``hil.control.riccati.riccati_gains``)."""
    s0 = s1 = s2 = 0.0
    for k in range(f.shape[0] - 1, -1, -1):
        # (3x3 products written out: numba's @ on small arrays goes through BLAS, 10x slower)
        P, C = P_next[k], closed[k]
        d0, d1, d2 = d[k, 0], d[k, 1], d[k, 2]
        g0 = P[0, 0] * d0 + P[0, 1] * d1 + P[0, 2] * d2 + s0
        g1 = P[1, 0] * d0 + P[1, 1] * d1 + P[1, 2] * d2 + s1
        g2 = P[2, 0] * d0 + P[2, 1] * d1 + P[2, 2] * d2 + s2
        f[k] = (Bd[0] * g0 + Bd[1] * g1 + Bd[2] * g2) / H[k]
        s0 = C[0, 0] * g0 + C[1, 0] * g1 + C[2, 0] * g2
        s1 = C[0, 1] * g0 + C[1, 1] * g1 + C[2, 1] * g2
        s2 = C[0, 2] * g0 + C[1, 2] * g1 + C[2, 2] * g2


@numba.njit(cache=True)
def _step(
    Ad: np.ndarray, Bd: np.ndarray, e: np.ndarray, u: float, d: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover
    """``out = Ad e + Bd u + d`` (3-vectors), written out."""
    e0, e1, e2 = e[0], e[1], e[2]
    for j in range(3):
        out[j] = Ad[j, 0] * e0 + Ad[j, 1] * e1 + Ad[j, 2] * e2 + Bd[j] * u + d[j]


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
    :func:`affine_backward` for the predicted ``d``, ``iterations`` times."""
    N = f.shape[0]
    a = np.zeros(N)
    d = np.zeros((N, 3))
    e = e0.copy()
    for _ in range(iterations):
        e[:] = e0
        for k in range(N):
            u = -(K[k, 0] * e[0] + K[k, 1] * e[1] + K[k, 2] * e[2]) - f[k]
            u = min(max(u, -u_max), u_max)
            v = e[1]
            a[k] = (
                -stribeck(friction[0], friction[1], friction[2], v) * math.copysign(1.0, v) / friction[3]
                if v != 0.0
                else 0.0
            )
            d[k, 0], d[k, 1], d[k, 2] = Ed[0] * a[k], Ed[1] * a[k], Ed[2] * a[k]
            _step(Ad, Bd, e, u, d[k], e)
        affine_backward(d, Bd, H, P_next, closed, f)


@numba.njit(cache=True)
def affine_lqr(
    e0: np.ndarray,
    Ad: np.ndarray,
    Bd: np.ndarray,
    K: np.ndarray,
    H: np.ndarray,
    P_next: np.ndarray,
    closed: np.ndarray,
    d: np.ndarray,
    u: np.ndarray,
    e: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba); tested through J* against its references
    """The LQR with a known disturbance ``d`` (``(N, 3)``): :func:`affine_backward`, then
    ``u_k = -K_k e_k - f_k`` and ``e`` forward."""
    N = u.shape[0]
    f = np.empty(N)
    affine_backward(d, Bd, H, P_next, closed, f)
    e[0] = e0
    for k in range(N):
        u[k] = -(K[k, 0] * e[k, 0] + K[k, 1] * e[k, 1] + K[k, 2] * e[k, 2]) - f[k]
        _step(Ad, Bd, e[k], u[k], d[k], e[k + 1])


@numba.njit(cache=True)
def friction_lqr_command(
    t: float,
    dt: float,
    active: np.ndarray,
    nominal: np.ndarray,
    t_start: np.ndarray,
    length: np.ndarray,
    gain_row: np.ndarray,
    gains: np.ndarray,
    hold: np.ndarray,
    target: np.ndarray,
    feed: np.ndarray,
    path: np.ndarray,
    x: np.ndarray,
    v: np.ndarray,
    i: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba); its results are tested against FrictionLQR's
    """FrictionLQR.command of every run, with its expressions in their order: in the move
    ``u = -K e - f`` (``feed``: ``f``), or along a minimum-time plan ``u = u* - K (x - x*)``
    (``feed``: ``u*``, ``path``: ``x*``); after it ``-K_hold e``; 0 V before the first move."""
    for r in range(x.shape[0]):
        if not active[r]:
            out[r] = 0.0
            continue
        e0, e1, e2 = x[r] - target[r], v[r] - 0.0, i[r] - 0.0
        k = int(np.rint((t - t_start[r]) / dt))
        if 0 <= k < length[r]:
            g = gain_row[r] + k
            if nominal[r]:
                d0, d1, d2 = x[r] - path[r, k, 0], v[r] - path[r, k, 1], i[r] - path[r, k, 2]
                out[r] = feed[r, k] - (gains[g, 0] * d0 + gains[g, 1] * d1 + gains[g, 2] * d2)
            else:
                out[r] = -(gains[g, 0] * e0 + gains[g, 1] * e1 + gains[g, 2] * e2) - feed[r, k]
        else:
            out[r] = -(hold[r, 0] * e0 + hold[r, 1] * e1 + hold[r, 2] * e2)
