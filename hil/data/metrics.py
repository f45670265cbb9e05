"""Figures of merit of a run, computed from its trace after the loop has finished."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from drivers.cache import cached
from hil.config import Bench, Move, Scenario
from hil.control.feasibility import (
    MAX_BOUND_RATIO,
    FastestTf,
    NominalLoop,
    bound_of,
    fastest_feasible_tf,
    nominal_move,
)
from hil.control.optimum import optimal_move
from hil.data.outcome import LoopResult
from hil.data.trace import COLUMNS, TraceBuffer


def _percentiles(values: np.ndarray) -> tuple[float, float, float]:
    if values.size == 0:
        return (float("nan"),) * 3
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50), float(p99), float(values.max())


#: The most periods a drive's current sample may lag the command it was taken under.
MAX_CURRENT_LAG = 5


def row_durations(t: np.ndarray, dt: float) -> np.ndarray:
    """How long each row of a trace covers (s): to the next row, one period or more where the
    loop skipped periods (the drive holds its command through them); the last row, ``dt``."""
    return np.append(np.diff(t), dt)


def measured_energy(
    t: np.ndarray, u: np.ndarray, i: np.ndarray, v: np.ndarray, R: float, ke: float, dt: float
) -> tuple[float, float, int]:
    """Energy delivered and copper loss (J) from the command ``u`` (V, held from row k's ``t``
    to the next row's: one period, or longer where the loop skipped periods after a stall)
    and the sampled current ``i`` (A), and the samples' lag (rows) behind the commands.

    The winding's time constant L/R (0.25 ms) is shorter than a period, so a current sample is
    the quasi-static ``(u - ke v) / R`` (``v``: the estimated speed, m/s) of the command it was
    taken under. The lag is the shift that fits that best: 1 for a sample at the end of its
    period (the simulated drive), more over a bus (the status frame's age). Period k is then
    ``u_k i_{k+lag}``. (The rectangle rule ``u_k i_k``, a sample from before the command took
    effect, put the copper loss above the energy delivered over CAN.)
    """
    quasi_static = (u - ke * np.nan_to_num(v)) / R
    residuals = []
    n = len(u)
    # (a lag is shorter than the trace: a run stopped in its first periods has a few rows, and
    # a longer lag's negative slice end paired rows with nothing)
    for lag in range(max(0, min(MAX_CURRENT_LAG, n - 1)) + 1):
        a, b = quasi_static[: n - lag], i[lag:]
        ok = np.isfinite(a) & np.isfinite(b)
        residuals.append(float(np.mean((a[ok] - b[ok]) ** 2)) if ok.any() else math.inf)
    lag = int(np.argmin(residuals))
    held, during = u[: len(u) - lag], i[lag:]
    lasts = row_durations(t, dt)[: len(held)]
    return float(np.nansum(held * during * lasts)), float(np.nansum(R * during * during * lasts)), lag


def current_drive_energy(
    t: np.ndarray, i: np.ndarray, v: np.ndarray, R: float, ke: float, dt: float
) -> tuple[float, float]:
    """Energy delivered and copper loss (J) of a drive that closes its own current loop, from
    its measured current ``i`` (A) and the estimated speed ``v`` (m/s): the terminal voltage is
    the quasi-static ``R i + ke v`` (the winding's L/R is shorter than a period), held from each
    row to the next."""
    lasts = row_durations(t, dt)
    copper = R * i * i * lasts
    return float(np.nansum(copper + ke * np.nan_to_num(v) * i * lasts)), float(np.nansum(copper))


def move_cost(
    t: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    move: Move,
    Q: np.ndarray,
    R: np.ndarray,
    S: np.ndarray,
    dt: float,
) -> float:
    """The paper's cost J (7) over one move, in error coordinates, J in the weights' units.

    The running cost of each row counts for the time the row covers, to the next row: one
    period, or more where the loop skipped periods after a stall (the drive held the command
    through them; counted as one period, they dropped out of J, which fell below J*). The last
    row, the stop, is no period.
    """
    lasts = row_durations(t, dt)
    in_move = (t >= move.t_start - 1e-12) & (t < move.t_end - 1e-12) & (np.arange(len(t)) < len(t) - 1)
    e = x[in_move] - np.array([move.target, 0.0, 0.0])
    running = np.einsum("ki,ij,kj->k", e, Q, e) + R[0, 0] * u[in_move] ** 2
    end = int(np.argmin(np.abs(t - move.t_end)))
    e_f = x[end] - np.array([move.target, 0.0, 0.0])
    return float(0.5 * e_f @ S @ e_f + 0.5 * np.sum(running * lasts[in_move]))


#: Per-move figures of :func:`analyse_move` (``None`` where not analysed).
MOVE_ANALYSIS = (
    "feasibility_of",
    "nominal_peak_voltage_v",
    "nominal_final_error_m",
    "nominal_settled_error_m",
    "tf_feasible",
    "min_time_bound_s",
    "min_time_bound_method",
    "tf_ratio_to_bound",
    "min_feasible_tf_s",
    "min_feasible_tf_resolution_s",
    "min_feasible_tf_method",
    "optimal_cost_j",
    "cost_ratio",
    "optimal_peak_voltage_v",
    "optimal_peak_current_a",
    "optimal_method",
)


def analyse_move(
    design: NominalLoop, bench: Bench, x0: tuple[float, float, float], m: Move
) -> dict[str, Any]:
    """The nominal move of the run's own loop ``design`` (feasibility of its t_f), the physical
    bound, the fastest feasible t_f and ``J*`` of move ``m`` from the state ``x0`` it started
    in: LPs, QPs and nominal simulations, about a second a move, computed once for the same
    move, design and code (:func:`drivers.cache.cached`)."""
    if not design.inputs:
        return _analyse_move(design, bench, x0, m)
    start = tuple(round(v, 12) for v in x0)  # (a state read back from a trace: its last bits)
    inputs = (design.inputs, bench.without_records(), start, m.target, m.tf, m.minimum_time)
    return cached("analysis", inputs, lambda: _analyse_move(design, bench, x0, m))


def _analyse_move(
    design: NominalLoop, bench: Bench, x0: tuple[float, float, float], m: Move
) -> dict[str, Any]:
    dt, tol = bench.loop.dt, bench.controller.arrival_tolerance
    nominal = nominal_move(
        design, bench.plant, bench.limits, x0, m.target, m.tf, bench.substeps, m.minimum_time
    )
    # The bound is the actuator's own: the simulated plant, where it differs from the model.
    bound = bound_of(bench.simulated_plant, bench.limits, x0, m.target, dt, bench.substeps)
    fastest = _fastest(design, bench, x0, m, bound.time_s) if bound and design.scan else None
    w = bench.controller.weights
    optimum = optimal_move(
        bench.simulated_plant,
        bench.limits,
        w.Q,
        float(w.R[0, 0]),
        w.S,
        x0,
        m.target,
        m.tf,
        dt,
        bench.substeps,
    )
    return {
        "feasibility_of": design.name,
        "optimal_cost_j": optimum.cost if optimum else None,
        "optimal_peak_voltage_v": optimum.peak_voltage if optimum else None,
        "optimal_peak_current_a": optimum.peak_current if optimum else None,
        "optimal_method": optimum.method
        if optimum
        else "none: Q or S is indefinite, cost (7) has no minimum",
        "nominal_peak_voltage_v": nominal.peak_voltage,
        "nominal_final_error_m": nominal.final_error,
        "nominal_settled_error_m": nominal.settled_error,
        "tf_feasible": nominal.feasible(bench.limits, tol),
        "min_time_bound_s": bound.time_s if bound else None,
        "min_time_bound_method": bound.method if bound else None,
        "tf_ratio_to_bound": m.tf / bound.time_s if bound else None,
        "min_feasible_tf_s": fastest.tf_s if fastest else None,
        "min_feasible_tf_resolution_s": fastest.resolution_s if fastest else None,
        "min_feasible_tf_method": _fastest_method(design, bound, fastest),
    }


def _fastest_method(design: NominalLoop, bound: Any, fastest: FastestTf | None) -> str | None:
    """How the fastest feasible t_f was found, or why there is none."""
    if fastest is not None:
        return fastest.method
    if bound is None:
        return None
    if not design.scan:
        return f"not scanned: {design.name} solves an equation each period (a scan would take minutes)"
    return f"none feasible for {design.name} up to {MAX_BOUND_RATIO:g} x the physical bound"


#: Fastest feasible t_f found in this process, by everything it depends on (a sweep's cells
#: that differ only in their own t_f share one scan).
_FASTEST: dict[bytes, FastestTf | None] = {}


def _fastest(
    design: NominalLoop, bench: Bench, x0: tuple[float, float, float], m: Move, bound_s: float
) -> Any:
    """:func:`fastest_feasible_tf` of the move, once per distinct loop, model and move in a process."""
    import pickle

    tol = bench.controller.arrival_tolerance
    key = pickle.dumps(
        (design.name, bench.plant, bench.limits, bench.controller, bench.estimator, bench.loop.dt,
         bench.substeps, tuple(round(v, 12) for v in x0), m.target, bound_s, m.minimum_time)
    )  # fmt: skip
    if key not in _FASTEST:
        if len(_FASTEST) >= 256:
            _FASTEST.clear()
        _FASTEST[key] = fastest_feasible_tf(
            design, bench.plant, bench.limits, x0, m.target, tol, bound_s, bench.substeps, m.minimum_time
        )
    return _FASTEST[key]


def compute_metrics(
    scenario: Scenario,
    controller_name: str,
    estimator_name: str,
    drive_name: str,
    trace: TraceBuffer,
    result: LoopResult,
    design: NominalLoop | None,
    analysis: bool = True,
    energy: dict[str, float] | None = None,
) -> dict[str, Any]:
    """``metrics.json`` content. True state where the drive knows it, measured otherwise."""
    bench = scenario.bench
    dt = bench.loop.dt
    data = trace.table()
    col = {name: data[:, n] for n, name in enumerate(COLUMNS)}
    t, u = col["t"], col["u"]
    has_truth = not np.all(np.isnan(col["x"]))
    pos = col["x"] if has_truth else col["x_meas"]
    cur = col["i"] if has_truth else col["i_meas"]
    w = bench.controller.weights
    by_current = bench.drive.interface == "current"
    v_est = col["v"] if has_truth else col["v_hat"]
    measured = measured_energy(t, u, cur, v_est, bench.plant.R, bench.plant.ke, dt)
    motor = bench.simulated_plant  # (the motor's R and ke: a current drive's model has neither)
    no_current = bool(np.all(np.isnan(cur)))
    by_drive = (
        None
        if energy or not by_current or no_current
        else current_drive_energy(t, cur, v_est, motor.R, motor.ke, dt)
    )
    # The simulated drive's ledger; a current drive's, from R i + ke v; else from u and i.
    delivered, copper = (
        (energy["delivered_j"], energy["copper_j"])
        if energy
        else (by_drive or (None, None))
        if by_current
        else (measured[0], measured[1])
    )
    # The state J (7) is taken of: the true one where simulated; else the measured position
    # (the estimate where a period had none), the estimated speed and the measured current.
    if has_truth:
        cost_state = np.column_stack([col["x"], col["v"], col["i"]])
    else:
        position = np.where(np.isfinite(col["x_meas"]), col["x_meas"], col["x_hat"])
        current = col["i_hat"] if no_current else np.where(np.isfinite(cur), cur, col["i_hat"])
        cost_state = np.column_stack([position, col["v_hat"], current])

    moves = []
    for m in scenario.moves:
        if m.t_start > t[-1]:
            break
        end = int(np.argmin(np.abs(t - m.t_end)))
        entry: dict[str, Any] = {
            "t_start_s": m.t_start,
            "tf_s": m.tf,
            "target_m": m.target,
            "final_position_error_m": float(abs(pos[end] - m.target)),
        }
        entry["cost_j"] = move_cost(t, cost_state, u, m, w.Q, w.R, w.S, dt)
        if design is not None:
            start = int(np.argmin(np.abs(t - m.t_start)))
            src = ("x", "v", "i") if has_truth else ("x_hat", "v_hat", "i_hat")
            x0 = (float(col[src[0]][start]), float(col[src[1]][start]), float(col[src[2]][start]))
            entry.update(dict.fromkeys(MOVE_ANALYSIS))
            if analysis and all(map(math.isfinite, x0)):
                entry.update(analyse_move(design, bench, x0, m))
                if entry.get("cost_j") is not None and entry["optimal_cost_j"]:
                    entry["cost_ratio"] = entry["cost_j"] / entry["optimal_cost_j"]
        moves.append(entry)

    last = moves[-1] if moves else None
    if scenario.is_open_loop:
        tf = scenario.duration
        final_error = None
    else:
        # Both of the last move (the state the run ends in); each move has its own in "moves".
        tf = last["tf_s"] if last else scenario.moves[0].tf
        final_error = last["final_position_error_m"] if last else None
    body = slice(0, max(len(t) - 1, 0))  # the final row is the stop, not a period
    jit = _percentiles(col["jitter_us"][body])
    est_p = _percentiles(col["estimator_us"][body])
    ctl_p = _percentiles(col["controller_us"][body])
    optimal_cost = _total(moves, "optimal_cost_j")
    metrics: dict[str, Any] = {
        "scenario": scenario.name,
        "controller": controller_name,
        "estimator": estimator_name,
        "drive": drive_name,
        "end_reason": result.reason,
        "tf_s": tf,
        "final_position_error_m": final_error,
        "max_abs_voltage_v": float(np.nanmax(np.abs(u))),
        "max_abs_demand_v": float(np.nanmax(np.abs(col["u_demand"]))),
        "max_abs_current_a": float(np.nanmax(np.abs(cur))) if not np.all(np.isnan(cur)) else None,
        # Exact (the plant's own integrals over every period) where the drive is simulated;
        # from the measured current (:func:`measured_energy`) over CAN.
        # Without the simulated drive's ledger, from u and i; a current set-point is no voltage.
        "energy_delivered_j": delivered,
        "copper_loss_j": copper,
        # (the lag, in periods, of the current samples those two came from, when they did)
        "current_lag_periods": None if energy or by_current else measured[2],
        "energy": energy,
        "cost_j": float(sum(m.get("cost_j", 0.0) for m in moves)) if moves else None,
        "cost_state": "true" if has_truth else "measured position and current, estimated speed",
        # Why a figure is missing, where one is.
        "not_computed": {
            **(
                {k: "the drive reports no current" for k in ("energy_delivered_j", "copper_loss_j")}
                if no_current and not energy
                else {}
            ),
            **({"cost_j": "no move started"} if not moves else {}),
        },
        # J* of every move (analysis), and the run's J against it (moves whose J* exists).
        "optimal_cost_j": optimal_cost,
        "cost_ratio": (
            sum(m["cost_j"] for m in moves if m.get("cost_ratio")) / optimal_cost if optimal_cost else None
        ),
        "tf_feasible": (
            all(m["tf_feasible"] for m in moves)
            if moves and design and all(m["tf_feasible"] is not None for m in moves)
            else None
        ),
        "min_feasible_tf_s": last.get("min_feasible_tf_s") if last else None,
        # Feasibility and the nominal figures are of the run's own controller and estimator.
        "feasibility_of": design.name if design else None,
        "min_time_bound_s": last.get("min_time_bound_s") if last else None,
        "tf_ratio_to_bound": last.get("tf_ratio_to_bound") if last else None,
        "supply_voltage_v": bench.limits.supply_voltage,
        "clutch_current_a": bench.limits.clutch_current,
        "arrival_tolerance_m": bench.controller.arrival_tolerance,
        # u is the terminal voltage (V), or a current set-point (A) to a drive's current loop;
        # supply_voltage_v then holds the current limit (hil.config.model_bench).
        "command_interface": bench.drive.interface,
        "estimation_rms": _estimation_rms(col) if has_truth else None,
        "loop": {
            "rate_hz": bench.loop.rate_hz,
            "steps": result.steps,
            "overruns": result.overruns,
            "skipped_periods": result.skipped_periods,
            "longest_stall_ms": result.longest_stall_s * 1e3,
            "max_stall_s": bench.loop.max_stall_s,
            "jitter_p50_us": jit[0],
            "jitter_p99_us": jit[1],
            "jitter_max_us": jit[2],
            "step_p50_us": _percentiles(col["step_us"][body])[0],
            "step_p99_us": _percentiles(col["step_us"][body])[1],
        },
        "step_time_us": {
            "controller_p50": ctl_p[0],
            "controller_p99": ctl_p[1],
            "estimator_p50": est_p[0],
            "estimator_p99": est_p[1],
        },
        "planning_us_max": max(result.planning_us) if result.planning_us else None,
        "moves": moves,
        "faults": result.faults,
        "error_traceback": result.error,
        "recorder_errors": trace.errors,
        "recorder_forced_tasks": trace.forced_tasks,  # writes run without slack (backlog bound)
        "wall_s": result.wall_s,
    }
    return metrics


def _total(moves: list[dict[str, Any]], key: str) -> float | None:
    """The sum of a per-move figure over the moves that have it (``None``: none has)."""
    values = [m[key] for m in moves if m.get(key) is not None]
    return float(sum(values)) if values else None


def _estimation_rms(col: dict[str, np.ndarray]) -> dict[str, float]:
    body = slice(0, -1)  # the final row is the stop, not an estimate
    rms = {}
    for q in ("x", "v", "i"):
        error = col[f"{q}_hat"][body] - col[q][body]
        error = error[np.isfinite(error)]
        # (none: a run stopped before its first period, or a drive that does not know the truth)
        rms[q] = float(np.sqrt(np.mean(error**2))) if error.size else math.nan
    return rms
