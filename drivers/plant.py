"""The actuator model of the paper: a DC motor driving a screw, with Stribeck friction.

State ``x = [x1, x2, x3] = [position (m), speed (m/s), current (A)]`` (eq. 6), input the
terminal voltage ``u`` (V). Continuous dynamics (eq. 1-5)::

    M x2' = kf x3 - Ffric(x2) - F_load            (1), (2)
    Ffric(v) = (Fc + (Fm - Fc) exp(-alpha |v|)) sign(v) + beta v      (3)
    L x3' = u - R x3 - ke x2                       (4)

One model, many users: the simulated drive, the drive emulator, the estimators' process
models, validation and identification all call these functions.

Integration between control instants
------------------------------------
The linear part ``(A1, B)`` is discretised exactly (zero-order hold, ``expm`` of the augmented
matrix), so the 0.25 ms electrical time constant is resolved at any step size. The Coulomb /
Stribeck part is a force held constant over a step; it varies with ``exp(-alpha |v|)`` and so
changes by less than ``alpha (Fm - Fc) |dv|`` over a step, which is negligible.

``sign(v)`` at ``v = 0`` is handled by a Karnopp stick/slip switch: while ``|v| <= v_stick``
and the driving force is no larger than the breakaway force ``Fm``, the mass is *stuck*
(speed exactly 0, friction balances the drive force) and only the current evolves. A step in
which speed would cross zero ends the crossing at ``v = 0`` and lets the switch decide the
next sub-step. Steps that touch a non-smooth event (sticking, a zero crossing, an end stop,
the slip clutch) are redone in ``substeps`` sub-steps, so the event is located to within
``dt / substeps``. There is no chattering and no step-size collapse: the cost is at most
``substeps`` matrix-vector products per control period, and one matrix exponential for each
fractional step at an event (a breakaway, a stop at a zero crossing), which gives the step and
its energy integrals together (:func:`held_step_values`).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from typing import Annotated, ClassVar

import numpy as np

from drivers.units import FORBID_EXTRA, FieldError, quantity


def _expm(a: np.ndarray) -> np.ndarray:
    """``scipy.linalg.expm``, imported at first use: a process that only checks a bench (and
    refuses it) does not import scipy's linear algebra, 0.2 s."""
    import scipy.linalg

    return np.asarray(scipy.linalg.expm(a))


#: Speed below which the Karnopp switch may stick the mass (m/s).
V_STICK = 1e-7


@dataclass(frozen=True, slots=True)
class PlantParams:
    """Physical parameters of the actuator, named as in the paper (Table 1), SI units.

    ``[plant]`` of ``bench.toml``; each field is the key's one definition (unit, default, bound).

    Attributes
    ----------
    M : float
        Moving mass (kg).
    kf : float
        Force constant, F = kf i (N/A), eq. (2). Zero is physical (a broken coupling) and is
        then caught as an uncontrollable pair.
    ke : float
        Back-EMF constant (V s/m), eq. (4).
    R : float
        Winding resistance (ohm).
    L : float
        Winding inductance (H).
    beta : float
        Viscous friction coefficient (N s/m), eq. (3).
    Fc : float
        Coulomb friction force (N).
    Fm : float
        Maximum static (breakaway) friction force (N), at least ``Fc``.
    alpha : float
        Stribeck decay rate (s/m).
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    M: Annotated[float, quantity("kg", gt=0, le=1e3)] = 0.25
    kf: Annotated[float, quantity("N/A", ge=0, le=1e3)] = 0.02
    ke: Annotated[float, quantity("V s/m", gt=0, le=1e3)] = 0.75
    R: Annotated[float, quantity("ohm", gt=0, le=1e4)] = 9.75
    L: Annotated[float, quantity("H", gt=0, le=10.0)] = 2.4e-3
    beta: Annotated[float, quantity("N s/m", gt=0, le=1e5)] = 1.4
    Fc: Annotated[float, quantity("N", ge=0, le=1e5)] = 0.005
    Fm: Annotated[float, quantity("N", gt=0, le=1e5)] = 0.01
    alpha: Annotated[float, quantity("s/m", gt=0, le=1e5)] = 2.0

    def __post_init__(self) -> None:
        if self.Fm < self.Fc:
            raise FieldError("Fm", "needs 0 <= Fc <= Fm (breakaway >= Coulomb)")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The parameters' names, in Table 1's order."""
        return tuple(f.name for f in fields(cls))


@dataclass(frozen=True, slots=True)
class Limits:
    """The physical envelope of the actuator and its drive (``[limits]``), SI units.

    Attributes
    ----------
    stroke_min, stroke_max : float
        End stops (m); the model stops dead at them.
    supply_voltage : float
        The drive saturates the terminal voltage to +-this (V).
    clutch_current : float
        The slip clutch transmits at most ``kf * clutch_current`` (A).
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    stroke_min: Annotated[float, quantity("m", ge=-10.0, le=10.0)] = -0.01
    stroke_max: Annotated[float, quantity("m", ge=-10.0, le=10.0)] = 0.15
    supply_voltage: Annotated[float, quantity("V", gt=0, le=10e3)] = 24.0
    clutch_current: Annotated[float, quantity("A", gt=0, le=1000.0)] = 15.0

    def __post_init__(self) -> None:
        if self.stroke_max <= self.stroke_min:
            raise FieldError("stroke_max", "must exceed stroke_min")


def stribeck_force(p: PlantParams, v: float) -> float:
    """Coulomb plus Stribeck friction magnitude ``Fcm(v) = Fc + (Fm - Fc) exp(-alpha |v|)`` (N)."""
    return stribeck_magnitude(p.Fc, p.Fm, p.alpha, v)


def stribeck_magnitude(Fc: float, Fm: float, alpha: float, v: float) -> float:
    """:func:`stribeck_force` of the parameters themselves (N): the one expression of eq. (3)'s
    friction, compiled as it is for the batch path's kernels."""
    return Fc + (Fm - Fc) * math.exp(-alpha * abs(v))


def linear_matrices(p: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """``A1`` and ``B`` of the SDC split (11): the linear part of eq. (5).

    Returns
    -------
    A1 : (3, 3) array.
    B : (3, 1) array.
    """
    A1 = np.array([[0.0, 1.0, 0.0], [0.0, -p.beta / p.M, p.kf / p.M], [0.0, -p.ke / p.L, -p.R / p.L]])
    B = np.array([[0.0], [0.0], [1.0 / p.L]])
    return A1, B


def friction_sdc(p: PlantParams, x: np.ndarray, v_min: float = 1e-3) -> np.ndarray:
    """``A2(x)`` of the SDC split (11): the Stribeck term written as ``A2(x) x``.

    The only entry is ``A2[1, 1] = -Fcm(v) sign(v) / (M v) = -Fcm(v) / (M |v|)``, which is
    unbounded as ``v -> 0``. It is evaluated at ``max(|v|, v_min)``: the SDC form then
    reproduces the friction force exactly for ``|v| >= v_min`` and under-states it below, where
    the Karnopp switch of the plant (not the controller's model) governs sticking.

    Parameters
    ----------
    p : PlantParams
        Plant parameters.
    x : (3,) ndarray
        State ``[x, v, i]`` (m, m/s, A).
    v_min : float
        Speed (m/s) below which the entry is held at its value for ``v_min``.
    """
    v = abs(float(x[1]))
    A2 = np.zeros((3, 3))
    A2[1, 1] = -stribeck_force(p, v) / (p.M * max(v, v_min))
    return A2


def held_input_matrix(p: PlantParams) -> np.ndarray:
    """``Ab`` (5, 5): the linear part of eq. (5) on ``z = [x, v, i, u, a]``, with the voltage
    ``u`` (V) and an acceleration ``a`` (m/s^2) held (``u' = a' = 0``)."""
    A1, B = linear_matrices(p)
    Ab = np.zeros((5, 5))
    Ab[:3, :3] = A1
    Ab[:3, 3] = B[:, 0]
    Ab[1, 4] = 1.0
    return Ab


def zoh_matrices(p: PlantParams, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of the linear part over a step ``h`` (s).

    Returns ``(Ad, Bd, Ed)`` with ``x+ = Ad x + Bd u + Ed a`` for a voltage ``u`` and an
    acceleration ``a`` (m/s^2) held constant over the step.
    """
    E = _expm(held_input_matrix(p) * h)
    return np.ascontiguousarray(E[:3, :3]), E[:3, 3].copy(), E[:3, 4].copy()  # (contiguous: for numba)


def held_coefficients(p: PlantParams) -> np.ndarray:
    """The factors of :data:`ENERGY_TERMS` after the Gramian's entries: ``R, ke - kf, beta, M``."""
    return np.array([p.R, p.ke - p.kf, p.beta, p.M])


def held_step_values(Ab: np.ndarray, coefficients: np.ndarray, h: float, z: np.ndarray) -> np.ndarray:
    """One step of length ``h`` (s) from ``z = (x, v, i, u, a)``, exact, with the integrals of
    :data:`ENERGY_TERMS` over it (J), for the plant of ``Ab`` (:func:`held_input_matrix`) and
    ``coefficients`` (:func:`held_coefficients`): the end ``(x, v, i)`` then the five terms.

    From one 10 x 10 ``expm``: Van Loan's ``expm([[-Ab, z z^T], [0, Ab^T]] h) = [[., F12],
    [0, F22]]`` gives ``e^(Ab h) = F22^T`` and the Gramian ``G = integral_0^h z(t) z(t)^T dt =
    F22^T F12``; each term is an entry of G. For the fractional steps at events, whose length
    is new each time: the weights of :func:`energy_weights` there cost five such exponentials,
    and the step's own ZOH a sixth. The batch path's compiled event steps call it too.
    """
    big = np.zeros((10, 10))
    big[:5, :5] = -Ab
    big[:5, 5:] = np.outer(z, z)
    big[5:, 5:] = Ab.T
    F = _expm(big * h)
    E = F[5:, 5:].T
    G = E @ F[:5, 5:]
    v, i, u, a = 1, 2, 3, 4  # indices in z, as in energy_weights_of
    R, screw, beta, M = coefficients
    out = np.empty(8)
    out[:3] = E[:3] @ z
    out[3:] = (G[u, i], R * G[i, i], screw * G[v, i], beta * G[v, v], -M * G[a, v])
    return out


#: The energy integrals of a step, as quadratic forms of ``z = [x, v, i, u, a]`` (u and the
#: held acceleration a are constant over the step): delivered u i, copper R i^2, screw loss
#: (ke - kf) v i, viscous beta v^2, work against the held force -M a v.
ENERGY_TERMS = ("delivered", "copper", "screw", "viscous", "held")
#: What :class:`EnergyLedger` totals: the terms, the work against a load, the impacts.
LEDGER_KEYS = (*ENERGY_TERMS, "load", "impact")


def energy_weights(p: PlantParams, h: float) -> np.ndarray:
    """``W[n]`` (5, 5) with ``integral_0^h q_n(z(t)) dt = z(0)^T W[n] z(0)`` for each term of
    :data:`ENERGY_TERMS`, exact for the linear part with ``u`` and ``a`` held (Van Loan's
    ``expm([[-Ab^T, C], [0, Ab]] h)``)."""
    return energy_weights_of([p], h)[0]


def energy_weights_of(plants: Sequence[PlantParams], h: float) -> np.ndarray:
    """:func:`energy_weights` of many plants, ``(len(plants), 5, 5, 5)``, in one stacked ``expm``."""
    v, i, u, a = 1, 2, 3, 4  # indices in z = [x, v, i, u, a]

    def sym(j: int, k: int, c: float) -> np.ndarray:
        C = np.zeros((5, 5))
        C[j, k] += 0.5 * c
        C[k, j] += 0.5 * c
        return C

    big = np.zeros((len(plants), len(ENERGY_TERMS), 10, 10))
    for r, p in enumerate(plants):
        Ab = held_input_matrix(p)
        forms = [sym(u, i, 1.0), sym(i, i, p.R), sym(v, i, p.ke - p.kf), sym(v, v, p.beta), sym(a, v, -p.M)]
        for n, C in enumerate(forms):
            big[r, n, :5, :5] = -Ab.T
            big[r, n, :5, 5:] = C
            big[r, n, 5:, 5:] = Ab
    F = _expm(big * h)
    return np.swapaxes(F[..., 5:, 5:], -1, -2) @ F[..., :5, 5:]


class EnergyLedger:
    """The energy flows of the model as integrated, exact over every (sub-)step (J).

    ``delivered = copper + screw + friction + load + impact + stored change``, where
    ``screw`` is ``(ke - kf) int v i dt`` (with Table 1's ke != kf the screw turns only kf/ke of
    the converted power into motion), ``friction`` the viscous, Coulomb/Stribeck and clutch-slip
    work, ``load`` the work against an external force, and ``impact`` the kinetic energy an end
    stop, the brake or a stop at a zero crossing takes at once.
    """

    def __init__(
        self,
        p: PlantParams,
        x0: tuple[float, float, float],
        steps: tuple[float, ...] = (),
        weights: dict[float, np.ndarray] | None = None,
    ) -> None:
        self.p = p
        self.totals = dict.fromkeys(LEDGER_KEYS, 0.0)
        self._start = x0
        self._steps = steps
        # Before the loop: ~1 ms each, unless given (a batch computes them for all its plants at once).
        self._weights = weights if weights is not None else {h: energy_weights(p, h) for h in steps}
        self._held: dict[float, list[tuple[float, ...]]] | None = None  # (see hold)

    def replant(self, p: PlantParams) -> None:
        """The plant changed (a fault): integrate its energies from now on."""
        self.p = p
        self._weights = {h: energy_weights(p, h) for h in self._steps}

    def smooth(
        self,
        h: float,
        z: tuple[float, float, float, float, float],
        end: tuple[float, float, float],
        load: float,
        terms: Sequence[float] | None = None,
    ) -> None:
        """A step of length ``h`` from ``z = (x, v, i, u, a)`` to the state ``end``, exact.

        The weights of the period and the sub-step are made beforehand; a fractional step at an
        event (a breakaway, a stop at zero: a few per move) brings its ``terms``, integrated
        with the step itself (:func:`held_step_values`). The trapezoid rule there left residuals of
        1e-5 J a move (the current's time constant, L/R = 0.25 ms, is shorter than such a step
        can be).
        """
        self.totals["load"] += load * (end[0] - z[0])
        if terms is None:
            if self._held is not None:
                self._held.setdefault(h, []).append(z)
                return
            zz = np.asarray(z)
            terms = ((self._weights[h] @ zz) @ zz).tolist()
        self._add(terms)

    def _add(self, terms: Sequence[float]) -> None:
        for name, value in zip(ENERGY_TERMS, terms, strict=True):
            self.totals[name] += value

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Within: the smooth steps of a precomputed length are summed at the end, in one
        product of their ``z`` with the weights (a period's ~20 sub-steps at an event: a
        product each cost more than the sub-step itself)."""
        self._held = {}
        try:
            yield
        finally:
            held, self._held = self._held, None
            for h, zs in held.items():
                Z = np.array(zs)
                self._add(np.einsum("nij,ki,kj->n", self._weights[h], Z, Z).tolist())

    def stuck(self, h: float, i0: float, u: float) -> None:
        """A step of length ``h`` at rest: ``L i' = u - R i`` in closed form."""
        p = self.p
        a, T = u / p.R, p.L / p.R
        e1, e2 = -math.expm1(-h / T), -math.expm1(-2 * h / T)
        d = i0 - a
        int_i = a * h + d * T * e1
        int_i2 = a * a * h + 2 * a * d * T * e1 + d * d * T / 2 * e2
        self.totals["delivered"] += u * int_i
        self.totals["copper"] += p.R * int_i2

    def impact(self, v_before: float, v_after: float) -> None:
        """Speed taken away at once (an end stop, the brake, a stop at zero)."""
        self.totals["impact"] += 0.5 * self.p.M * (v_before * v_before - v_after * v_after)

    def report(self, x_end: tuple[float, float, float]) -> dict[str, float]:
        """The totals (J), the change of stored energy and the balance's residual."""
        p, (_, v0, i0), (_, v1, i1) = self.p, self._start, x_end
        t = self.totals
        stored = 0.5 * p.L * (i1 * i1 - i0 * i0) + 0.5 * p.M * (v1 * v1 - v0 * v0)
        friction = t["viscous"] + t["held"] - t["load"]
        out = {
            "delivered_j": t["delivered"],
            "copper_j": t["copper"],
            "screw_loss_j": t["screw"],
            "friction_j": friction,
            "load_work_j": t["load"],
            "impact_j": t["impact"],
            "stored_change_j": stored,
        }
        out["residual_j"] = t["delivered"] - sum(v for k, v in out.items() if k != "delivered_j")
        return out


class _Step:
    """One ZOH step: precomputed as plain floats (a 3x3 product in Python beats numpy here), or
    ``fractional`` (a step of its own length at an event), whose sliding part
    :func:`held_step_values` integrates when it is taken."""

    __slots__ = ("A", "Bu", "Ea", "decay", "fractional", "gain", "h")

    def __init__(self, p: PlantParams, h: float, fractional: bool = False) -> None:
        self.h = h
        self.fractional = fractional
        if not fractional:
            Ad, Bd, Ed = zoh_matrices(p, h)
            self.A = tuple(tuple(float(a) for a in row) for row in Ad)
            self.Bu = tuple(float(b) for b in Bd)
            self.Ea = tuple(float(e) for e in Ed)
        # Stuck mass (v = 0): the current alone, L i' = u - R i.
        self.decay = math.exp(-p.R * h / p.L)
        self.gain = (1.0 - self.decay) / p.R


class PlantIntegrator:
    """Integrates the actuator over fixed control periods with stick-slip, end stops and clutch.

    Parameters
    ----------
    params : PlantParams
        Plant parameters.
    limits : Limits
        End stops and clutch (the supply limit is the drive's, applied by the caller).
    dt : float
        Control period (s) for which the exact step is precomputed.
    substeps : int
        Sub-steps per period used around non-smooth events.
    """

    def __init__(self, params: PlantParams, limits: Limits, dt: float, substeps: int = 20) -> None:
        self.p = params
        self.limits = limits
        self.dt = dt
        self.substeps = substeps
        self._full = _Step(params, dt)
        self._held_input = (held_input_matrix(params), held_coefficients(params))  # (fractional steps)
        self._sub = _Step(params, dt / substeps)
        self.ledger: EnergyLedger | None = None  # set to account for energy (costs ~5 us a step)

    @property
    def period_step(self) -> _Step:
        """The precomputed full-period step (what a batch of drives vectorises)."""
        return self._full

    @property
    def sub_step(self) -> _Step:
        """The precomputed sub-step around events (what the batch's event steps take)."""
        return self._sub

    def step(
        self,
        x: tuple[float, float, float],
        u: float,
        *,
        load_force: float = 0.0,
        braked: bool = False,
    ) -> tuple[float, float, float]:
        """Advance the state ``(x, v, i)`` by one period ``dt`` under voltage ``u`` (V).

        ``braked`` holds the mass where it is (the self-locking brake of a disabled drive).
        """
        trial = (
            self._stuck_step(self._full, x, u, load_force, braked)
            if braked or abs(x[1]) <= V_STICK
            else self._smooth_step(self._full, x, u, load_force)
        )
        if trial is not None:
            return trial
        with self.ledger.hold() if self.ledger is not None else contextlib.nullcontext():
            for _ in range(self.substeps):
                x = self._event_step(self._sub, x, u, load_force, braked)
        return x

    def _stuck_step(
        self, s: _Step, x: tuple[float, float, float], u: float, load_force: float, braked: bool
    ) -> tuple[float, float, float] | None:
        """A full step if the mass stays stuck (or braked) throughout, else ``None``.

        While stuck the current relaxes monotonically towards ``u / R``, so the drive force
        stays within the breakaway force for the whole step if it does at both ends.
        """
        pos, v, i = x
        i_next = s.decay * i + s.gain * u
        if not braked:
            p, lim = self.p, self.limits
            for current in (i, i_next):
                force = p.kf * min(max(current, -lim.clutch_current), lim.clutch_current) - load_force
                held_by_stop = (pos <= lim.stroke_min and force <= 0.0) or (
                    pos >= lim.stroke_max and force >= 0.0
                )
                if abs(force) > p.Fm and not held_by_stop:
                    return None
        if self.ledger is not None:
            self.ledger.impact(v, 0.0)
            self.ledger.stuck(s.h, i, u)
        return (pos, 0.0, i_next)

    def _smooth_step(
        self, s: _Step, x: tuple[float, float, float], u: float, load_force: float
    ) -> tuple[float, float, float] | None:
        """A full step if it touches no event, else ``None``."""
        _pos, v, i = x
        if abs(v) <= V_STICK or abs(i) > self.limits.clutch_current:
            return None
        accel = -(stribeck_force(self.p, v) * math.copysign(1.0, v) + load_force) / self.p.M
        nxt = self._propagate(s, x, u, accel)
        if (
            nxt[1] * v <= 0.0
            or abs(nxt[2]) > self.limits.clutch_current
            or not self.limits.stroke_min < nxt[0] < self.limits.stroke_max
        ):
            return None
        if self.ledger is not None:
            self.ledger.smooth(s.h, (*x, u, accel), nxt, load_force)
        return nxt

    def _event_step(
        self,
        s: _Step,
        x: tuple[float, float, float],
        u: float,
        load_force: float,
        braked: bool,
        breakaway: float = 0.0,
    ) -> tuple[float, float, float]:
        """One sub-step through the events; ``breakaway`` (+-1) starts it sliding that way."""
        p, lim = self.p, self.limits
        pos, v, i = x
        i_tx = min(max(i, -lim.clutch_current), lim.clutch_current)
        drive_force = p.kf * i_tx - load_force
        at_min = pos <= lim.stroke_min and drive_force <= 0.0
        at_max = pos >= lim.stroke_max and drive_force >= 0.0
        ledger = self.ledger
        if braked or at_min or at_max:
            # The brake or the end stop takes the drive force.
            if ledger is not None:
                ledger.impact(v, 0.0)
                ledger.stuck(s.h, i, u)
            return (pos, 0.0, s.decay * i + s.gain * u)
        if not breakaway and abs(v) <= V_STICK and abs(drive_force) <= p.Fm:
            # Stuck: static friction balances the drive force until it exceeds Fm.
            tau = self._breakaway_time(i, u, load_force, s.h)
            if ledger is not None:
                ledger.impact(v, 0.0)
                ledger.stuck(s.h if tau is None else tau, i, u)
            if tau is None:
                return (pos, 0.0, s.decay * i + s.gain * u)
            # Break away inside the sub-step: stuck until tau (current in closed form),
            # sliding for the rest. Rare (once per stick-slip transition), so the fractional
            # step's matrices are computed on demand.
            a = u / p.R
            i_tau = a + (i - a) * math.exp(-p.R * tau / p.L)
            heading = math.copysign(1.0, (a - i) * p.kf)  # the way the drive force grows
            rest = _Step(p, s.h - tau, fractional=True)
            return self._event_step(rest, (pos, 0.0, i_tau), u, load_force, False, heading)
        if breakaway:
            direction, v = breakaway, 0.0
        elif abs(v) <= V_STICK:
            direction = math.copysign(1.0, drive_force)
            if ledger is not None:
                ledger.impact(v, 0.0)
            v = 0.0
        else:
            direction = math.copysign(1.0, v)
        clutch_slip = p.kf * (i - i_tx)  # force the clutch does not transmit (N)
        accel = -(stribeck_force(p, v) * direction + load_force + clutch_slip) / p.M
        z = (pos, v, i, u, accel)
        (pos_n, v_n, i_n), terms = self._slide(s, z)
        if v_n * direction < 0.0:
            # Friction cannot reverse the motion: stop at the zero crossing (located by linear
            # interpolation of v) and let the switch decide the rest of the sub-step.
            theta = v / (v - v_n) if v else 1.0
            if theta < 1.0 and s.h * (1.0 - theta) >= 1e-9:
                part = _Step(p, theta * s.h, fractional=True)
                (pos_c, v_c, i_c), part_terms = self._slide(part, z)
                if ledger is not None:
                    ledger.smooth(part.h, z, (pos_c, v_c, i_c), load_force, part_terms)
                    ledger.impact(v_c, 0.0)
                rest = _Step(p, (1.0 - theta) * s.h, fractional=True)
                return self._event_step(rest, (pos_c, 0.0, i_c), u, load_force, braked)
            v_stop = 0.0
        else:
            v_stop = v_n
        v_end, unstopped = v_stop, (pos_n, v_n, i_n)  # (the integrals follow the path before the stop)
        if pos_n <= lim.stroke_min:
            pos_n, v_end = lim.stroke_min, max(v_stop, 0.0)
        elif pos_n >= lim.stroke_max:
            pos_n, v_end = lim.stroke_max, min(v_stop, 0.0)
        if ledger is not None:
            ledger.smooth(s.h, z, unstopped, load_force, terms)
            ledger.impact(v_n, v_end)
        return (pos_n, v_end, i_n)

    def _slide(
        self, s: _Step, z: tuple[float, float, float, float, float]
    ) -> tuple[tuple[float, float, float], list[float] | None]:
        """The sliding step ``s`` from ``z = (x, v, i, u, a)``: its end and, for a fractional
        step, its energy terms (``None``: the ledger's weights of ``s.h``). (A fractional step
        ends where it does with or without a ledger: accounting never moves the plant.)"""
        if s.fractional:
            values = held_step_values(*self._held_input, s.h, np.asarray(z)).tolist()
            return (values[0], values[1], values[2]), values[3:]
        return self._propagate(s, z[:3], z[3], z[4]), None

    def _breakaway_time(self, i0: float, u: float, load_force: float, h: float) -> float | None:
        """When, within ``h``, the stuck current ``i(t) = u/R + (i0 - u/R) exp(-R t / L)``
        makes ``|kf i - F_load|`` reach ``Fm``; ``None`` if it does not (clutch included)."""
        p, lim = self.p, self.limits
        a = u / p.R
        best = None
        for sign in (1.0, -1.0):
            i_star = (load_force + sign * p.Fm) / p.kf if p.kf else math.inf
            if abs(i_star) > lim.clutch_current or i0 == a:
                continue
            ratio = (i_star - a) / (i0 - a)
            if 0.0 < ratio <= 1.0:
                t = -p.L / p.R * math.log(ratio)
                if t <= h and (best is None or t < best):
                    best = t
        return best

    @staticmethod
    def _propagate(
        s: _Step, x: tuple[float, float, float], u: float, accel: float
    ) -> tuple[float, float, float]:
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = s.A
        x0, x1, x2 = x
        return (
            a00 * x0 + a01 * x1 + a02 * x2 + s.Bu[0] * u + s.Ea[0] * accel,
            a10 * x0 + a11 * x1 + a12 * x2 + s.Bu[1] * u + s.Ea[1] * accel,
            a20 * x0 + a21 * x1 + a22 * x2 + s.Bu[2] * u + s.Ea[2] * accel,
        )
