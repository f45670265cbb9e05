"""A loop that survives stalls: missed ticks skipped and counted, no false sensor fault, a stall
past ``[loop] max_stall_s`` a safe stop; verdicts that tell the truth; an estimator that
knows the brake holds. Tolerances come from the loop's own configuration and counts."""

from __future__ import annotations

import dataclasses
import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import hil_process, passed_in_real_time, wait_for_rows

from hil.bench.runner import RunOptions, run_scenario
from hil.config import load_bench, load_scenario
from hil.data.trace import read_trace_csv

STALL_SCENARIO = """
description = "paper-tf3 with a stall of the loop at 1 s"
duration = 3.5
initial_state = [0.1, 0.0, 2.5]
[limits]
supply_voltage = 100.0
[loop]
max_stall_s = {max_stall}
longest_stall_max_s = {max_stall}  # (the loop's health: the stall is the test's own)
[[moves]]
t = 0.0
target = 0.0
tf = 3.0
[[faults]]
kind = "loop-stall"
t = 1.0
stall = {stall}
[criteria]
final_error_max = 0.5e-3
"""


def stall_run(tmp_path: Path, stall: float, max_stall: float = 0.05) -> tuple[dict, dict]:
    path = tmp_path / "stall.toml"
    path.write_text(STALL_SCENARIO.format(stall=stall, max_stall=max_stall))
    scenario = load_scenario(str(path), load_bench())
    outcome = run_scenario(scenario, RunOptions(out=tmp_path / "run", record=False))
    return outcome.metrics, read_trace_csv(tmp_path / "run" / "trace.csv")


def test_a_stall_below_the_limit_is_skipped_counted_and_harmless(tmp_path):
    m, tr = stall_run(tmp_path, stall=0.030)
    loop = m["loop"]
    assert m["end_reason"] == "completed" and m["safety"]["events"] == []
    assert m["passed"], m["measurements"]
    # The read at 1 s blocks 30 ms: the next tick comes 29 ms late, and 29 periods are skipped.
    assert loop["overruns"] == 1 and loop["skipped_periods"] == 29
    assert loop["longest_stall_ms"] == pytest.approx(29.0)
    assert loop["steps"] + loop["skipped_periods"] == 3500
    # The trace keeps its true times: one jump of 30 periods, flagged by ``skipped``.
    jumps = np.flatnonzero(np.diff(tr["t"]) > 1.5e-3)
    assert len(jumps) == 1 and tr["skipped"][jumps[0] + 1] == 29
    assert tr["t"][jumps[0] + 1] - tr["t"][jumps[0]] == pytest.approx(0.030)
    # Every row is the state at its own t, and the estimator predicted through every skipped
    # period: right after the stall it is as close as before it (one missed prediction at
    # 33 mm/s would be 20 um off).
    around = slice(jumps[0] - 3, jumps[0] + 4)
    assert np.max(np.abs(tr["x_hat"][around] - tr["x"][around])) < 10e-6


def test_the_loops_health_fails_a_stall_the_bench_does_not_allow(tmp_path):
    """The same 30 ms stall against the packaged bench's loop health (a longest stall of 10 ms):
    the move is fine, and the run fails on the loop, in a measurement that says so."""
    path = tmp_path / "stall.toml"
    path.write_text(
        STALL_SCENARIO.format(stall=0.030, max_stall=0.05).replace("longest_stall_max_s = 0.05", "")
    )
    m = run_scenario(
        load_scenario(str(path), load_bench()), RunOptions(out=tmp_path / "run", record=False)
    ).metrics
    failed = {f["name"]: f for f in m["measurements"] if not f["passed"]}
    assert list(failed) == ["longest stall"] and m["verdict"] == "FAIL"
    assert (
        failed["longest stall"]["value"] == pytest.approx(0.029) and failed["longest stall"]["high"] == 0.01
    )


@pytest.mark.no_bus
@pytest.mark.parametrize(
    ("stall_at", "peak_current_max", "refused"),
    [(2.95, 15.0, None), (1.0, 15.0, "without a stall before it"), (2.95, 0.1, "peak current")],
    ids=["stall-before-t_f", "stall-long-before", "another-criterion-fails"],
)
def test_a_real_time_tests_final_error_is_excused_by_a_stall_just_before_t_f_only(
    tmp_path, stall_at, peak_current_max, refused
):
    """The real-time tests' verdict (``helpers.passed_in_real_time``), on runs that miss a final
    error nothing reaches: excused by the loop's own record of a stall within ``max_stall_s``
    before t_f, and by nothing else."""
    path = tmp_path / "stall.toml"
    text = STALL_SCENARIO.format(stall=0.02, max_stall=0.1).replace("t = 1.0\n", f"t = {stall_at}\n")
    path.write_text(
        text.replace(
            "final_error_max = 0.5e-3", f"final_error_max = 1e-9\npeak_current_max = {peak_current_max}"
        )
    )
    out = tmp_path / "run"
    m = run_scenario(load_scenario(str(path), load_bench()), RunOptions(out=out, record=False)).metrics
    assert not m["passed"] and m["loop"]["skipped_periods"] == 19
    verdict = (out, 1, json.dumps(m["measurements"]))
    if refused is None:
        assert passed_in_real_time(*verdict)["end_reason"] == "completed"
    else:
        with pytest.raises(AssertionError, match=refused):
            passed_in_real_time(*verdict)


def test_a_stall_past_max_stall_s_is_a_safe_stop_that_names_the_loop(tmp_path):
    m, tr = stall_run(tmp_path, stall=0.080)
    events = m["safety"]["events"]
    assert [e["kind"] for e in events] == ["loop-stall"] and "79.0 ms" in events[0]["cause"]
    assert m["end_reason"].startswith("safe stop: loop-stall")
    assert not m["passed"]  # the scenario does not expect a fault
    after = tr["u"][tr["t"] >= events[0]["t"] - 1e-9]
    assert np.all(after == 0.0)


def realtime_scenario(tmp_path: Path, max_stall: float) -> Path:
    path = tmp_path / "rt.toml"
    path.write_text(
        'description = "real-time move for stall tests"\nduration = 3.0\ninitial_state = [0.1, 0.0, 2.5]\n'
        f"[limits]\nsupply_voltage = 100.0\n[loop]\nmax_stall_s = {max_stall}\n"
        f"skipped_max = 1.0\noverruns_max = 1.0\nlongest_stall_max_s = {max_stall}\n"
        "[[moves]]\nt = 0.0\ntarget = 0.0\ntf = 2.5\n"
    )
    return path


def stop_and_continue(tmp_path: Path, pause: float, max_stall: float) -> dict:
    """SIGSTOP a real-time ``hil run`` mid-move for ``pause`` s, then SIGCONT it."""
    out = tmp_path / "run"
    proc = hil_process("run", str(realtime_scenario(tmp_path, max_stall)), "--realtime", "--out", str(out))
    wait_for_rows(out)
    proc.send_signal(signal.SIGSTOP)
    time.sleep(pause)
    proc.send_signal(signal.SIGCONT)
    _, stderr = proc.communicate(timeout=60)
    assert "Traceback" not in stderr, stderr
    return json.loads((out / "metrics.json").read_text())


def test_sigstop_of_the_bench_for_30_ms_is_an_overrun_not_a_fault(tmp_path):
    # max_stall_s far above the pause: on a loaded machine SIGCONT itself may come late.
    m = stop_and_continue(tmp_path, 0.030, max_stall=1.0)
    loop = m["loop"]
    assert m["end_reason"] == "completed", m["faults"]
    assert m["safety"]["events"] == []
    # The stop lands somewhere in a period: the next tick is late by the pause less that part.
    assert loop["overruns"] >= 1 and loop["longest_stall_ms"] >= 30.0 - 1e3 / loop["rate_hz"]
    assert loop["steps"] + loop["skipped_periods"] == 3000


def test_sigstop_past_max_stall_s_ends_in_the_safe_stop(tmp_path):
    m = stop_and_continue(tmp_path, 0.300, max_stall=0.1)
    kinds = [e["kind"] for e in m["safety"]["events"]]
    assert kinds[0] == "loop-stall", m["safety"]["events"]
    assert m["end_reason"].startswith("safe stop: loop-stall")


def test_the_estimator_reacquires_after_the_sensor_returns(tmp_path):
    """fault-sensor-dropout: the brake engages during the dropout; afterwards the estimate must
    follow the braked stroke (speed 0) and the gate take the returned sensor again."""
    scenario = load_scenario("fault-sensor-dropout", load_bench())
    m = run_scenario(scenario, RunOptions(out=tmp_path, record=False)).metrics
    tr = read_trace_csv(tmp_path / "trace.csv")
    braked = tr["t"] >= m["safety"]["events"][0]["t"] + 0.01
    assert np.all(tr["v_hat"][braked] == 0.0)  # the brake holds: no dead reckoning
    back = tr["t"] >= 2.1  # the sensor returns at 2 s
    assert np.max(np.abs(tr["x_hat"][back] - tr["x"][back])) < 50e-6
    # Rejections after the return stop within implausible_periods.
    assert m["safety"]["rejected_samples"] <= scenario.bench.safety.implausible_periods + 1


def test_explicit_criteria_do_not_excuse_an_unexpected_fault(tmp_path):
    path = tmp_path / "nan.toml"
    path.write_text(
        'description = "a NaN nobody expects"\nduration = 2.0\ninitial_state = [0.1, 0.0, 2.5]\n'
        "[limits]\nsupply_voltage = 100.0\n[[moves]]\ntarget = 0.0\ntf = 1.5\n"
        '[[faults]]\nkind = "controller-nan"\nt = 0.5\n[criteria]\npeak_voltage_max = 200.0\n'
    )
    m = run_scenario(
        load_scenario(str(path), load_bench()), RunOptions(out=tmp_path / "r", record=False)
    ).metrics
    failed = {c["name"] for c in m["measurements"] if not c["passed"]}
    assert failed == {"run reaches its end", "unexpected faults"}
    assert not m["passed"]


def test_the_garbage_collector_runs_in_a_periods_slack_never_inside_a_step(tmp_path, monkeypatch):
    """A controller whose command leaves cyclic garbage (50 cycles a period): the collector
    is due every ~14 periods, and each collection starts between a command and the next tick."""
    import gc

    from drivers.simulated import SimulatedDrive
    from hil.bench.clock import RealTimeClock
    from hil.control.controllers.fast_sdre import FastSDRE

    in_step = [False]  # from a tick to the drive's command
    started: list[bool] = []  # for each collection: inside a step?
    wait_tick, command, fast_command = RealTimeClock.wait_tick, SimulatedDrive.command, FastSDRE.command

    def ticking(self, k):
        lateness = wait_tick(self, k)
        in_step[0] = True
        return lateness

    def commanding(self, u):
        in_step[0] = False
        return command(self, u)

    def leaving_cycles(self, t, x_hat):
        for _ in range(50):
            cycle: list = []
            cycle.append(cycle)
        return fast_command(self, t, x_hat)

    def watch(phase, info):
        if phase == "start":
            started.append(in_step[0])

    monkeypatch.setattr(RealTimeClock, "wait_tick", ticking)
    monkeypatch.setattr(SimulatedDrive, "command", commanding)
    monkeypatch.setattr(FastSDRE, "command", leaving_cycles)
    scenario = dataclasses.replace(load_scenario("paper-tf2", load_bench()), duration=0.5)
    gc.callbacks.append(watch)
    try:
        options = RunOptions(realtime=True, out=tmp_path, record=False, analysis=False)
        m = run_scenario(scenario, options).metrics
    finally:
        gc.callbacks.remove(watch)
    assert gc.isenabled()  # (the collector is back after the loop)
    periods = m["loop"]["steps"]
    assert len(started) >= periods * 50 // (gc.get_threshold()[0] * 2), (len(started), periods)
    assert not any(started), f"{sum(started)} of {len(started)} collections started inside a step"


def test_no_collection_runs_from_the_drives_open_to_the_end_of_its_safe_stop(tmp_path, monkeypatch):
    """A full collection of a CAN bench's imports took 0.12 s here (0.1-0.56 s in a test
    worker's); between a drive's first status and the loop's first read it would be a status
    timeout (rig: 20 ms). A drive whose open and disable leave cyclic garbage (the collector
    due at once): no collection starts from its open to the end of its close, the loop's slack
    aside."""
    import gc

    from drivers.simulated import SimulatedDrive
    from hil.bench.clock import RealTimeClock

    phase = ["before"]
    started: list[str] = []  # the phase of each collection
    open_, disable, close, wait_tick = (
        SimulatedDrive.open,
        SimulatedDrive.disable,
        SimulatedDrive.close,
        RealTimeClock.wait_tick,
    )
    due = 3 * gc.get_threshold()[0]

    def leave_cycles() -> None:
        for _ in range(due):
            cycle: list = []
            cycle.append(cycle)

    def opening(self):
        phase[0] = "open to the first tick"
        open_(self)
        leave_cycles()

    def ticking(self, k):
        lateness = wait_tick(self, k)
        phase[0] = "loop"  # (its collections run in a period's slack, the test above)
        return lateness

    def disabling(self):
        phase[0] = "safe stop"
        disable(self)
        leave_cycles()

    def closing(self):
        close(self)
        leave_cycles()
        phase[0] = "after"

    def watch(stage, info):
        if stage == "start":
            started.append(phase[0])

    for name, method in (("open", opening), ("disable", disabling), ("close", closing)):
        monkeypatch.setattr(SimulatedDrive, name, method)
    monkeypatch.setattr(RealTimeClock, "wait_tick", ticking)
    scenario = dataclasses.replace(load_scenario("paper-tf2", load_bench()), duration=0.2)
    gc.callbacks.append(watch)
    try:
        options = RunOptions(realtime=True, out=tmp_path, record=False, analysis=False)
        run_scenario(scenario, options)
        leave_cycles()  # (the collector is back: this starts one)
    finally:
        gc.callbacks.remove(watch)
    assert phase[0] == "after" and "after" in started, started
    assert not {"open to the first tick", "safe stop"} & set(started), started


@pytest.mark.no_bus  # (the collector alone: nothing in real time)
def test_a_collection_overdue_runs_even_in_a_loop_that_never_has_the_slack():
    """SlackCollector with no slack left in any period: the young generation still stays
    bounded (OVERDUE times its threshold), and the collector is back as it was after."""
    import gc

    from hil.bench.loop import OVERDUE, SlackCollector

    garbage = SlackCollector(lambda: 0.0)
    threshold = gc.get_threshold()[0]
    peak = 0
    garbage.pause()
    try:
        assert not gc.isenabled()
        for _ in range(400):  # periods, each leaving 100 cycles
            for _ in range(100):
                cycle: list = []
                cycle.append(cycle)
            garbage.collect()
            peak = max(peak, gc.get_count()[0])
    finally:
        garbage.resume()
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert peak <= OVERDUE * threshold + 100 + 50, peak  # (+ a period's cycles, + what else allocates)
