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
