"""Model validation: simulate a measured experiment and score the model against it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.plant import Limits
from hil.data.files import save_figure
from hil.ident.experiment import Experiment


@dataclass(frozen=True)
class Simulated:
    """The model's response on the experiment's time grid (SI units)."""

    position: np.ndarray
    velocity: np.ndarray
    u: np.ndarray
    current: np.ndarray
    force: np.ndarray  # force applied by the drive (N)


def initial_state(exp: Experiment) -> tuple[float, float, float]:
    """The state the data start in, as far as they tell: the first position, a speed from a
    quadratic through the first 20 samples (robust to noise and to a start under
    acceleration), the first current (else 0)."""
    head = min(20, len(exp.t))
    v0 = float(np.polyfit(exp.t[:head] - exp.t[0], exp.position[:head], 2)[1])
    i0 = float(exp.current[0]) if exp.current is not None else 0.0
    return float(exp.position[0]), v0, i0


def simulate(
    exp: Experiment, values: dict[str, float] | None = None, x0: tuple[float, float, float] | None = None
) -> Simulated:
    """Run the model through the experiment from ``x0`` (default :func:`initial_state`).

    Open loop: the measured input drives the model. Closed loop: the measured reference drives
    the model through the experiment's controller (its gains, its 2-tap FIR speed, its
    saturation), as the real loop ran. The stroke, supply and clutch are the experiment's
    (a run's bench), else there are none beyond the controller's. The plant is its
    integrator's step a period, in compiled code (:func:`drivers.kernels.held_period`; numba,
    imported here: a command that does not simulate does not pay its import).
    """
    from drivers.batch import SimulatedDrives
    from drivers.simulated import SensorConfig
    from hil.ident.kernels import pd_steps

    params, offset = exp.plant(values or {})
    dt = exp.dt
    limits = exp.limits or Limits(-1e9, 1e9, np.inf, np.inf)
    x = x0 if x0 is not None else initial_state(exp)
    start = np.array([x], dtype=float)
    # (its energy ledger's weights, unused here, overflow for a force-mode drive's 1 us lag)
    with np.errstate(over="ignore", invalid="ignore"):
        plant = SimulatedDrives([params], [limits], [SensorConfig()], dt, start, [exp.substeps])
    plant.load_force[0] = offset
    pd = exp.closed_loop
    if pd is None:
        us = np.asarray(exp.u, dtype=float)
        states = plant.held(x, us)
    else:
        reference = exp.reference if exp.reference is not None else exp.position  # (closed loop has one)
        states, us = np.empty((len(exp.t) + 1, 3)), np.empty(len(exp.t))
        q_prev = x[0] - x[1] * dt  # the controller's FIR has seen the motion before t0
        gains = (pd.kp * pd.kv, pd.kv, pd.saturation, dt)
        reference = np.ascontiguousarray(reference, dtype=float)
        pd_steps(reference, gains, q_prev, plant.period_from(x), states, us)
    pos, cur = states[:-1, 0].copy(), states[:-1, 2].copy()
    force = params.kf * (us / params.R if exp.drive_mode == "force" else cur)
    return Simulated(pos, speed_of(pos, dt), us, cur, force)


#: The speed both sides are scored on: a Savitzky-Golay derivative (quadratic over this many
#: seconds), the same filter on measured and simulated position. A bare finite difference of a
#: measured position is its noise: a perfect model scored 39.5 % error on it.
SPEED_WINDOW_S = 0.02


def speed_of(position: np.ndarray, dt: float) -> np.ndarray:
    """The speed (m/s) of a sampled ``position`` (m): :data:`SPEED_WINDOW_S`'s Savitzky-Golay derivative."""
    from scipy.signal import savgol_filter

    window = max(5, round(SPEED_WINDOW_S / dt) | 1)
    if len(position) < window:
        return np.gradient(position, dt)
    return np.asarray(savgol_filter(position, window, 2, deriv=1, delta=dt))


def compared_signals(exp: Experiment, sim: Simulated) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(name, unit, measured, model)`` of every signal the data allow comparing: position,
    speed (:func:`speed_of`, on both), and the current of a voltage-mode drive or the force."""
    rows = [
        ("position", "m", exp.position, sim.position),
        ("velocity", "m/s", speed_of(exp.position, exp.dt), sim.velocity),
    ]
    force = exp.measured_force()
    if exp.current is not None and exp.drive_mode == "voltage":
        rows.append(("current", "A", exp.current, sim.current))
    elif force is not None:
        rows.append(("force", "N", force, sim.force))
    return rows


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """``100 (1 - ||y - y_hat|| / ||y - mean y||)`` (100 is a perfect fit)."""
    return float(100.0 * (1.0 - np.linalg.norm(y - y_hat) / np.linalg.norm(y - np.mean(y))))


def relative_error_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """``100 ||y - y_hat|| / ||y||``, the EMPS benchmark's figure."""
    return float(100.0 * np.linalg.norm(y - y_hat) / np.linalg.norm(y))


def score(exp: Experiment, sim: Simulated) -> dict[str, dict[str, float]]:
    """Fit and relative error per signal of :func:`compared_signals`. Force is scored in closed
    loop only (the controller's output is a model output); in open loop a force-mode drive's
    force is its input."""
    return {
        name: {
            "fit_percent": fit_percent(y, y_hat),
            "relative_error_percent": relative_error_percent(y, y_hat),
        }
        for name, _, y, y_hat in compared_signals(exp, sim)
        if name != "force" or exp.closed_loop is not None
    }


def log_validation(rrd: Path, exp: Experiment, sim: Simulated) -> None:
    """Measured and simulated signals overlaid in a recording (``/validation/...``)."""
    import rerun.blueprint as rrb

    from hil.data.recording import log_series, open_recording

    rec = open_recording(f"validate {exp.name}", rrd)
    t = exp.t - exp.t[0]
    pairs = {name: (y, y_hat) for name, _, y, y_hat in compared_signals(exp, sim)}
    pairs["input"] = (exp.u, sim.u)
    for name, (measured, model) in pairs.items():
        log_series(rec, f"/validation/{name}/measured", t, measured)
        log_series(rec, f"/validation/{name}/model", t, model)
    rec.send_blueprint(
        rrb.Blueprint(rrb.Vertical(*(rrb.TimeSeriesView(name=n, origin=f"/validation/{n}") for n in pairs)))
    )
    rec.flush()
    rec.disconnect()


def plot_validation(png: Path, exp: Experiment, sim: Simulated, scores: dict[str, dict[str, float]]) -> None:
    """A PNG of measured against simulated signals, for people who would rather look."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = exp.t - exp.t[0]
    rows = compared_signals(exp, sim)
    fig, axes = plt.subplots(len(rows), 1, sharex=True, figsize=(10, 2.6 * len(rows)))
    for ax, (name, unit, measured, model) in zip(np.atleast_1d(axes), rows, strict=True):
        ax.plot(t, measured, lw=0.8, label="measured")
        ax.plot(t, model, lw=0.8, ls="--", label="model")
        s = scores.get(name)
        title = (
            f"{name}: fit {s['fit_percent']:.2f} %, rel. error {s['relative_error_percent']:.3g} %"
            if s
            else f"{name} (not scored: the drive's input)"
        )
        if name == "velocity":
            title += f"  (both: Savitzky-Golay derivative over {SPEED_WINDOW_S * 1e3:g} ms)"
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(unit)
        ax.legend(fontsize=8, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    fig.suptitle(f"{exp.name}: {exp.description}", fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)
