"""The bench's safety supervisor: the command envelope, fault detection and reactions.

Every period, between the drive and the controller:

- **measurement checks** (before the estimator's update): a sample that is not new (dropout,
  lost status) or implausible (farther than ``spike_gate`` from the estimator's prediction)
  is not used; the estimator runs on its prediction. No new sample for ``dropout_time`` (by
  the sample's age, not by loop periods) or ``implausible_periods`` rejected samples in a row
  is a fault.
- **command envelope** (after the controller, always): the voltage within the supply; the
  voltage within the current limit (``|u - ke v_hat| <= R clutch_current``, the steady-state
  current bound); and inside ``soft_margin`` of an end stop no voltage that pushes outward.
  A command that is not a finite number is a fault.
- **plant checks**: the drive's fault bits (overcurrent, watchdog, undervoltage, end stop), a
  measured current beyond the clutch limit, and a stall (pushing with at least
  ``stall_voltage_fraction`` of the supply for ``stall_time`` while the measured position
  moves less than ``stall_motion``: an obstruction, an early end stop, a stuck sensor or a
  slipping clutch).

A fault is reacted to in the period it is detected, and recorded with its time and cause.
The reactions (``[safety]`` of the bench, overridable per scenario):

- ``brake`` (every fault; sensor loss by default): 0 V, the drive disabled, its brake holds;
  the run goes on recording the safe state to its end.
- ``retreat`` (sensor loss only, ``on_sensor_loss = "retreat"``): the controller drives to
  ``retreat_position`` in ``retreat_tf`` on the estimator's prediction alone (dead
  reckoning), then brakes. For a passing car: better a retracted chute than a stopped one.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable

import numpy as np

from drivers.base import Fault, Measurement
from drivers.plant import Limits, PlantParams
from hil.config import Move, SafetyConfig
from hil.config.schema import DETECTED_FAULTS
from hil.data.outcome import SafetyEvent


def implausible_cause(count: int, config: SafetyConfig) -> str:
    """Why ``count`` rejected samples in a row are a fault."""
    return f"{count} samples in a row farther than {config.spike_gate * 1e3:g} mm from the prediction"


def fault_bits(overcurrent: bool, end_stop: bool) -> int:
    """The fault bits of a simulated drive that reports these two."""
    return (Fault.OVERCURRENT.value if overcurrent else 0) | (Fault.END_STOP.value if end_stop else 0)


def drive_fault_cause(bits: int, codes: str = "") -> str:
    """The drive's tripping fault bits, named, with the drive's own names of them (``codes``)."""
    own = f" (the drive's code: {codes})" if codes else ""
    return f"the drive reports {(Fault(bits) & TRIPPING).describe()}{own}"


def overcurrent_cause(current: float, limits: Limits) -> str:
    """A measured current beyond the clutch limit (A)."""
    return f"measured current {current:.2f} A beyond {limits.clutch_current:g} A"


def stall_cause(config: SafetyConfig, supply: float, moved: float) -> str:
    """Pushing without moving: the stroke moved ``moved`` (m) in the stall window."""
    return (
        f"|u| >= {config.stall_voltage_fraction * supply:.0f} V for {config.stall_time:g} s"
        f" and the stroke moved {1e3 * moved:.3f} mm (obstruction, end stop, stuck sensor or clutch)"
    )


def command_cause(u: float) -> str:
    """A command that is not a finite number."""
    return f"the controller produced {u}"


def estimate_cause(x_hat: list[float]) -> str:
    """An estimate that is not finite."""
    return f"the estimator produced {x_hat}"


class SampleUse(enum.IntEnum):
    """What the loop does with a sample: reject it, use it, or restart the estimator on it."""

    REJECT = 0
    USE = 1
    REACQUIRE = 2


REACQUIRE = SampleUse.REACQUIRE

#: Drive fault bits that trip the supervisor.
TRIPPING = Fault.OVERCURRENT | Fault.WATCHDOG | Fault.UNDERVOLTAGE | Fault.END_STOP | Fault.DRIVE_FAULT
_TRIPPING_MASK = int(TRIPPING)


class Supervisor:
    """Watches one run. ``state`` is ``"normal"``, ``"retreat"`` or ``"braked"``."""

    def __init__(self, config: SafetyConfig, params: PlantParams, limits: Limits, dt: float) -> None:
        self.config = config
        self.params = params
        self.limits = limits
        self.dt = dt
        self.state = "normal"
        self.events: list[SafetyEvent] = []
        self.rejected_samples = 0
        self.stale_samples = 0
        self.envelope_clamps = 0
        self._last_t: float | None = None
        self.reacquired = 0  # times the gate took a sample again after persistent rejection
        self._implausible = 0
        window = max(2, round(config.stall_time / dt))
        self._stall_window = window
        self._stall_z: deque[float] = deque(maxlen=window)
        self._pushing = 0
        self._ke = params.ke
        self._current_span = params.R * limits.clutch_current  # |u - ke v| within this: |i| <= limit
        self._soft_min = limits.stroke_min + config.soft_margin
        self._soft_max = limits.stroke_max - config.soft_margin
        self.retreat_until = math.inf

    def retreat_move(self, t: float) -> Move:
        """The dead-reckoned move of the ``retreat`` reaction, starting at ``t`` (s)."""
        assert self.config.retreat_position is not None  # the schema requires it with "retreat"
        return Move(t, self.config.retreat_position, self.config.retreat_tf)

    def trip(self, t: float, kind: str, cause: str, sensor_loss: bool = False) -> str:
        """Record a fault and choose the reaction; returns it."""
        assert kind in DETECTED_FAULTS, f"{kind!r}: add it to DETECTED_FAULTS, which criteria name"
        reaction = "brake"
        if (
            sensor_loss
            and self.state == "normal"
            and self.config.on_sensor_loss == "retreat"
            and self.config.retreat_position is not None
        ):
            reaction = "retreat"
            self.state = "retreat"
            self.retreat_until = t + self.config.retreat_tf
        elif self.state != "braked":
            self.state = "braked"
        else:
            return "brake"
        self.events.append(SafetyEvent(t, kind, cause, reaction))
        return reaction

    def use_measurement(self, t: float, m: Measurement, x_pred: float) -> SampleUse:
        """Checks a sample before the estimator's update.

        Staleness is judged by the sample's age in time, not by loop periods: a period the loop
        skipped after a stall costs no freshness. Once braked, samples rejected
        ``implausible_periods`` times in a row are taken again (``REACQUIRE``: the estimator
        restarts there), so an estimate that drifted while the sensor was lost cannot lock the
        gate shut.
        """
        if self._last_t is not None and m.t <= self._last_t:
            self.stale_samples += 1
            age = t - self._last_t
            if age > self.config.dropout_time + 1e-9 and self.state == "normal":
                self.trip(t, "sensor-dropout", f"no new position sample for {age * 1e3:.1f} ms", True)
            return SampleUse.REJECT
        self._last_t = m.t
        if not math.isfinite(m.position):
            self.rejected_samples += 1
            return SampleUse.REJECT
        if abs(m.position - x_pred) > self.config.spike_gate:
            self._implausible += 1
            self.rejected_samples += 1
            if self.state == "braked" and self._implausible >= self.config.implausible_periods:
                self._implausible = 0
                self.reacquired += 1
                return SampleUse.REACQUIRE
            if self._implausible > self.config.implausible_periods and self.state == "normal":
                self.trip(t, "sensor-implausible", implausible_cause(self._implausible, self.config), True)
            return SampleUse.REJECT
        self._implausible = 0
        self._stall_z.append(m.position)
        return SampleUse.USE

    def check_plant(self, t: float, m: Measurement, u_applied: float, supply: float) -> None:
        """Drive fault bits, overcurrent, stall. Call once per period while normal."""
        if self.state == "braked":
            return
        if int(m.faults) & _TRIPPING_MASK:  # int: IntFlag's own "&" costs microseconds
            self.trip(t, "drive-fault", drive_fault_cause(int(m.faults), m.codes))
            return
        if m.current is not None and abs(m.current) > self.limits.clutch_current:
            self.trip(t, "overcurrent", overcurrent_cause(m.current, self.limits))
            return
        if abs(u_applied) >= self.config.stall_voltage_fraction * supply:
            self._pushing += 1
        else:
            self._pushing = 0
        z = self._stall_z
        n = self._stall_window
        if self._pushing >= n and len(z) == n and max(z) - min(z) < self.config.stall_motion:
            self.trip(t, "stall", stall_cause(self.config, supply, max(z) - min(z)))

    def envelope(self, t: float, u: float, v_hat: float, x_hat: float, supply: float) -> float:
        """The command the drive may get: within supply, current limit and stroke."""
        if not math.isfinite(u):
            self.trip(t, "software", command_cause(u))
            return 0.0
        # Conditionals rather than min/max: this runs every period.
        back_emf = self._ke * v_hat if math.isfinite(v_hat) else 0.0
        low = back_emf - self._current_span
        if low < -supply:
            low = -supply
        high = back_emf + self._current_span
        if high > supply:
            high = supply
        if x_hat >= self._soft_max and high > 0.0:
            high = 0.0
        if x_hat <= self._soft_min and low < 0.0:
            low = 0.0
        if low > high:
            low = high = 0.0
        clamped = low if u < low else high if u > high else u
        if clamped != u:
            self.envelope_clamps += 1
        return clamped


class BatchSupervisor:
    """:class:`Supervisor` for ``N`` runs as arrays: the same checks, in the same order, with the
    same messages; a run's state is normal or braked.

    A sensor loss in a run configured to retreat marks it ``unsupported`` (the retreat's
    dead-reckoned move is the protocol loop's). Every run of a batch has the same stall window.
    """

    def __init__(
        self, configs: list[SafetyConfig], params: list[PlantParams], limits: list[Limits], dt: float
    ) -> None:
        n = len(configs)
        self.configs, self.limits = configs, limits

        def arr(values: list[float]) -> np.ndarray:
            return np.array(values, dtype=float)

        windows = {max(2, round(c.stall_time / dt)) for c in configs}
        assert len(windows) == 1, "a batch has one stall window"
        self.window = windows.pop()
        self.spike_gate = arr([c.spike_gate for c in configs])
        self.implausible_periods = np.array([c.implausible_periods for c in configs])
        self.stall_fraction = arr([c.stall_voltage_fraction for c in configs])
        self.stall_motion = arr([c.stall_motion for c in configs])
        self.retreats = np.array(
            [c.on_sensor_loss == "retreat" and c.retreat_position is not None for c in configs]
        )
        self.ke = arr([p.ke for p in params])
        self.current_span = arr([p.R * lim.clutch_current for p, lim in zip(params, limits, strict=True)])
        self.clutch = arr([lim.clutch_current for lim in limits])
        self.soft_min = arr([lim.stroke_min + c.soft_margin for lim, c in zip(limits, configs, strict=True)])
        self.soft_max = arr([lim.stroke_max - c.soft_margin for lim, c in zip(limits, configs, strict=True)])
        self.braked = np.zeros(n, dtype=bool)
        self.unsupported = np.zeros(n, dtype=bool)
        self.events: list[list[SafetyEvent]] = [[] for _ in range(n)]
        self.rejected_samples = np.zeros(n, dtype=int)
        self.envelope_clamps = np.zeros(n, dtype=int)
        self.reacquired = np.zeros(n, dtype=int)
        self._implausible = np.zeros(n, dtype=int)
        self._pushing = np.zeros(n, dtype=int)
        self._ring = np.zeros((self.window, n))  # the last used positions (Supervisor._stall_z)
        self._used = np.zeros(n, dtype=int)
        self._use, self._reacquire, self._persistent = (np.zeros(n, dtype=bool) for _ in range(3))
        self._verdict, self._moved = np.zeros(n, dtype=np.int8), np.zeros(n)
        from drivers import kernels  # (numba: only the batch path pays its import)

        self._kernels = kernels

    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """What :func:`hil.bench.periods.ordinary_periods` checks, in its order (held, in place)."""
        return (
            self.spike_gate, self.implausible_periods, self.braked, self._implausible,
            self.rejected_samples, self.reacquired, self._ring, self._used, self._use,
            self._reacquire, self._persistent, self.clutch, self.stall_fraction, self.stall_motion,
            self._pushing, self._verdict, self._moved, self.ke, self.current_span, self.soft_min,
            self.soft_max, self.envelope_clamps,
        )  # fmt: skip

    def trip(
        self, t: float, runs: np.ndarray, kind: str, cause: Callable[[int], str], sensor_loss: bool = False
    ) -> None:
        """Record a fault in the runs ``runs`` (a mask) that are not braked yet; brake them."""
        assert kind in DETECTED_FAULTS, f"{kind!r}: add it to DETECTED_FAULTS, which criteria name"
        for r in np.flatnonzero(runs & ~self.braked).tolist():
            if sensor_loss and self.retreats[r]:
                self.unsupported[r] = True
            self.events[r].append(SafetyEvent(t, kind, cause(r), "brake"))
            self.braked[r] = True

    def use_measurement(self, t: float, z: np.ndarray, x_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`Supervisor.use_measurement` (every sample is new: no latency, no dropouts);
        returns the masks of samples to use and of those that restart the estimator."""
        use, reacquire, persistent = self._use, self._reacquire, self._persistent
        self._kernels.use_samples(
            z, x_pred, self.spike_gate, self.implausible_periods, self.braked, self._implausible,
            self.rejected_samples, self.reacquired, self._ring, self._used, use, reacquire, persistent,
        )  # fmt: skip
        if persistent.any():
            count = self._implausible.copy()
            self.trip(
                t,
                persistent,
                "sensor-implausible",
                lambda r: implausible_cause(int(count[r]), self.configs[r]),
                True,
            )
        return use, reacquire

    def check_plant(
        self,
        t: float,
        faults: tuple[np.ndarray, np.ndarray],
        current: np.ndarray,
        u_applied: np.ndarray,
        supply: np.ndarray,
    ) -> None:
        """:meth:`Supervisor.check_plant` of the runs not braked; ``faults`` are the masks of the
        drives' overcurrent and end-stop bits (the tripping bits a simulated drive sets)."""
        overcurrent, end_stop = faults
        verdict, moved = self._verdict, self._moved
        found = self._kernels.plant_checks(
            self.braked, overcurrent, end_stop, current, u_applied, supply, self.clutch, self.stall_fraction,
            self.stall_motion, self._pushing, self._ring, self._used, verdict, moved,
        )  # fmt: skip
        if not found:
            return
        self.trip(
            t,
            verdict == 1,
            "drive-fault",
            lambda r: drive_fault_cause(fault_bits(overcurrent[r], end_stop[r])),
        )
        self.trip(
            t, verdict == 2, "overcurrent", lambda r: overcurrent_cause(float(current[r]), self.limits[r])
        )
        self.trip(
            t,
            verdict == 3,
            "stall",
            lambda r: stall_cause(self.configs[r], float(supply[r]), float(moved[r])),
        )

    def envelope(
        self, t: float, u: np.ndarray, v_hat: np.ndarray, x_hat: np.ndarray, supply: np.ndarray
    ) -> np.ndarray:
        """:meth:`Supervisor.envelope` of the runs not braked (0 V for the braked ones)."""
        out = np.empty(len(u))
        bad = self._kernels.envelope(
            u, v_hat, x_hat, supply, self.ke, self.current_span, self.soft_min, self.soft_max, self.braked,
            self.envelope_clamps, out,
        )  # fmt: skip
        if bad:
            self.trip(t, ~np.isfinite(u), "software", lambda r: command_cause(float(u[r])))
        return out
