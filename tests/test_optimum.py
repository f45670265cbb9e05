"""J*, the optimum of a move's cost (7) on the real plant: against a different method (single
shooting on the nonlinear model), against the finite-horizon LQR's closed form without friction,
and below the cost of every controller on every packaged move; and the friction-aware
controller that reaches it."""

from __future__ import annotations

import dataclasses
import json
import subprocess

import numpy as np
import pytest
import scipy.linalg
from helpers import HIL, HIL_ENV, ROOT
from reference import TABLE1, shooting_optimum

from hil.bench.batch import simulate_batch
from hil.bench.runner import RunOptions, simulate_run
from hil.config import ConfigError, load_bench, load_scenario, scenario_names
from hil.control import plans_minimum_time
from hil.control.bound import minimum_time
from hil.control.optimum import GridProblem, grid_cost, optimal_move
from hil.data.metrics import move_cost
from hil.data.recording import read_rrd
from hil.data.trace import INDEX

PAPER = ("paper-tf2", "paper-tf2.5", "paper-tf3")


def optimum_of(scenario, x0, move, plant=None):
    b = scenario.bench
    w = b.controller.weights
    return optimal_move(
        plant or b.simulated_plant, b.limits, w.Q, float(w.R[0, 0]), w.S, x0, move.target, move.tf, b.loop.dt,
        b.substeps,
    )  # fmt: skip


@pytest.mark.parametrize("name", PAPER)
def test_j_star_agrees_with_single_shooting(name):
    """Two methods, 0.1 %: direct QPs to a fixed point on the real plant, and L-BFGS-B with the
    exact adjoint gradient on the nonlinear model written in tests/reference.py."""
    scenario = load_scenario(name, load_bench())
    b, m = scenario.bench, scenario.moves[0]
    w = b.controller.weights
    direct = optimum_of(scenario, scenario.initial_state, m)
    shooting, u = shooting_optimum(
        TABLE1,
        b.limits.supply_voltage,
        w.Q,
        float(w.R[0, 0]),
        w.S,
        scenario.initial_state,
        m.target,
        m.tf,
        b.loop.dt,
    )
    assert direct is not None
    assert abs(direct.cost - shooting) <= 1e-3 * shooting, (direct.cost, shooting)
    assert np.max(np.abs(direct.u - u)) < 0.02 * np.max(np.abs(u))  # the same input, to 2 %


def test_j_star_without_friction_is_the_finite_horizon_lqr_cost():
    """Friction off, the plant is linear: the grid QP's optimum is 1/2 e0' P0 e0 of the discrete
    Riccati recursion (computed here, on scipy's ZOH) to 1e-9, by either solver; J* on the real
    plant to 1e-6 (it locates the start's speed reversal to within a sub-step)."""
    bench = load_bench()
    scenario = load_scenario("paper-tf2", bench)
    linear = dataclasses.replace(bench.plant, Fc=0.0, Fm=1e-300)  # (no force is held at rest)
    w, dt, m, b = bench.controller.weights, bench.loop.dt, scenario.moves[0], scenario.bench
    A = np.array(
        [
            [0, 1, 0],
            [0, -linear.beta / linear.M, linear.kf / linear.M],
            [0, -linear.ke / linear.L, -linear.R / linear.L],
        ]
    )
    big = np.zeros((4, 4))
    big[:3, :3], big[2, 3] = A, 1 / linear.L
    E = scipy.linalg.expm(big * dt)
    Ad, Bd = E[:3, :3], E[:3, 3:]
    N = round(m.tf / dt)
    P = w.S.copy()
    for _ in range(N):
        K = np.linalg.solve(w.R * dt + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        P = w.Q * dt + Ad.T @ P @ (Ad - Bd @ K)
    x0 = np.asarray(scenario.initial_state)
    e0 = x0 - np.array([m.target, 0.0, 0.0])
    lqr = 0.5 * e0 @ P @ e0
    problem = GridProblem(Ad, Bd[:, 0], w.Q * dt, float(w.R[0, 0]) * dt, w.S, x0, m.target, N, b.limits)
    for force_qp in (False, True):
        u, how = problem.solve(np.zeros((N, 3)), force_qp=force_qp)
        e = np.empty((N + 1, 3))
        e[0] = e0
        for k in range(N):
            e[k + 1] = Ad @ e[k] + Bd[:, 0] * u[k]
        J = grid_cost(e, u, 0.0, w.Q, float(w.R[0, 0]), w.S, dt)
        assert abs(J - lqr) <= 1e-9 * lqr, (how, J, lqr)
    best = optimal_move(
        linear, b.limits, w.Q, float(w.R[0, 0]), w.S, scenario.initial_state, m.target, m.tf, dt
    )
    assert best is not None
    assert abs(best.cost - lqr) <= 1e-6 * lqr, (best.cost, lqr)


def test_an_indefinite_weight_has_no_optimum():
    scenario = load_scenario("paper-printed-weights", load_bench())
    assert optimum_of(scenario, scenario.initial_state, scenario.moves[0]) is None


CONTROLLERS = ("fast-sdre", "lqr", "pid", "sdre", "friction-lqr")


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_no_controller_beats_the_optimum_on_any_packaged_move(controller):
    """Every packaged scenario without injected faults, every move: J >= J* from the state the
    move started in (J* on the same plant, grid and cost; 1e-9 for rounding). The runs step
    together on the batch path where the controller has a batch form (the protocol loop's
    runs to 1e-9: tests/test_batch.py), else on the protocol loop."""
    bench = load_bench()
    checked = 0
    scenarios = []
    for name in scenario_names():
        scenario = load_scenario(name, bench)
        S = scenario.bench.controller.weights.S
        if scenario.faults or scenario.is_open_loop or np.linalg.eigvalsh(S).min() < 0:
            continue  # (an indefinite S: no optimum, see the test above)
        if controller == "sdre" and scenario.duration > 10:
            continue  # (an ARE a period: the 60 s profiles alone would take a minute)
        if any(m.minimum_time for m in scenario.moves) and not plans_minimum_time(controller):
            continue  # (tf = "min" is refused to a controller that cannot plan it)
        scenarios.append(scenario)
    options = RunOptions(controller=controller, estimator="kf", analysis=False, record=False)
    runs, _stats = simulate_batch(scenarios, [options] * len(scenarios))
    for scenario, (_metrics, trace) in zip(scenarios, runs, strict=True):
        table = trace.table()
        t = table[:, INDEX["t"]]
        x = table[:, [INDEX["x"], INDEX["v"], INDEX["i"]]]
        w = scenario.bench.controller.weights
        for m in scenario.moves:
            start = int(np.argmin(np.abs(t - m.t_start)))
            best = optimum_of(scenario, tuple(x[start]), m)
            J = move_cost(t, x, table[:, INDEX["u"]], m, w.Q, w.R, w.S, scenario.bench.loop.dt)
            assert best.cost * (1 - 1e-9) <= J, (scenario.name, m, J, best.cost)
            checked += 1
    # Moves checked (sdre: the short scenarios; all but friction-lqr: not paper-min-time's).
    assert checked >= {"sdre": 6, "friction-lqr": 19}.get(controller, 18)


@pytest.mark.parametrize("name", PAPER)
def test_friction_lqr_reaches_the_optimum(name):
    """The run's own figures: J/J* <= 1.005 on the true state, <= 1.01 with the Kalman filter,
    and with the filter J/J* within 0.5 % and the peak command within 10 % of the true state's."""
    scenario = load_scenario(name, load_bench())
    runs = {
        est: simulate_run(scenario, RunOptions(controller="friction-lqr", estimator=est, record=False))[0]
        for est in ("none", "kf")
    }
    true_state, filtered = runs["none"], runs["kf"]
    assert true_state["cost_ratio"] <= 1.005
    assert filtered["cost_ratio"] <= 1.01
    assert filtered["cost_ratio"] <= true_state["cost_ratio"] * 1.005
    assert abs(filtered["max_abs_voltage_v"] / true_state["max_abs_voltage_v"] - 1) <= 0.10
    assert filtered["final_position_error_m"] <= scenario.bench.controller.arrival_tolerance


@pytest.mark.parametrize("name", PAPER)
def test_the_tuned_filter_keeps_fast_sdre_close_to_its_true_state_run(name):
    scenario = load_scenario(name, load_bench())
    runs = {
        est: simulate_run(scenario, RunOptions(controller="fast-sdre", estimator=est, record=False))[0]
        for est in ("none", "kf")
    }
    assert abs(runs["kf"]["max_abs_voltage_v"] / runs["none"]["max_abs_voltage_v"] - 1) <= 0.10
    assert runs["kf"]["cost_ratio"] <= runs["none"]["cost_ratio"] * 1.005
    assert 0 < runs["kf"]["command_noise_v"] < 1.0  # V rms: what the estimate's noise adds
    assert runs["none"]["command_noise_v"] == 0.0  # on the true state the shadow is the controller


def test_friction_lqr_is_no_worse_than_fast_sdre_elsewhere():
    """The other packaged moves (the passing car, the road-width profile, the excitation): no
    higher cost than the paper's controller, and it arrives."""
    bench = load_bench()
    for name in ("passing-car", "road-width-profile", "ident-excitation"):
        scenario = load_scenario(name, bench)
        cost = {}
        for controller in ("fast-sdre", "friction-lqr"):
            m, _ = simulate_run(scenario, RunOptions(controller=controller, analysis=False, record=False))
            cost[controller] = m["cost_j"]
            assert m["passed"], (name, controller, m["measurements"])
        assert cost["friction-lqr"] <= cost["fast-sdre"], (name, cost)


@pytest.mark.parametrize("supply", [24.0, 48.0, 100.0])
def test_minimum_time_moves_arrive_within_2_percent_of_the_bound_and_stay(tmp_path, supply):
    """``tf = "min"`` on the paper move: t_f within 2 % of the physical bound (as the run reports
    it), at rest within the arrival tolerance at t_f and at the end, on the true state and with
    the Kalman filter."""
    path = tmp_path / "min.toml"
    text = (ROOT / "scenarios" / "paper-min-time.toml").read_text()
    path.write_text(text + f"\n[limits]\nsupply_voltage = {supply}\n")
    scenario = load_scenario(str(path), load_bench())
    (move,) = scenario.moves
    assert move.minimum_time
    tol = scenario.bench.controller.arrival_tolerance
    b = scenario.bench
    bound = minimum_time(
        b.simulated_plant, b.limits, scenario.initial_state, move.target, b.loop.dt, b.substeps
    )
    assert bound is not None and move.tf / bound.time_s <= 1.02, (move.tf, bound)
    for est in ("none", "kf"):
        options = RunOptions(controller="friction-lqr", estimator=est, record=False, analysis=False)
        m, trace = simulate_run(scenario, options)
        assert m["final_position_error_m"] <= tol
        assert abs(trace.table()[-1, INDEX["x"]] - move.target) <= tol  # and it stays
        assert m["passed"], m["measurements"]


@pytest.mark.parametrize(
    ("tf", "message"),
    [
        ('"fast"', "moves[0].tf: must be a time (s) or \"min\", got 'fast'"),
        ("-1", "moves[0].tf: must be positive, got -1"),
    ],
)
def test_a_tf_that_is_neither_a_time_nor_min_is_one_line(tmp_path, tf, message):
    path = tmp_path / "bad.toml"
    path.write_text(f"duration = 3.0\n[[moves]]\ntarget = 0.0\ntf = {tf}\n")
    with pytest.raises(ConfigError) as caught:
        load_scenario(str(path), load_bench())
    assert str(caught.value) == f"{path}: {message}"


def test_run_optimum_writes_the_optimal_trajectory_and_records_it(tmp_path):
    """``hil run --optimum``: optimal.csv holds the move's optimal states and inputs, its cost is
    the metrics' J*, and the recording has /optimal/x and /optimal/u beside the run's own."""
    out = tmp_path / "run"
    r = subprocess.run(
        [*HIL, "run", "paper-tf2", "--optimum", "--out", str(out)],
        capture_output=True,
        text=True,
        env=HIL_ENV,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    rows = np.genfromtxt(out / "optimal.csv", delimiter=",", names=True)
    w = load_bench().controller.weights
    x = np.column_stack([rows["x"], rows["v"], rows["i"]])
    J = grid_cost(x, rows["u"][:-1], 0.0, w.Q, float(w.R[0, 0]), w.S, rows["t"][1] - rows["t"][0])
    assert abs(J - m["moves"][0]["optimal_cost_j"]) <= 1e-12 * J
    recorded = read_rrd(out / "run.rrd")
    t, values = recorded["/optimal/x"]
    assert np.allclose(values, rows["x"]) and np.allclose(t, rows["t"])
    assert len(recorded["/optimal/u"][1]) == len(rows) - 1
    assert "J/J* = " in r.stdout
