"""The batch path's compiled kernels (numba): one loop over the runs instead of a few dozen
numpy calls a period, for the parts of a period that every run takes.

Each kernel is the vectorised twin of a scalar method, with the same expressions in the same
order (numba, like Python, calls the C library's ``exp`` and ``tanh`` and does not fuse or
reorder floating-point operations), so a batch run is bit-for-bit or within rounding of the
same run on the protocol loop; ``tests/test_batch.py`` checks it to 1e-9. The plant's period
for one run (:func:`held_period`) also steps J*'s simulations and an identification
experiment's. Imported only where compiled code runs (the batch path, J*, an experiment's
simulation): numba's own import costs about 0.2 s, which a cached ``hil run`` does not pay.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from drivers.plant import ENERGY_TERMS, LEDGER_KEYS, V_STICK, held_step_values, stribeck_magnitude

#: Rows of the plant array that :func:`trial_steps` reads (one column per run).
PLANT_ROWS = (
    "M",
    "kf",
    "Fc",
    "Fm",
    "alpha",
    "R",
    "stroke_min",
    "stroke_max",
    "clutch",
    "decay",
    "gain",
    "tau",
    "e1",
    "e2",
)
_M, _KF, _FC, _FM, _ALPHA, _R, _SMIN, _SMAX, _CLUTCH, _DECAY, _GAIN, _TAU, _E1, _E2 = range(len(PLANT_ROWS))
_IMPACT = LEDGER_KEYS.index("impact")
_LOAD = LEDGER_KEYS.index("load")
_DELIVERED, _COPPER = ENERGY_TERMS.index("delivered"), ENERGY_TERMS.index("copper")
#: The plant's friction law, compiled from its one definition (for every compiled user).
stribeck = numba.njit(cache=True)(stribeck_magnitude)


@numba.njit(cache=True)
def _propagate(
    zoh: np.ndarray, r: int, x: float, v: float, i: float, u: float, a: float
) -> tuple[float, float, float]:
    """PlantIntegrator._propagate with run ``r``'s step (``zoh``: A by rows, then Bu, Ea)."""
    return (
        zoh[0, r] * x + zoh[1, r] * v + zoh[2, r] * i + zoh[9, r] * u + zoh[12, r] * a,
        zoh[3, r] * x + zoh[4, r] * v + zoh[5, r] * i + zoh[10, r] * u + zoh[13, r] * a,
        zoh[6, r] * x + zoh[7, r] * v + zoh[8, r] * i + zoh[11, r] * u + zoh[14, r] * a,
    )


@numba.njit(cache=True)
def _monomials(v: float, i: float, u: float, a: float) -> tuple[float, ...]:
    """The products ``z_j z_k`` (``j <= k``) of ``z = (v, i, u, a)``, in the order of the energy
    weights' coefficients (``drivers.batch._monomial_weights``)."""
    return (v * v, v * i, v * u, v * a, i * i, i * u, i * a, u * u, u * a, a * a)


@numba.njit(cache=True)
def _add_quadratic(
    totals: np.ndarray, r: int, coef: np.ndarray, v: float, i: float, u: float, a: float
) -> None:
    """EnergyLedger.smooth of a step of precomputed weights (``coef``: of the monomials of
    ``(v, i, u, a)``), added to run ``r``'s totals."""
    m = _monomials(v, i, u, a)
    for t in range(coef.shape[0]):
        value = 0.0
        for p in range(10):
            value += coef[t, p, r] * m[p]
        totals[t, r] += value


@numba.njit(cache=True)
def _add_monomials(moments: np.ndarray, r: int, v: float, i: float, u: float, a: float) -> None:
    """The monomials of ``(v, i, u, a)`` added to run ``r``'s sums: a period's energy is its
    weights times them, so many periods' is the weights times their sums (10 additions a
    period instead of 50 products, and a fifth of the memory)."""
    m = _monomials(v, i, u, a)
    for p in range(10):
        moments[p, r] += m[p]


@numba.njit(cache=True)
def _impact(totals: np.ndarray, r: int, M: float, v_before: float, v_after: float) -> None:
    """EnergyLedger.impact of run ``r``: speed taken away at once."""
    totals[_IMPACT, r] += 0.5 * M * (v_before * v_before - v_after * v_after)


@numba.njit(cache=True)
def _add_terms(totals: np.ndarray, r: int, values: np.ndarray) -> None:
    """The energy terms of a fractional step (:func:`_held`'s ``values[3:]``) to run ``r``'s totals."""
    for t in range(5):
        totals[t, r] += values[3 + t]


@numba.njit(cache=True)
def _stuck_energy(
    totals: np.ndarray, r: int, R: float, T: float, e1: float, e2: float, h: float, i0: float, u: float
) -> None:
    """EnergyLedger.stuck of run ``r``: ``L i' = u - R i`` over ``h`` in closed form (``T = L/R``,
    ``e1, e2 = -expm1(-h/T), -expm1(-2h/T)``)."""
    a = u / R
    d = i0 - a
    int_i = a * h + d * T * e1
    int_i2 = a * a * h + 2 * a * d * T * e1 + d * d * T / 2 * e2
    totals[_DELIVERED, r] += u * int_i
    totals[_COPPER, r] += R * int_i2


@numba.njit(cache=True)
def trial_steps(
    x: np.ndarray,
    v: np.ndarray,
    i: np.ndarray,
    u: np.ndarray,
    enabled: np.ndarray,
    load: np.ndarray,
    plant: np.ndarray,
    zoh: np.ndarray,
    moments: np.ndarray,
    totals: np.ndarray,
    dt: float,
    events: np.ndarray,
) -> int:  # pragma: no cover - compiled (numba); its results are tested against PlantIntegrator's
    """PlantIntegrator's full-period trials for every run, in place: ``_stuck_step`` (at rest
    or braked, staying put) and ``_smooth_step`` (sliding, touching no event), with the same
    expressions in the same order, and their energy (EnergyLedger.impact/stuck into ``totals``;
    EnergyLedger.smooth as the sums of its monomials, ``moments``, which the period's weights,
    the same every period, turn into energy when it is reported). Runs that pass neither are
    listed in ``events``; returns how many."""
    count = 0
    for r in range(x.shape[0]):
        xr, vr, ir, ur, lr = x[r], v[r], i[r], u[r], load[r]
        braked = not enabled[r]
        clutch = plant[_CLUTCH, r]
        if braked or abs(vr) <= V_STICK:
            i_next = plant[_DECAY, r] * ir + plant[_GAIN, r] * ur
            stays = True
            if not braked:
                for current in (ir, i_next):
                    force = plant[_KF, r] * min(max(current, -clutch), clutch) - lr
                    held = (xr <= plant[_SMIN, r] and force <= 0.0) or (
                        xr >= plant[_SMAX, r] and force >= 0.0
                    )
                    if abs(force) > plant[_FM, r] and not held:
                        stays = False
            if stays:
                _impact(totals, r, plant[_M, r], vr, 0.0)
                _stuck_energy(
                    totals, r, plant[_R, r], plant[_TAU, r], plant[_E1, r], plant[_E2, r], dt, ir, ur
                )
                v[r] = 0.0
                i[r] = i_next
                continue
        elif abs(ir) <= clutch:
            friction = stribeck(plant[_FC, r], plant[_FM, r], plant[_ALPHA, r], vr)
            accel = -(friction * math.copysign(1.0, vr) + lr) / plant[_M, r]
            nx, nv, ni = _propagate(zoh, r, xr, vr, ir, ur, accel)
            if nv * vr > 0.0 and abs(ni) <= clutch and plant[_SMIN, r] < nx < plant[_SMAX, r]:
                _add_monomials(moments, r, vr, ir, ur, accel)
                totals[_LOAD, r] += lr * (nx - xr)
                x[r], v[r], i[r] = nx, nv, ni
                continue
        events[count] = r
        count += 1
    return count


#: Rows of the event steps' own plant array (:func:`event_steps`), one column per run.
EVENT_ROWS = ("L", "h", "decay", "gain", "substeps")
_L, _H, _SUB_DECAY, _SUB_GAIN, _SUBSTEPS = range(len(EVENT_ROWS))


@numba.njit(cache=True)
def _held(ab: np.ndarray, coefficients: np.ndarray, h: float, z: np.ndarray) -> np.ndarray:
    # A fractional step's one exponential: scipy's expm, in the object mode (the same call as
    # PlantIntegrator's, so the same numbers).
    with numba.objmode(out="float64[::1]"):
        out = held_step_values(ab, coefficients, h, z)
    return out


@numba.njit(cache=True)
def _event_stuck_energy(
    totals: np.ndarray, r: int, R: float, L: float, h: float, i0: float, u: float
) -> None:
    """:func:`_stuck_energy` over a (sub-)step of any length ``h``."""
    T = L / R
    _stuck_energy(totals, r, R, T, -math.expm1(-h / T), -math.expm1(-2 * h / T), h, i0, u)


@numba.njit(cache=True)
def _breakaway_time(plant: np.ndarray, r: int, L: float, i0: float, u: float, load: float, h: float) -> float:
    """PlantIntegrator._breakaway_time of run ``r`` (-1: none within ``h``)."""
    kf, Fm, R = plant[_KF, r], plant[_FM, r], plant[_R, r]
    a = u / R
    best = -1.0
    for sign in (1.0, -1.0):
        i_star = (load + sign * Fm) / kf if kf else math.inf
        if abs(i_star) > plant[_CLUTCH, r] or i0 == a:
            continue
        ratio = (i_star - a) / (i0 - a)
        if 0.0 < ratio <= 1.0:
            t = -L / R * math.log(ratio)
            if t <= h and (best < 0.0 or t < best):
                best = t
    return best


@numba.njit(cache=True)
def _event_sub_step(
    r: int,
    pos: float,
    v: float,
    i: float,
    u: float,
    load: float,
    braked: bool,
    model: Any,
    totals: np.ndarray,
    z: np.ndarray,
) -> tuple[float, float, float]:
    """PlantIntegrator._event_step of run ``r`` over one sub-step, with its ledger: its
    recursion (a breakaway, the rest of a sub-step after a stop at zero) as a loop over what is
    left of the sub-step (``fractional``: a length of its own, integrated by :func:`_held`).
    ``model``: the arrays of :func:`event_steps`; ``z``: work space for ``(x, v, i, u, a)``."""
    plant, event_plant, sub_zoh, sub_coef, held_ab, held_coefficients = model
    M, kf, Fm, clutch = plant[_M, r], plant[_KF, r], plant[_FM, r], plant[_CLUTCH, r]
    smin, smax, R, L = plant[_SMIN, r], plant[_SMAX, r], plant[_R, r], event_plant[_L, r]
    h = event_plant[_H, r]
    fractional = False
    breakaway = 0.0
    held = z  # (its type; each fractional step sets it)
    while True:
        if fractional:
            decay = math.exp(-R * h / L)
            gain = (1.0 - decay) / R
        else:
            decay, gain = event_plant[_SUB_DECAY, r], event_plant[_SUB_GAIN, r]
        i_tx = min(max(i, -clutch), clutch)
        drive_force = kf * i_tx - load
        at_min = pos <= smin and drive_force <= 0.0
        at_max = pos >= smax and drive_force >= 0.0
        if braked or at_min or at_max:
            _impact(totals, r, M, v, 0.0)
            _event_stuck_energy(totals, r, R, L, h, i, u)
            return pos, 0.0, decay * i + gain * u
        if not breakaway and abs(v) <= V_STICK and abs(drive_force) <= Fm:
            tau = _breakaway_time(plant, r, L, i, u, load, h)
            _impact(totals, r, M, v, 0.0)
            _event_stuck_energy(totals, r, R, L, h if tau < 0.0 else tau, i, u)
            if tau < 0.0:
                return pos, 0.0, decay * i + gain * u
            a = u / R
            i_tau = a + (i - a) * math.exp(-R * tau / L)
            breakaway = math.copysign(1.0, (a - i) * kf)
            h, fractional, v, i = h - tau, True, 0.0, i_tau
            continue
        if breakaway:
            direction, v = breakaway, 0.0
        elif abs(v) <= V_STICK:
            direction = math.copysign(1.0, drive_force)
            _impact(totals, r, M, v, 0.0)
            v = 0.0
        else:
            direction = math.copysign(1.0, v)
        clutch_slip = kf * (i - i_tx)
        accel = -(stribeck(plant[_FC, r], Fm, plant[_ALPHA, r], v) * direction + load + clutch_slip) / M
        z[0], z[1], z[2], z[3], z[4] = pos, v, i, u, accel
        if fractional:
            held = _held(held_ab[r], held_coefficients[:, r], h, z)
            pos_n, v_n, i_n = held[0], held[1], held[2]
        else:
            pos_n, v_n, i_n = _propagate(sub_zoh, r, pos, v, i, u, accel)
        if v_n * direction < 0.0:
            theta = v / (v - v_n) if v else 1.0
            if theta < 1.0 and h * (1.0 - theta) >= 1e-9:
                part = _held(held_ab[r], held_coefficients[:, r], theta * h, z)
                totals[_LOAD, r] += load * (part[0] - pos)
                _add_terms(totals, r, part)
                _impact(totals, r, M, part[1], 0.0)
                h, fractional, breakaway = (1.0 - theta) * h, True, 0.0
                pos, v, i = part[0], 0.0, part[2]
                continue
            v_stop = 0.0
        else:
            v_stop = v_n
        v_end = v_stop
        totals[_LOAD, r] += load * (pos_n - pos)  # (the path before an end stop)
        if fractional:
            _add_terms(totals, r, held)
        else:
            _add_quadratic(totals, r, sub_coef, v, i, u, accel)
        if pos_n <= smin:
            pos_n, v_end = smin, max(v_stop, 0.0)
        elif pos_n >= smax:
            pos_n, v_end = smax, min(v_stop, 0.0)
        _impact(totals, r, M, v_n, v_end)
        return pos_n, v_end, i_n


@numba.njit(cache=True)
def event_steps(
    count: int, events: np.ndarray, before: Any, drives: Any, model: Any, totals: np.ndarray
) -> None:  # pragma: no cover - compiled (numba); its results are tested against PlantIntegrator's
    """PlantIntegrator.step of the runs whose full-period trials failed (the first ``count``
    of ``events``), from their state before the step (``before``: the arrays ``x, v, i``): the
    period in its sub-steps, each through the events (:func:`_event_sub_step`), with the
    energies. ``drives``: the arrays ``x, v, i`` (stepped in place), ``u, enabled, load`` (as
    :func:`trial_steps`'); ``model``: the arrays ``(plant, event_plant, sub_zoh, sub_coef, held_ab,
    held_coefficients)``: :data:`PLANT_ROWS`, :data:`EVENT_ROWS`, the sub-step's ZOH (as
    :func:`trial_steps`' ``zoh``) and energy weights (as :func:`_add_quadratic`'s ``coef``),
    and each run's held-input matrix and energy factors (``drivers.plant.held_step_values``)."""
    x0, v0, i0 = before
    x, v, i, u, enabled, load = drives
    event_plant = model[1]
    z = np.empty(5)
    for n in range(count):
        r = events[n]
        pos, vr, ir = x0[r], v0[r], i0[r]
        for _ in range(int(event_plant[_SUBSTEPS, r])):
            pos, vr, ir = _event_sub_step(r, pos, vr, ir, u[r], load[r], not enabled[r], model, totals, z)
        x[r], v[r], i[r] = pos, vr, ir


@numba.njit(cache=True)
def held_period(voltage: float, period: Any, before: Any) -> None:  # pragma: no cover - compiled
    """PlantIntegrator.step of run 0 for one period under ``voltage`` (V, held): the full-period
    trials (:func:`trial_steps`) and, where they fail, the events (:func:`event_steps`).
    ``period``: ``(drives, plant, zoh, moments, totals, dt, events, model)``, those kernels'
    arguments (stepped in place); ``before``: three 1-arrays, for the state before the step."""
    drives, plant, zoh, moments, totals, dt, events, model = period
    x, v, i, u, enabled, load = drives
    u[0] = voltage
    before[0][0], before[1][0], before[2][0] = x[0], v[0], i[0]
    count = trial_steps(x, v, i, u, enabled, load, plant, zoh, moments, totals, dt, events)
    if count:
        event_steps(count, events, before, drives, model, totals)


@numba.njit(cache=True)
def held_steps(
    voltages: np.ndarray, period: Any, states: np.ndarray
) -> None:  # pragma: no cover - compiled (numba); its results are tested against PlantIntegrator's
    """:func:`held_period` once for each of ``voltages`` (V, each held a period); ``states``
    ``(len(voltages) + 1, 3)``: the state ``(x, v, i)`` before the first period and after each."""
    x, v, i = period[0][0], period[0][1], period[0][2]
    before = (np.empty(1), np.empty(1), np.empty(1))
    states[0, 0], states[0, 1], states[0, 2] = x[0], v[0], i[0]
    for k in range(voltages.shape[0]):
        held_period(voltages[k], period, before)
        states[k + 1, 0], states[k + 1, 1], states[k + 1, 2] = x[0], v[0], i[0]


@numba.njit(cache=True)
def kf_predict(
    x: np.ndarray,
    v: np.ndarray,
    i: np.ndarray,
    u: np.ndarray,
    F: np.ndarray,
    Bu: np.ndarray,
    Ea: np.ndarray,
    friction: np.ndarray,
    decay: np.ndarray,
    braked: np.ndarray,
    since_update: np.ndarray,
    updates: np.ndarray,
    last: np.ndarray,
    unsupported: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba)
    """LinearKF.predict of every run, in place: ``x <- F x + B u + E a(v)`` with the friction
    input ``a = -Fcm(v) tanh(v / 1 mm/s) / M`` (``friction``: rows Fc, Fm, alpha, M); braked:
    the stroke held, the current decaying. A run predicted twice without an update while its
    gain schedule (``updates`` of ``last + 1`` rows) still runs is marked ``unsupported``."""
    for r in range(x.shape[0]):
        if braked[r]:
            v[r] = 0.0
            i[r] = i[r] * decay[r]
            continue
        if since_update[r] > 0 and updates[r] <= last[r]:
            unsupported[r] = True
        xr, vr, ir, ur = x[r], v[r], i[r], u[r]
        a = (
            -stribeck(friction[0, r], friction[1, r], friction[2, r], vr)
            * math.tanh(vr * 1e3)
            / friction[3, r]
        )
        x[r] = F[0, r] * xr + F[1, r] * vr + F[2, r] * ir + Bu[0, r] * ur + Ea[0, r] * a
        v[r] = F[3, r] * xr + F[4, r] * vr + F[5, r] * ir + Bu[1, r] * ur + Ea[1, r] * a
        i[r] = F[6, r] * xr + F[7, r] * vr + F[8, r] * ir + Bu[2, r] * ur + Ea[2, r] * a
        since_update[r] += 1


@numba.njit(cache=True)
def kf_update(
    x: np.ndarray,
    v: np.ndarray,
    i: np.ndarray,
    z: np.ndarray,
    use: np.ndarray,
    braked: np.ndarray,
    gains: np.ndarray,
    offset: np.ndarray,
    last: np.ndarray,
    updates: np.ndarray,
    since_update: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba)
    """LinearKF.update of every run, in place, with the gain of its schedule position (``gains``
    rows from ``offset``; the last row once converged); braked: the position only."""
    for r in range(x.shape[0]):
        if not use[r]:
            continue
        row = offset[r] + min(updates[r], last[r])
        y = z[r] - x[r]
        x[r] = x[r] + gains[row, 0] * y
        if braked[r]:
            continue
        v[r] = v[r] + gains[row, 1] * y
        i[r] = i[r] + gains[row, 2] * y
        updates[r] += 1
        since_update[r] = 0


@numba.njit(cache=True)
def drive_read(
    x: np.ndarray,
    i: np.ndarray,
    plant: np.ndarray,
    noise_std: np.ndarray,
    resolution: np.ndarray,
    current_noise_std: np.ndarray,
    flags: np.ndarray,
    noise: np.ndarray,
    used: np.ndarray,
    position: np.ndarray,
    current: np.ndarray,
    overcurrent: np.ndarray,
    end_stop: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba)
    """SimulatedDrive.read for every run: the position with its noise (the run's next value of
    ``noise``, a column per run) and quantisation, then the current with its noise (NaN where
    not measured; ``flags`` per run: noisy, quantised, measures current), and the fault bits."""
    last_value = noise.shape[0] - 1
    for r in range(x.shape[0]):
        overcurrent[r] = abs(i[r]) > plant[_CLUTCH, r]
        end_stop[r] = x[r] <= plant[_SMIN, r] or x[r] >= plant[_SMAX, r]
        p = x[r]
        if flags[r, 0]:
            p = x[r] + noise_std[r] * noise[used[r], r]
            used[r] += 1
        if flags[r, 1]:
            p = np.rint(p / resolution[r]) * resolution[r]
        position[r] = p
        if flags[r, 2]:
            current[r] = i[r] + current_noise_std[r] * noise[min(used[r], last_value), r]
            used[r] += 1
        else:
            current[r] = np.nan


@numba.njit(cache=True)
def saturate(
    voltage: np.ndarray, supply: np.ndarray, enabled: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled (numba)
    """SimulatedDrive.command for every run, into ``out``: saturated to the supply, 0 V where
    disabled."""
    for r in range(voltage.shape[0]):
        out[r] = min(max(voltage[r], -supply[r]), supply[r]) if enabled[r] else 0.0


@numba.njit(cache=True)
def gain_command(
    t: float,
    dt: float,
    t_end: np.ndarray,
    active: np.ndarray,
    offset: np.ndarray,
    last: np.ndarray,
    stack: np.ndarray,
    hold: np.ndarray,
    target: np.ndarray,
    x: np.ndarray,
    v: np.ndarray,
    i: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba)
    """FastSDRE.command of every run: the gain of the time-to-go from the run's table
    (``stack`` rows from ``offset``), the holding gain after t_f, 0 V before the first move."""
    for r in range(x.shape[0]):
        if not active[r]:
            out[r] = 0.0
            continue
        to_go = t_end[r] - t
        if to_go > -0.5 * dt:
            row = offset[r] + min(int(np.rint(to_go / dt)), last[r])
            g0, g1, g2 = stack[row, 0], stack[row, 1], stack[row, 2]
        else:
            g0, g1, g2 = hold[r, 0], hold[r, 1], hold[r, 2]
        out[r] = -(g0 * (x[r] - target[r]) + g1 * v[r] + g2 * i[r])


@numba.njit(cache=True)
def use_samples(
    z: np.ndarray,
    x_pred: np.ndarray,
    gate: np.ndarray,
    limit: np.ndarray,
    braked: np.ndarray,
    implausible: np.ndarray,
    rejected: np.ndarray,
    reacquired: np.ndarray,
    ring: np.ndarray,
    used: np.ndarray,
    use: np.ndarray,
    reacquire: np.ndarray,
    persistent: np.ndarray,
) -> bool:  # pragma: no cover - compiled (numba)
    """Supervisor.use_measurement of every run (every sample new): ``use``, ``reacquire``, and
    ``persistent`` (a sensor fault, where not braked); returns whether any sample was not used."""
    window = ring.shape[0]
    rejects = False
    for r in range(z.shape[0]):
        zr = z[r]
        use[r] = reacquire[r] = persistent[r] = False
        if not math.isfinite(zr):
            rejected[r] += 1
            rejects = True
            continue
        if abs(zr - x_pred[r]) > gate[r]:
            rejects = True
            implausible[r] += 1
            rejected[r] += 1
            if braked[r] and implausible[r] >= limit[r]:
                implausible[r] = 0
                reacquired[r] += 1
                reacquire[r] = use[r] = True
            elif implausible[r] > limit[r] and not braked[r]:
                persistent[r] = True
            continue
        implausible[r] = 0
        ring[used[r] % window, r] = zr
        used[r] += 1
        use[r] = True
    return rejects


@numba.njit(cache=True)
def plant_checks(
    braked: np.ndarray,
    overcurrent: np.ndarray,
    end_stop: np.ndarray,
    current: np.ndarray,
    u: np.ndarray,
    supply: np.ndarray,
    clutch: np.ndarray,
    fraction: np.ndarray,
    motion: np.ndarray,
    pushing: np.ndarray,
    ring: np.ndarray,
    used: np.ndarray,
    verdict: np.ndarray,
    moved: np.ndarray,
) -> bool:  # pragma: no cover - compiled (numba)
    """Supervisor.check_plant of the runs not braked: ``verdict`` 1 a drive fault bit, 2 an
    overcurrent, 3 a stall (``moved``: the stroke's span in the window); returns whether any."""
    window = ring.shape[0]
    found = False
    for r in range(u.shape[0]):
        verdict[r] = 0
        if braked[r]:
            continue
        if overcurrent[r] or end_stop[r]:
            verdict[r] = 1
            found = True
            continue
        if abs(current[r]) > clutch[r]:
            verdict[r] = 2
            found = True
            continue
        if abs(u[r]) >= fraction[r] * supply[r]:
            pushing[r] += 1
        else:
            pushing[r] = 0
        if pushing[r] >= window and used[r] >= window:
            low = high = ring[0, r]
            for w in range(1, window):
                low = min(low, ring[w, r])
                high = max(high, ring[w, r])
            if high - low < motion[r]:
                verdict[r] = 3
                moved[r] = high - low
                found = True
    return found


@numba.njit(cache=True)
def envelope(
    u: np.ndarray,
    v_hat: np.ndarray,
    x_hat: np.ndarray,
    supply: np.ndarray,
    ke: np.ndarray,
    span: np.ndarray,
    soft_min: np.ndarray,
    soft_max: np.ndarray,
    braked: np.ndarray,
    clamps: np.ndarray,
    out: np.ndarray,
) -> bool:  # pragma: no cover - compiled (numba)
    """Supervisor.envelope of the runs not braked (0 V for the others); returns whether a
    command was not a finite number (0 V there too)."""
    bad = False
    for r in range(u.shape[0]):
        ur = u[r]
        if braked[r] or not math.isfinite(ur):
            bad = bad or not braked[r]
            out[r] = 0.0
            continue
        back_emf = ke[r] * v_hat[r] if math.isfinite(v_hat[r]) else 0.0
        low = back_emf - span[r]
        if low < -supply[r]:
            low = -supply[r]
        high = back_emf + span[r]
        if high > supply[r]:
            high = supply[r]
        if x_hat[r] >= soft_max[r] and high > 0.0:
            high = 0.0
        if x_hat[r] <= soft_min[r] and low < 0.0:
            low = 0.0
        if low > high:
            low = high = 0.0
        clamped = low if ur < low else high if ur > high else ur
        if clamped != ur:
            clamps[r] += 1
        out[r] = clamped
    return bad
