"""Independent references for the plant: scipy's stiff solver on eq. (5), written here apart
from the model under test (no shared code with ``drivers.plant``)."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

TABLE1 = {
    "M": 0.25,
    "kf": 0.02,
    "Fc": 0.005,
    "Fm": 0.01,
    "alpha": 2.0,
    "beta": 1.4,
    "R": 9.75,
    "L": 2.4e-3,
    "ke": 0.75,
}


def open_loop_step(u: float, x0: float, t_end: float, p: dict[str, float] = TABLE1):
    """Fine-step solution of eq. (5) for a constant voltage from rest with zero current.

    At rest the mass sticks until ``|kf i|`` exceeds the breakaway force ``Fm``; with
    ``i(t) = u/R (1 - exp(-R t / L))`` that instant is closed form. From there the motion has
    one direction, ``sign(v) = sign(u)``, and Radau integrates the smooth ODE at tight
    tolerances. Returns a callable ``t -> [x, v, i]``.
    """
    M, kf, Fc, Fm, al, beta, R, L, ke = (
        p[k] for k in ("M", "kf", "Fc", "Fm", "alpha", "beta", "R", "L", "ke")
    )
    s = np.sign(u)
    t_slip = -L / R * np.log(1.0 - Fm * R / (kf * abs(u)))

    def rhs(t, y):
        _x, v, i = y
        fcm = Fc + (Fm - Fc) * np.exp(-al * abs(v))
        return [v, (kf * i - fcm * s - beta * v) / M, (u - ke * v - R * i) / L]

    i_slip = u / R * (1.0 - np.exp(-R * t_slip / L))
    sol = solve_ivp(
        rhs, [t_slip, t_end], [x0, 0.0, i_slip], method="Radau", rtol=1e-11, atol=1e-13, dense_output=True
    )

    def at(t):
        t = np.atleast_1d(t)
        out = sol.sol(np.maximum(t, t_slip))
        stuck = t < t_slip
        out[0, stuck] = x0
        out[1, stuck] = 0.0
        out[2, stuck] = u / R * (1.0 - np.exp(-R * t[stuck] / L))
        return out

    return at


def bang_bang_time(V: float, x0: float, i0: float, target: float, p: dict[str, float] = TABLE1) -> float:
    """Continuous-time minimum time of a move to rest by bang-bang voltage (full towards the
    target, then full back to brake), with scipy's Radau on eq. (5): the switch is found so
    that the speed reaches 0 exactly at the target. Friction opposes the (one-signed) motion.
    """
    from scipy.optimize import brentq

    M, kf, Fc, Fm, al, beta, R, L, ke = (
        p[k] for k in ("M", "kf", "Fc", "Fm", "alpha", "beta", "R", "L", "ke")
    )
    s = np.sign(target - x0)

    def rhs(u):
        def f(t, y):
            _x, v, i = y
            fcm = Fc + (Fm - Fc) * np.exp(-al * abs(v))
            return [v, (kf * i + s * -fcm - beta * v) / M, (u - ke * v - R * i) / L]

        return f

    def stop(t, y):
        return y[1]

    stop.terminal = True

    def end(t_switch):
        a = solve_ivp(rhs(s * V), [0, t_switch], [x0, 0.0, i0], method="Radau", rtol=1e-10, atol=1e-13)
        b = solve_ivp(
            rhs(-s * V),
            [t_switch, t_switch + 5.0],
            a.y[:, -1],
            method="Radau",
            rtol=1e-10,
            atol=1e-13,
            events=stop,
        )
        return b.t_events[0][0], b.y_events[0][0][0]

    t_switch = brentq(lambda ts: (end(ts)[1] - target) * s, 0.05, 10.0, xtol=1e-7)
    return end(t_switch)[0]


def shooting_optimum(
    p: dict[str, float], supply: float, Q, R: float, S, x0, target: float, tf: float, dt: float
) -> tuple[float, np.ndarray]:
    """Cost (7)'s minimum on the grid by single shooting: the nonlinear model (ZOH of the linear
    part, the friction of eq. (3) held over each period as a function of the period's speed),
    its exact gradient by the adjoint recursion, and L-BFGS-B with the supply as bounds; cold
    started from u = 0. A different method from the direct QPs under test; returns the cost on
    this model and the input."""
    import numba
    import scipy.linalg
    from scipy.optimize import minimize

    M, kf, Fc, Fm, al, beta, Rw, L, ke = (
        p[k] for k in ("M", "kf", "Fc", "Fm", "alpha", "beta", "R", "L", "ke")
    )
    A = np.array([[0, 1, 0], [0, -beta / M, kf / M], [0, -ke / L, -Rw / L]], dtype=float)
    big = np.zeros((5, 5))
    big[:3, :3] = A
    big[2, 3] = 1 / L  # u
    big[1, 4] = 1.0  # a held acceleration
    E = scipy.linalg.expm(big * dt)
    Ad, Bd, Ed = E[:3, :3].copy(), E[:3, 3].copy(), E[:3, 4].copy()
    N = round(tf / dt)
    e0 = np.asarray(x0, dtype=float) - np.array([target, 0.0, 0.0])
    Qd, Rd = np.asarray(Q, dtype=float) * dt, R * dt
    S = np.asarray(S, dtype=float)

    @numba.njit(cache=False)
    def cost_grad(w: np.ndarray) -> tuple[float, np.ndarray]:
        u = w * supply
        e = np.empty((N + 1, 3))
        dadv = np.empty(N)
        e[0] = e0
        J = 0.0
        for k in range(N):
            v = e[k, 1]
            s = np.sign(v)
            fcm = Fc + (Fm - Fc) * np.exp(-al * abs(v))
            a = -fcm * s / M
            dadv[k] = al * (Fm - Fc) * np.exp(-al * abs(v)) / M if v != 0.0 else 0.0
            J += 0.5 * (e[k] @ Qd @ e[k] + Rd * u[k] * u[k])
            e[k + 1] = Ad @ e[k] + Bd * u[k] + Ed * a
        J += 0.5 * e[N] @ S @ e[N]
        lam = S @ e[N]
        g = np.empty(N)
        for k in range(N - 1, -1, -1):
            g[k] = (Rd * u[k] + Bd @ lam) * supply
            jac = Ad.copy()
            jac[:, 1] += Ed * dadv[k]
            lam = Qd @ e[k] + jac.T @ lam
        return J, g

    res = minimize(
        cost_grad, np.zeros(N), jac=True, method="L-BFGS-B", bounds=[(-1.0, 1.0)] * N,
        options={"maxiter": 20000, "maxfun": 40000, "ftol": 1e-15, "gtol": 1e-12, "maxcor": 50},
    )  # fmt: skip
    return float(res.fun), res.x * supply
