"""The bench's own data as an experiment: a run folder, a ``trace.csv`` or a CAN log.

No experiment file is needed: the columns are the toolkit's own, the model's start values and
limits are the run's bench (``bench.resolved.toml`` beside the data, else the bench in force),
and the data are cleaned as a run leaves them:

- the final row (the stop: 0 V, no measurement) and samples the loop did not use (``stale``)
  are left out or filled;
- periods the loop skipped after a stall (``t`` jumps), and the jittered time stamps of a CAN
  log, are resampled onto the control grid: the command held (zero-order hold, as the drive
  applied it), position and current interpolated linearly. The experiment's notes say so;
- a run that detected a fault (and braked: the model has no brake) or had one injected is used
  only up to the first of them, as its ``metrics.json`` records; the notes say so.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hil.config import Bench, ConfigError, load_bench
from hil.data.files import PROVENANCE
from hil.data.readers import Table
from hil.data.readers.can_log import decode_can_log
from hil.data.readers.csv import read_csv
from hil.data.readers.mf4 import is_bus_logging, read_mf4
from hil.data.trace import TRACE_COLUMNS
from hil.ident.experiment import MODEL_PARAMETERS, Experiment, IdentifySettings

#: What a run lets identification see: the mechanics from position and current, the
#: electrics from the current's response to the voltage. ``kf`` is held (it scales ``M``,
#: ``beta`` and the friction together: not identifiable apart from them), and so is ``alpha``.
#: With the paper's ``alpha`` (2 s/m) the Stribeck term hardly decays at the speeds the
#: actuator reaches, so the data show the friction level ``Fm`` sharply and ``Fc`` only
#: through a term nearly collinear with ``beta``: its reported deviation says how little.
RUN_PARAMETERS = ("M", "beta", "Fc", "Fm", "R", "ke")


def experiment_from_run(path: Path) -> Experiment:
    """An :class:`Experiment` of a run folder, a ``trace.csv`` or ``trace.mf4`` of this toolkit,
    or a CAN log (``.asc``, ``.blf``, ``can.mf4``).

    Raises
    ------
    ConfigError
        Not one of those, or too little usable data.
    """
    folder = path if path.is_dir() else path.parent
    _check_voltage_commanded(folder)
    bench, bench_note = _bench_beside(folder)
    dt = bench.loop.dt
    notes = [bench_note]
    if path.is_dir():
        if not (path / "trace.csv").is_file():
            raise ConfigError(f"{path}: not a run folder (no trace.csv)")
        path = path / "trace.csv"
    if path.suffix == ".csv" or (path.suffix == ".mf4" and not is_bus_logging(path)):
        t, u, x, i = _from_trace(path, notes)  # trace.csv, or its trace.mf4
    else:
        t, u, x, i = _from_can_log(path, bench, notes)  # can.asc, .blf, or can.mf4
    t, u, x, i = _before_faults(path, folder, t, u, x, i, notes)
    t, u, x, i = _on_grid(path, t, u, x, i, dt, notes)
    model = {n: float(getattr(bench.plant, n)) for n in MODEL_PARAMETERS if hasattr(bench.plant, n)}
    model["offset"] = 0.0
    params = RUN_PARAMETERS if i is not None else ("M", "beta", "Fc")
    return Experiment(
        name=path.parent.name if path.name == "trace.csv" else path.stem,
        source=str(path),
        t=t,
        u=u,
        position=x,
        reference=None,
        current=i,
        drive_mode="voltage",
        closed_loop=None,
        model=model,
        identify=IdentifySettings(params, "output-error", 20.0, {}, 200),
        description=f"a run of this toolkit ({path.name}), its recorded command driving the model",
        notes=tuple(notes),
        limits=bench.limits,
        substeps=bench.substeps,
    )


def _check_voltage_commanded(folder: Path) -> None:
    """Refuse a run whose command was a current set-point (``metrics.json``): the model is
    identified from the terminal voltage, which a drive with its own current loop hides.

    Raises
    ------
    ConfigError
        One line.
    """
    metrics = folder / "metrics.json"
    try:
        interface = json.loads(metrics.read_text()).get("command_interface") if metrics.is_file() else None
    except (OSError, ValueError, AttributeError):
        return  # (_before_faults names an unreadable metrics file)
    if interface == "current":
        raise ConfigError(
            f"{folder}: a run of a current-commanded drive: its u is a current set-point, not the "
            "terminal voltage the model is identified from"
        )


#: The least data a fit is made from (s): a few mechanical time constants (M / beta = 0.18 s).
MIN_SPAN_S = 0.5


def _before_faults(
    path: Path,
    folder: Path,
    t: np.ndarray,
    u: np.ndarray,
    x: np.ndarray,
    i: np.ndarray | None,
    notes: list[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The data before the run's first detected or injected fault (``metrics.json``): after it
    the drive braked, or the plant or sensor was not the model's.

    Raises
    ------
    ConfigError
        Too little data before the fault.
    """
    metrics = folder / "metrics.json"
    if not metrics.is_file():
        return t, u, x, i
    try:
        safety = json.loads(metrics.read_text()).get("safety") or {}
        starts = [(float(e["t"]), f"detected {e['kind']}") for e in safety.get("events", [])]
        starts += [(float(e["t"]), f"injected {e['kind']}") for e in safety.get("injected", [])]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(f"{metrics}: not the metrics of a run: {exc}") from None
    if not starts:
        return t, u, x, i
    when, what = min(starts)
    keep = t < when
    if t[keep].size == 0 or t[keep][-1] - t[0] < MIN_SPAN_S:
        raise ConfigError(
            f"{path}: only {max(when - t[0], 0.0):.3g} s of data before the {what} fault at {when:g} s; "
            f"a fit needs {MIN_SPAN_S:g} s of fault-free data"
        )
    notes.append(
        f"used up to {when:g} s only: the run {what} there (after it, the drive braked or the plant changed)"
    )
    return t[keep], u[keep], x[keep], None if i is None else i[keep]


def _bench_beside(folder: Path) -> tuple[Bench, str]:
    resolved = folder / "bench.resolved.toml"
    if resolved.is_file():
        return load_bench(resolved), f"model start values and limits from {resolved}"
    bench = load_bench()
    named = f"; {PROVENANCE} names the run's bench" if (folder / PROVENANCE).is_file() else ""
    hint = f" (no bench.resolved.toml beside the data{named})"
    return bench, f"model start values and limits from the bench in force, {bench.source}{hint}"


def _from_trace(path: Path, notes: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    table: Table = read_csv(path) if path.suffix == ".csv" else read_mf4(path)
    missing = [c for c in ("t", "u", "x_meas") if c not in table]
    if missing:
        raise ConfigError(
            f"{path}: not a trace{path.suffix} of this toolkit (no {', '.join(missing)}; its columns are "
            f"{', '.join(TRACE_COLUMNS)}); describe other CSV files in an experiment .toml"
        )
    t, u, x = table["t"], table["u"], table["x_meas"].copy()
    i = table.get("i_meas")
    i = None if i is None or np.all(np.isnan(i)) else i.copy()
    if "stale" in table:
        unused = table["stale"] == 1
        x[unused] = np.nan  # a stale sample repeats an old one: not a measurement at t
        if i is not None:
            i[unused] = np.nan
    known = np.flatnonzero(np.isfinite(x))
    if known.size < 10:
        raise ConfigError(f"{path}: fewer than 10 measured positions")
    end = known[-1] + 1  # after it: the stop row(s), with no measurement
    if end < len(t):
        notes.append(f"the last {len(t) - end} row(s) (the stop, no measurement) left out")
    filled = int(np.sum(~np.isfinite(x[:end])))
    if filled:
        notes.append(f"{filled} samples the loop did not use (stale, lost or rejected) interpolated")
    return t[:end], u[:end], x[:end], None if i is None else i[:end]


def _from_can_log(
    path: Path, bench: Bench, notes: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    try:
        table = decode_can_log(path, bench.can)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    if len(table["time"]) < 10:
        raise ConfigError(
            f"{path}: fewer than 10 status frames of node {bench.can.node_id} "
            f"(ID {bench.can.status_id:#x}); another node's log needs its bench (--bench)"
        )
    steps = np.diff(table["time"])
    notes.append(
        f"CAN log: {len(steps) + 1} status frames of node {bench.can.node_id}, time stamps jittered "
        f"by {np.std(steps) * 1e6:.0f} us (std of the step)"
    )
    return table["time"], table["voltage_setpoint"], table["position"], table["current"]


def _on_grid(
    path: Path,
    t: np.ndarray,
    u: np.ndarray,
    x: np.ndarray,
    i: np.ndarray | None,
    dt: float,
    notes: list[str],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Everything on the uniform grid ``t0 + k dt``: ``u`` held, ``x`` and ``i`` interpolated."""
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise ConfigError(f"{path}: time stamps not increasing at row {k + 1} (t = {t[k + 1]:g} s)")
    n = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    grid = t[0] + dt * np.arange(n)
    on_grid = len(t) == n and np.allclose(t, grid, rtol=0, atol=1e-3 * dt)
    known = np.isfinite(x)
    if not on_grid:
        notes.append(
            f"resampled onto the {dt * 1e3:g} ms control grid ({len(t)} samples -> {n}): the command "
            "held, position and current interpolated"
        )
    held = u[np.clip(np.searchsorted(t, grid + 1e-6 * dt, side="right") - 1, 0, len(u) - 1)]
    x_grid = np.interp(grid, t[known], x[known])
    i_grid = None
    if i is not None:
        ki = np.isfinite(i)
        i_grid = np.interp(grid, t[ki], i[ki]) if ki.sum() >= 2 else None
    return grid - grid[0], held, x_grid, i_grid
