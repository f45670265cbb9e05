"""Many simulated drives stepped together: :class:`~drivers.simulated.SimulatedDrive` as arrays.

A sweep runs hundreds of simulated actuators through the same scenario in virtual time. Run one
at a time, each control period costs ~20 us of Python; here one period of ``N`` drives is a few
dozen numpy operations on arrays of length ``N``.

The physics is not forked. Each run keeps its own :class:`~drivers.plant.PlantIntegrator`, and
the arrays use that integrator's own ZOH step (its matrices, :data:`~drivers.plant.V_STICK`, the
same expressions in the same order). Only the two common cases are vectorised:

- **smooth**: the full-period step of a sliding mass that touches no event (no zero crossing,
  no end stop, no clutch slip);
- **stuck**: a mass at rest, or braked, that stays put for the whole period.

A period that fails both trials (a breakaway, a stop at zero, an end stop, the clutch) goes
through its events in compiled code too (:func:`drivers.kernels.event_steps`): the twin of
``PlantIntegrator``'s sub-steps, with the same expressions in the same order, the integrator's
own sub-step matrices, and for each fractional step the same exponential
(:func:`~drivers.plant.held_step_values`, called from numba's object mode). Its energies go to
the same array totals; the runs' own :class:`~drivers.plant.EnergyLedger` reports them.

The sensor draws its noise from the same generator, in the same blocks and the same order as
the single drive, so run ``j`` of a batch sees the same samples as the same run on its own.
Supported: no latency, the nominal supply, no load force (the batch path is for runs without
injected faults; :func:`refusal` says why a run cannot be batched).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from drivers.kernels import (
    EVENT_ROWS,
    PLANT_ROWS,
    drive_read,
    event_steps,
    held_steps,
    saturate,
    trial_steps,
)
from drivers.plant import (
    LEDGER_KEYS,
    EnergyLedger,
    Limits,
    PlantIntegrator,
    PlantParams,
    energy_weights_of,
    held_coefficients,
    held_input_matrix,
)
from drivers.simulated import SensorConfig

#: Noise values the single drive draws at a time (:meth:`SimulatedDrive.read`).
NOISE_BLOCK = 2000
# The monomials of z = (v, i, u, a) (position does not enter the energy integrals).
_PAIRS = tuple((j, k) for j in range(1, 5) for k in range(j, 5))


def _monomial_weights(W: np.ndarray) -> np.ndarray:
    """Energy weights ``W`` (N, terms, 5, 5) as coefficients of the monomials of ``(v, i, u, a)``,
    ``(terms, pairs, N)``, for the kernels."""
    return np.ascontiguousarray(
        np.stack(
            [W[:, :, j, k] + W[:, :, k, j] if j != k else W[:, :, j, j] for j, k in _PAIRS], axis=2
        ).transpose(1, 2, 0)
    )


def _zoh_rows(steps: Sequence[Any]) -> np.ndarray:
    """The runs' ZOH steps (``PlantIntegrator``'s) as the kernels read them: 15 rows, ``A`` by
    rows, then ``Bu``, then ``Ea``, a column per run."""
    return np.array(
        [[s.A[r][c] for s in steps] for r in range(3) for c in range(3)]
        + [[s.Bu[r] for s in steps] for r in range(3)]
        + [[s.Ea[r] for s in steps] for r in range(3)],
        dtype=float,
    )


def refusal(sensor: SensorConfig) -> str | None:
    """Why a run with this sensor cannot be batched (``None``: it can)."""
    if sensor.latency:
        return "sensor latency"
    return None


class SimulatedDrives:
    """``N`` simulated drives on one control grid, from rest in virtual time.

    Parameters
    ----------
    params, limits, sensors : sequences of PlantParams, Limits, SensorConfig
        Each run's actuator, envelope and sensor.
    dt : float
        The control period (s), common to all.
    x0 : (N, 3) array
        Initial true states ``(x, v, i)`` (m, m/s, A).
    substeps : sequence of int
        Each run's sub-steps around events.
    """

    def __init__(
        self,
        params: Sequence[PlantParams],
        limits: Sequence[Limits],
        sensors: Sequence[SensorConfig],
        dt: float,
        x0: np.ndarray,
        substeps: Sequence[int],
    ) -> None:
        n = len(params)
        self.n = n
        self.dt = dt
        self.params = list(params)
        self.integrators = [
            PlantIntegrator(p, lim, dt, s) for p, lim, s in zip(params, limits, substeps, strict=True)
        ]

        def arr(values: Sequence[float]) -> np.ndarray:
            return np.array(values, dtype=float)

        self.M, self.kf = arr([p.M for p in params]), arr([p.kf for p in params])
        self.Fc, self.Fm = arr([p.Fc for p in params]), arr([p.Fm for p in params])
        self.alpha, self.R = arr([p.alpha for p in params]), arr([p.R for p in params])
        self.stroke_min = arr([lim.stroke_min for lim in limits])
        self.stroke_max = arr([lim.stroke_max for lim in limits])
        self.clutch = arr([lim.clutch_current for lim in limits])
        self.supply = arr([lim.supply_voltage for lim in limits])
        steps = [g.period_step for g in self.integrators]
        self.decay, self.gain = arr([s.decay for s in steps]), arr([s.gain for s in steps])
        # The stuck step's closed-form integrals (EnergyLedger.stuck), per run.
        tau = arr([p.L / p.R for p in params])
        self._T = tau
        self._e1 = arr([-math.expm1(-dt / t) for t in tau])
        self._e2 = arr([-math.expm1(-2 * dt / t) for t in tau])
        x0 = np.asarray(x0, dtype=float)
        self.x, self.v, self.i = x0[:, 0].copy(), x0[:, 1].copy(), x0[:, 2].copy()
        self.u = np.zeros(n)
        self.enabled = np.zeros(n, dtype=bool)
        self.load_force = np.zeros(n)
        # Energy: the period's weights as coefficients of the monomials of (v, i, u, a), applied
        # to the sums of the smooth periods' monomials when reported, and array totals of the
        # rest (the kernels integrate every step); the runs' own ledgers report them.
        self._coef = _monomial_weights(energy_weights_of(params, dt))
        self._moments = np.zeros((len(_PAIRS), n))
        sub = {h: energy_weights_of(params, dt / h) for h in sorted(set(substeps))}
        self.ledgers = [EnergyLedger(p, tuple(x0[r]), weights={}) for r, p in enumerate(params)]
        self.totals = np.zeros((len(LEDGER_KEYS), n))
        self.event_steps = 0  # periods stepped through their events
        self._events = np.zeros(n, dtype=np.int64)
        # What the kernel reads, packed by row: the plant and its envelope, and the ZOH step.
        rows = {"M": self.M, "kf": self.kf, "Fc": self.Fc, "Fm": self.Fm, "alpha": self.alpha,
                "R": self.R, "stroke_min": self.stroke_min, "stroke_max": self.stroke_max,
                "clutch": self.clutch, "decay": self.decay, "gain": self.gain, "tau": self._T,
                "e1": self._e1, "e2": self._e2}  # fmt: skip
        self._plant = np.array([rows[name] for name in PLANT_ROWS])
        self._zoh = _zoh_rows(steps)
        # What the event steps read besides (drivers.kernels.event_steps): the sub-step's ZOH
        # and energy weights, the plant's held-input matrix for the fractional steps.
        subs = [g.sub_step for g in self.integrators]
        event_rows = {"L": arr([p.L for p in params]), "h": arr([s.h for s in subs]),
                      "decay": arr([s.decay for s in subs]), "gain": arr([s.gain for s in subs]),
                      "substeps": arr(list(substeps))}  # fmt: skip
        W_sub = np.array([sub[s][r] for r, s in enumerate(substeps)])
        self._event_model = (
            self._plant,
            np.array([event_rows[name] for name in EVENT_ROWS]),
            _zoh_rows(subs),
            _monomial_weights(W_sub),
            np.array([held_input_matrix(p) for p in params]),
            np.array([held_coefficients(p) for p in params]).T.copy(),
        )
        # The sensor: each run's generator, drawn in the single drive's blocks and used from the
        # end of each block, position first, then current.
        self.noise_std = arr([s.noise_std for s in sensors])
        self.resolution = arr([s.resolution for s in sensors])
        self.current_noise_std = arr([s.current_noise_std for s in sensors])
        self._flags = np.array(
            [[s.noise_std != 0.0, s.resolution != 0.0, s.measure_current] for s in sensors]
        ).reshape(n, 3)
        self._rngs = [np.random.default_rng(s.seed) for s in sensors]
        self._noise = np.zeros((NOISE_BLOCK, n))
        self._used = np.full(n, NOISE_BLOCK)  # values of each run's block used so far

    # The loop's calls -------------------------------------------------------------------
    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Measured positions (m), currents (A; NaN where not measured), and the masks of the
        overcurrent and end-stop fault bits, now."""
        if self.noise_due():
            for r in np.flatnonzero(self._used >= NOISE_BLOCK).tolist():
                self._noise[:, r] = self._rngs[r].standard_normal(NOISE_BLOCK)[::-1]
                self._used[r] = 0
        position, current = np.empty(self.n), np.empty(self.n)
        overcurrent, end_stop = np.empty(self.n, dtype=bool), np.empty(self.n, dtype=bool)
        drive_read(
            self.x, self.i, self._plant, self.noise_std, self.resolution, self.current_noise_std,
            self._flags, self._noise, self._used, position, current, overcurrent, end_stop,
        )  # fmt: skip
        return position, current, overcurrent, end_stop

    def noise_due(self) -> bool:
        """Whether a run has used its block of noise: the next read draws the next one."""
        return bool((self._used >= NOISE_BLOCK).any())

    def command(self, voltage: np.ndarray) -> None:
        """Saturated to each supply; 0 V where disabled."""
        saturate(voltage, self.supply, self.enabled, self.u)  # (in place: the compiled periods hold it)

    def enable(self) -> None:
        self.enabled[:] = True

    def disable(self, runs: np.ndarray) -> None:
        """Disable the drives ``runs`` (a mask): 0 V, the brake holds."""
        self.enabled &= ~runs
        self.u[runs] = 0.0

    def energy(self, r: int) -> dict[str, float]:
        """Run ``r``'s energy balance so far (J), as :meth:`SimulatedDrive.energy`."""
        ledger = self.ledgers[r]
        ledger.totals = dict(zip(LEDGER_KEYS, self.totals_of(r).tolist(), strict=True))
        return ledger.report((float(self.x[r]), float(self.v[r]), float(self.i[r])))

    def totals_of(self, r: int) -> np.ndarray:
        """Run ``r``'s ledger totals (J, in :data:`~drivers.plant.LEDGER_KEYS`' order): the
        array totals and the smooth periods' weights times their monomials' sums."""
        totals = self.totals[:, r].copy()
        totals[: self._coef.shape[0]] += self._coef[:, :, r] @ self._moments[:, r]
        return totals

    # One period -------------------------------------------------------------------------
    def step(self) -> None:
        """Advance every drive one period under its applied voltage (as PlantIntegrator.step):
        the compiled trials (:func:`drivers.kernels.trial_steps`), the rest by each run's integrator."""
        x, v, i = self.x.copy(), self.v.copy(), self.i.copy()
        count = trial_steps(
            self.x,
            self.v,
            self.i,
            self.u,
            self.enabled,
            self.load_force,
            self._plant,
            self._zoh,
            self._moments,
            self.totals,
            self.dt,
            self._events,
        )
        self.event_steps_of(count, x, v, i)

    def event_steps_of(self, count: int, x: np.ndarray, v: np.ndarray, i: np.ndarray) -> None:
        """The steps of the period that failed both trials (the first ``count`` runs of the
        trials' list) through their events, from their state ``x, v, i`` before the step, as
        each run's own integrator takes them (:func:`drivers.kernels.event_steps`)."""
        if not count:
            return
        self.event_steps += count
        drives = (self.x, self.v, self.i, self.u, self.enabled, self.load_force)
        event_steps(count, self._events, (x, v, i), drives, self._event_model, self.totals)

    def period_from(self, x0: tuple[float, float, float]) -> tuple[Any, ...]:
        """Run 0 at the true state ``x0`` (m, m/s, A), enabled: what
        :func:`drivers.kernels.held_period` steps (in place), a period at a time."""
        self.x[0], self.v[0], self.i[0] = x0
        self.enabled[0] = True
        drives = (self.x, self.v, self.i, self.u, self.enabled, self.load_force)
        model = (self._plant, self._zoh, self._moments, self.totals, self.dt, self._events, self._event_model)
        return (drives, *model)

    def held(self, x0: tuple[float, float, float], voltages: np.ndarray) -> np.ndarray:
        """Run 0's true states ``(len(voltages) + 1, 3)`` (m, m/s, A) from ``x0``, enabled,
        under each of ``voltages`` (V, unsaturated) held a period in turn: its integrator's
        ``step`` a period, in compiled code (:func:`drivers.kernels.held_steps`)."""
        states = np.empty((len(voltages) + 1, 3))
        held_steps(np.ascontiguousarray(voltages, dtype=float), self.period_from(x0), states)
        return states

    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """What :func:`hil.bench.periods.ordinary_periods` steps, in its order (held, in place)."""
        return (
            self.x, self.v, self.i, self.u, self.enabled, self.load_force, self._plant, self._zoh,
            self._moments, self.totals, self.noise_std, self.resolution, self.current_noise_std,
            self._flags, self._noise, self._used, self.supply, self._events,
        )  # fmt: skip
