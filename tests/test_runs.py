"""End-to-end runs of the packaged scenarios through the CLI, checked against physics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import hil_then
from reference import open_loop_step

from hil.cli import main
from hil.data.trace import TRACE_COLUMNS, read_trace_csv


def run(tmp_path, *args: str, expect: int = 0):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["run", *args, "--out", str(out)])
    assert result.exit_code == expect, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    return metrics, read_trace_csv(out / "trace.csv"), result.output


@pytest.mark.parametrize("tf", ["2", "2.5", "3"])
def test_paper_moves_reach_the_target_in_tf(tmp_path, tf):
    m, tr, out = run(tmp_path, f"paper-tf{tf}")
    assert m["end_reason"] == "completed"
    assert m["tf_s"] == float(tf)
    # 0.1 m travelled; the arrival error is estimator-limited (sensor noise 10 um).
    assert m["final_position_error_m"] < 0.1e-3
    assert m["tf_feasible"] is True
    assert m["min_feasible_tf_s"] < float(tf)
    # The move needs more than 24 V: the scenario raised the supply and says so.
    assert 24.0 < m["max_abs_voltage_v"] <= 100.0
    assert "supply raised to 100 V" in out
    # Soft start: the stroke has not moved 1 mm after 20 ms; it moves monotonically to the target.
    k20 = int(np.searchsorted(tr["t"], 0.02))
    assert tr["x"][k20] > 0.099
    k_tf = int(np.searchsorted(tr["t"], float(tf)))
    assert np.all(np.diff(tr["x"][:k_tf]) <= 1e-9)
    assert m["estimation_rms"]["v"] < 5e-3


def test_shorter_tf_costs_more_voltage_and_energy(tmp_path):
    figures = []
    for tf in ("2", "3"):
        m, _, _ = run(tmp_path / tf, f"paper-tf{tf}")
        figures.append((m["max_abs_voltage_v"], m["copper_loss_j"]))
    assert figures[0][0] > figures[1][0] and figures[0][1] > figures[1][1]


def test_open_loop_scenario_matches_reference(tmp_path):
    m, tr, _ = run(tmp_path, "paper-open-loop")
    assert m["controller"] == "open-loop"
    ref = open_loop_step(-24.0, 0.1, 3.0)(tr["t"])
    # Every row, the last (t = 3 s, the stop) too: the plant is advanced over the last period
    # before the safe-stop row is recorded.
    assert tr["t"][-1] == 3.0
    assert np.max(np.abs(tr["x"] - ref[0])) < 10e-6
    assert abs(tr["x"][-1] - ref[0][-1]) < 1e-6
    assert np.all(tr["u"][:-1] == -24.0) and tr["u"][-1] == 0.0


def test_printed_weights_run_away_with_kilovolt_spikes(tmp_path):
    m, tr, out = run(tmp_path, "paper-printed-weights")
    assert "indefinite" in out
    assert m["max_abs_demand_v"] > 1000.0  # what the controller asked for
    assert m["max_abs_voltage_v"] < 200.0  # what the current envelope let through
    # Away from the target: the stroke moved out from 0.1 m while the target was 0.
    assert np.nanmax(tr["x"]) > 0.1 + 1e-3
    assert m["tf_feasible"] is False
    assert m["safety"]["events"] and tr["u"][-1] == 0.0


@pytest.mark.parametrize("controller", ["fast-sdre", "lqr", "pid"])
def test_every_controller_reaches_the_target(tmp_path, controller):
    m, tr, _ = run(tmp_path, "paper-tf3", "--controller", controller)
    assert m["controller"] == controller
    assert m["final_position_error_m"] < 0.5e-3
    assert abs(tr["x"][-1]) < 0.5e-3


def test_classic_sdre_stops_in_its_friction_deadband(tmp_path):
    """The classic SDRE is proportional in position: static friction holds the stroke where
    the drive force kf (K_x e) / R falls below the breakaway force Fm. Closed form of that
    deadband from scipy's ARE gain (A2 -> 0 at rest, friction entry frozen at v_min)."""
    import scipy.linalg

    from drivers.plant import PlantParams, linear_matrices

    # It fails the scenario's 0.5 mm criterion (exit status 1), and that is the finding.
    m, tr, _ = run(tmp_path, "paper-tf3", "--controller", "sdre", expect=1)
    assert [c["name"] for c in m["measurements"] if not c["passed"]] == ["final error at t_f"]
    p = PlantParams()
    A, B = linear_matrices(p)
    A[1, 1] -= p.Fm / (p.M * 1e-3)  # the SDC friction entry at rest (sdc_v_min = 1 mm/s)
    Rw = np.array([[1 / p.R]])
    P = scipy.linalg.solve_continuous_are(A, B, np.diag([1e6, p.beta, p.R]), Rw)
    K = (np.linalg.solve(Rw, B.T) @ P)[0]
    # At rest: u = -K_x e - K_i i and i = u / R, so the force is kf K_x e / (R + K_i).
    deadband = p.Fm * (p.R + K[2]) / (p.kf * K[0])
    assert 0 < abs(tr["x"][-1]) <= deadband * 1.05
    assert tr["v"][-2] == 0.0  # stuck, not creeping


@pytest.mark.parametrize("estimator", ["kf", "ukf", "none"])
def test_estimators_track_speed_and_current(tmp_path, estimator):
    m, _tr, _ = run(tmp_path, "paper-tf3", "--estimator", estimator)
    assert m["estimator"] == estimator
    rms = m["estimation_rms"]
    if estimator == "none":
        assert rms == {"x": 0.0, "v": 0.0, "i": 0.0}
    else:
        assert rms["v"] < 5e-3 and rms["i"] < 0.2
    assert m["final_position_error_m"] < 0.1e-3


def test_trace_layout_and_zero_order_hold(tmp_path):
    m, tr, _ = run(tmp_path, "paper-tf2")
    assert tuple(tr) == TRACE_COLUMNS
    n = len(tr["t"])
    assert n == m["loop"]["steps"] + 1 == 3001
    np.testing.assert_allclose(np.diff(tr["t"]), 1e-3, rtol=1e-9)
    assert tr["u"][-1] == 0.0 and np.isnan(tr["x_meas"][-1])
    # Row k's command acts from t_k: the current responds in the same period, i.e. i[k+1]
    # moves towards u[k]/R (electrical time constant 0.25 ms << 1 ms).
    k = 1000
    assert abs(tr["i"][k + 1] - (tr["u"][k] - 0.75 * tr["v"][k]) / 9.75) < 0.05


def test_virtual_time_is_deterministic(tmp_path):
    _, a, _ = run(tmp_path / "a", "paper-tf2")
    _, b, _ = run(tmp_path / "b", "paper-tf2")
    for col in TRACE_COLUMNS:
        if col != "wall_time":  # the wall clock, by definition not
            np.testing.assert_array_equal(a[col], b[col])


def test_passing_car_retracts_before_the_car_arrives_and_replans(tmp_path):
    m, tr, _out = run(tmp_path, "passing-car")
    moves = m["moves"]
    # Detected at 60 m and 25 m/s (t_f 2.4 s); at 1 s the car speeds to 30 m/s:
    # 35 m left at 30 m/s, arrival at 2.167 s. The re-plan keeps the stroke on time.
    assert [round(mv["tf_s"], 4) for mv in moves[:2]] == [2.4, round(35 / 30, 4)]
    arrival = 1.0 + 35 / 30
    k = int(np.searchsorted(tr["t"], arrival))
    assert abs(tr["x"][k] - 0.02) < 0.5e-3  # within the arrival tolerance
    assert abs(tr["x"][-1] - 0.1) < 0.2e-3  # back to spreading


def test_road_width_profile_follows_every_set_point(tmp_path):
    m, _tr, _ = run(tmp_path, "road-width-profile")
    assert len(m["moves"]) == 5
    assert all(mv["final_position_error_m"] < 0.2e-3 for mv in m["moves"])
    assert m["max_abs_voltage_v"] <= 24.0


def test_metrics_have_the_documented_keys(tmp_path):
    m, _, _ = run(tmp_path, "paper-tf2")
    for key in [
        "scenario",
        "controller",
        "estimator",
        "drive",
        "tf_s",
        "final_position_error_m",
        "max_abs_voltage_v",
        "max_abs_current_a",
        "energy_delivered_j",
        "copper_loss_j",
        "cost_j",
        "tf_feasible",
        "min_feasible_tf_s",
        "estimation_rms",
        "loop",
        "step_time_us",
        "wall_s",
    ]:
        assert key in m
    assert set(m["loop"]) >= {
        "rate_hz",
        "steps",
        "overruns",
        "jitter_p50_us",
        "jitter_p99_us",
        "jitter_max_us",
    }
    assert set(m["step_time_us"]) == {"controller_p50", "controller_p99", "estimator_p50", "estimator_p99"}
    # Energy bookkeeping: delivered = copper loss + mechanical + stored; copper loss dominates
    # at the paper's 2.7 % screw efficiency.
    assert 0.9 < m["copper_loss_j"] / m["energy_delivered_j"] < 1.2


def test_cost_matches_an_independent_quadrature(tmp_path):
    m, tr, _ = run(tmp_path, "paper-tf2")
    k_tf = int(np.searchsorted(tr["t"], 2.0))
    e = np.column_stack([tr["x"], tr["v"], tr["i"]])
    running = 1.4 * e[:k_tf, 1] ** 2 + 9.75 * e[:k_tf, 2] ** 2 + tr["u"][:k_tf] ** 2 / 9.75
    terminal = 1e9 * e[k_tf, 0] ** 2 + 1e6 * e[k_tf, 1] ** 2
    assert m["cost_j"] == pytest.approx(0.5 * terminal + 0.5 * running.sum() * 1e-3, rel=1e-9)


@pytest.mark.realtime
def test_realtime_run_counts_jitter(tmp_path):
    scenario = tmp_path / "short.toml"
    scenario.write_text(
        'description = "short"\nduration = 0.3\ninitial_state = [0.1, 0, 0]\n'
        "[limits]\nsupply_voltage = 100.0\n[loop]\nskipped_max = 1.0\noverruns_max = 1.0\n"
        "longest_stall_max_s = 0.05\n[[moves]]\nt = 0\ntarget = 0.09\ntf = 0.25\n"
    )
    m, _tr, _ = run(tmp_path, str(scenario), "--realtime")
    assert m["loop"]["steps"] + m["loop"]["skipped_periods"] == 300  # the loop's own count
    assert m["loop"]["jitter_max_us"] >= m["loop"]["jitter_p99_us"] >= m["loop"]["jitter_p50_us"] >= 0
    assert m["tf_s"] == 0.25


@pytest.mark.realtime
def test_a_run_at_real_time_priority_locks_the_memory_it_uses_not_what_it_reserves(tmp_path):
    """``[loop] priority``: SCHED_FIFO and the memory locked, where the OS allows. mlockall used
    to commit every mapping, what was only reserved included: pyarrow's allocator reserves
    1 GiB, and the run held 1.5 GB of locked RAM (its loop started seconds later). Each page is
    now locked as it is first touched."""
    (tmp_path / "bench.toml").write_text("[loop]\npriority = 50\n")
    (tmp_path / "short.toml").write_text(
        'description = "short"\nduration = 0.3\ninitial_state = [0.1, 0, 0]\n'
        "[limits]\nsupply_voltage = 100.0\n[[moves]]\nt = 0\ntarget = 0.09\ntf = 0.25\n"
    )
    args = ["run", "short.toml", "--realtime", "--bench", "bench.toml", "--out", "run"]
    done, peak_kb = hil_then(args, "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss", tmp_path)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    scheduling = m["loop"]["scheduling"]
    if not scheduling["memory_locked"]:
        pytest.skip(f"the OS locks no memory here: {scheduling['note']}")
    assert scheduling["scheduler"] == "SCHED_FIFO" and m["end_reason"] == "completed", done.stderr
    assert int(peak_kb) < 2**20, done.stderr  # (KiB: under 1 GiB)


def test_perf_runs_every_benchmark_and_reports_it():
    """The benchmark command itself works (its figures are read by people, never asserted)."""
    quick = ["--seconds", "0.2", "--realtime-rounds", "1", "--repeats", "60", "--runs", "1", "--starts", "1"]
    batch = ["--batch", "1,2", "--sweep-samples", "4", "--rounds", "1"]
    result = CliRunner().invoke(main, ["perf", *quick, *batch])
    assert result.exit_code == 0, result.output
    for figure in (
        "import baseline",
        "hil run paper-tf2 (analysis cached)",
        "the baseline",
        "bare loop",
        "batch N=2",
        "protocol loop",
        "fast-sdre step",
        "classic sdre step",
        "fast-sdre + kf period",
        "classic / fast step time",
        "paper-tf3 virtual time, kf + rerun",
        "paper-tf3 virtual time, kf + rerun, compiled",
        "compiled path / protocol loop",
        "jitter_p99_us",
        "overruns",
        "sweep workers, hil sweep production-spread (4 points",
        "2 workers",
    ):
        assert figure in result.output
