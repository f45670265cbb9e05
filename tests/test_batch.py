"""The batch path against the protocol loop: sweep points run both ways give the same traces (to
1e-9 in SI units) and the same metrics (to 1e-9 relative), events included (stick-slip, end
stops, the clutch, trips and the brake), and runs it cannot reproduce go through the loop."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.bench.batch import compiled_refusal, refusal, run_compiled, simulate_batch
from hil.bench.compiled_path import CompiledLoop
from hil.bench.runner import RunOptions, run_scenario, simulate_run
from hil.bench.signals import SignalGuard, stop_on_signals
from hil.config import load_bench, load_scenario
from hil.config.sweep import Point, load_sweep
from hil.data.trace import COLUMNS, INDEX, TraceBuffer, read_trace_csv

#: Columns measured per period by the protocol loop (wall time, step times): not the model's.
TIMING_COLUMNS = {"wall_time", "step_us", "estimator_us", "controller_us"}
#: Metrics of measured time, not of the run.
TIMING_METRICS = ("wall_s", "jitter", "step_p", "step_time_us", "planning_us_max")


def points(tmp_path: Path, text: str, samples: int | None = None) -> list[Point]:
    path = tmp_path / "batch.toml"
    path.write_text(text)
    return list(load_sweep(str(path), samples).points)


def options(p: Point) -> RunOptions:
    return RunOptions(controller=p.controller, estimator=p.estimator, analysis=False, record=False)


def flat(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in flat(item, f"{prefix}{key}.").items()}
    if isinstance(value, list):
        return {k: v for n, item in enumerate(value) for k, v in flat(item, f"{prefix}{n}.").items()}
    return {prefix.rstrip("."): value}


def assert_same(batch: tuple[dict, Any], protocol: tuple[dict, Any], label: str) -> None:
    (m1, t1), (m2, t2) = batch, protocol
    a, b = t1.table(), t2.table()
    assert a.shape == b.shape, label
    for name, col in INDEX.items():
        if name in TIMING_COLUMNS or name == "jitter_us":
            continue
        x, y = a[:, col], b[:, col]
        assert np.array_equal(np.isnan(x), np.isnan(y)), f"{label}: {name} NaN pattern"
        diff = np.abs(x - y)[~np.isnan(x)]
        assert diff.max(initial=0.0) <= 1e-9, f"{label}: {name} differs by {diff.max()}"
    f1, f2 = flat(m1), flat(m2)
    assert f1.keys() == f2.keys(), label
    delivered = abs(f2.get("energy.delivered_j") or 0.0)
    for key, y in f2.items():
        x = f1[key]
        if any(part in key for part in TIMING_METRICS):
            continue
        if isinstance(y, float) and not isinstance(x, bool):
            if math.isnan(y):
                assert math.isnan(x), f"{label}: {key}"
                continue
            # The energy balance's residual is a difference of joule-sized sums (rounding, ~1e-13 J):
            # relative to the energy delivered, not to itself.
            scale = delivered if key == "energy.residual_j" else max(abs(x), abs(y))
            assert abs(x - y) <= 1e-9 * scale + 1e-300, f"{label}: {key} {x} != {y}"
        else:
            assert x == y, f"{label}: {key} {x!r} != {y!r}"


def compare(pts: list[Point]) -> Any:
    batch, stats = simulate_batch([p.scenario for p in pts], [options(p) for p in pts])
    for p, outcome in zip(pts, batch, strict=True):
        assert_same(outcome, simulate_run(p.scenario, options(p)), f"point {p.index} {p.values}")
    return stats


def test_production_spread_sample_agrees_with_the_protocol_loop(tmp_path):
    """Passing-car moves (re-plans included) on drawn plants and sensor seeds, the KF."""
    pts = list(load_sweep("production-spread", 6).points)
    stats = compare(pts)
    assert stats.batched == 6 and stats.event_steps > 0  # stick-slip went through the integrator


def test_every_batch_controller_and_estimator_agrees(tmp_path):
    pts = points(
        tmp_path,
        """
scenario = "paper-tf2"
[set]
duration = 2.6
[grid]
"controller.name" = ["fast-sdre", "lqr", "pid", "friction-lqr"]
"estimator.name" = ["kf", "none"]
"limits.supply_voltage" = [24.0, 100.0]
""",
    )
    stats = compare(pts)
    assert stats.batched == len(pts) == 16


def test_friction_lqr_along_a_minimum_time_plan_agrees(tmp_path):
    """Its least-peak plan tracked (``tf = "min"``), on two drawn plants."""
    pts = points(
        tmp_path,
        """
scenario = "paper-min-time"
samples = 2
[random]
"simulation.plant.M" = {normal = [0.25, 0.025]}
""",
    )
    assert {p.controller for p in pts} == {"friction-lqr"}
    stats = compare(pts)
    assert stats.batched == len(pts) == 2


@pytest.mark.parametrize(
    ("edit", "kind"),
    [
        ('"simulation.plant.Fm" = [5.0]\n"simulation.plant.Fc" = [4.0]', "stall"),  # never breaks away
        ('"limits.clutch_current" = [6.0]', "overcurrent"),  # the clutch slips at the end of the move
        (
            '"controller.name" = ["pid"]\n"limits.stroke_min" = [-0.0001]',
            "drive-fault",
        ),  # overshoots into the stop
        (
            '"simulation.plant.beta" = [0.2]\n"limits.stroke_min" = [-0.0003]',
            None,
        ),  # the soft margin holds it
        ('"moves.target" = [0.1495]\n"controller.name" = ["pid"]', None),  # a target inside the soft margin
        # Beyond the spike gate: braked, then reacquired (the true state as estimate: the KF would
        # leave its gain schedule, which only the protocol loop follows).
        ('"sensor.noise_std" = [2e-2]\n"estimator.name" = ["none"]', "sensor-implausible"),
    ],
)
def test_events_trips_and_the_brake_agree(tmp_path, edit, kind):
    pts = points(tmp_path, f'scenario = "paper-tf2"\n[set]\nduration = 2.6\n[grid]\n{edit}\n')
    batch, stats = simulate_batch([p.scenario for p in pts], [options(p) for p in pts])
    assert stats.batched == 1
    assert_same(batch[0], simulate_run(pts[0].scenario, options(pts[0])), edit)
    events = [e["kind"] for e in batch[0][0]["safety"]["events"]]
    assert stats.event_steps > 0 or kind == "stall"  # (stuck throughout: no event to locate)
    assert events[:1] == ([kind] if kind else [])
    if kind is not None:
        assert batch[0][1].table()[-2, INDEX["u"]] == 0.0  # braked: 0 V to the end


#: paper-tf2, shortened, that retreats on a sensor loss (a sweep file's head).
RETREATING = """scenario = "paper-tf2"
[set]
duration = 2.6
"safety.on_sensor_loss" = "retreat"
"safety.retreat_position" = 0.05
"""


def test_compiled_event_steps_are_the_integrators_steps_from_states_at_every_kind_of_event():
    """drivers.kernels.event_steps (through SimulatedDrives) against PlantIntegrator.step with
    its ledger, one period from 1,000 drawn states on drawn plants: stuck near breakaway, sliding
    into a stop at zero, at and beyond the end stops, past the clutch, braked."""
    from drivers.batch import SimulatedDrives
    from drivers.plant import LEDGER_KEYS, EnergyLedger, Limits, PlantIntegrator, PlantParams
    from drivers.simulated import SensorConfig

    rng = np.random.default_rng(7)
    n, dt = 1000, 1e-3
    params = [
        PlantParams(M=rng.uniform(0.1, 0.5), kf=rng.uniform(0.01, 0.05), beta=rng.uniform(0.2, 3.0),
                    Fc=0.005, Fm=rng.uniform(0.005, 0.05), alpha=rng.uniform(0.5, 50.0))
        for _ in range(n)
    ]  # fmt: skip
    limits = [
        Limits(stroke_min=0.0, stroke_max=0.1, clutch_current=rng.choice([1.0, 15.0])) for _ in range(n)
    ]
    substeps = rng.choice([5, 20], n).tolist()
    position = rng.choice([0.0, 0.05, 0.1, -1e-6, 0.1 + 1e-6], n)
    speed = rng.choice([0.0, 1e-8, -1e-4, 2e-4, 0.05, -0.05], n) * rng.uniform(0.5, 1.5, n)
    current = rng.normal(0.0, 1.5, n)
    state = np.column_stack([position, speed, current])
    voltage = rng.choice([0.0, 3.0, -24.0, 24.0], n) * rng.uniform(0.0, 1.0, n)
    braked = rng.uniform(size=n) < 0.1
    drives = SimulatedDrives(params, limits, [SensorConfig()] * n, dt, state, substeps)
    drives.enable()
    drives.disable(braked)
    drives.u[:] = np.where(braked, 0.0, voltage)
    drives.step()
    assert drives.event_steps > n // 4  # (most kinds of event are drawn often)
    for r in range(n):
        ledger = EnergyLedger(params[r], tuple(state[r]), (dt, dt / substeps[r]))
        plant = PlantIntegrator(params[r], limits[r], dt, substeps[r])
        plant.ledger = ledger
        expected = plant.step(tuple(state[r]), float(drives.u[r]), braked=bool(braked[r]))
        got = (drives.x[r], drives.v[r], drives.i[r])
        assert got == pytest.approx(expected, rel=1e-12, abs=1e-15), r
        totals = [ledger.totals[k] for k in LEDGER_KEYS]
        assert drives.totals_of(r) == pytest.approx(totals, rel=1e-9, abs=1e-15), r


def test_a_held_input_sequence_in_compiled_code_is_the_integrators_steps():
    """SimulatedDrives.held (drivers.kernels.held_steps: J*'s simulations) against
    PlantIntegrator.step period by period, on drawn plants and voltage sequences that slide,
    stick and break away, hit the end stops and slip the clutch."""
    from drivers.batch import SimulatedDrives
    from drivers.plant import Limits, PlantIntegrator, PlantParams
    from drivers.simulated import SensorConfig

    rng = np.random.default_rng(11)
    dt, periods = 1e-3, 1500
    kinds = 0
    for _ in range(12):
        p = PlantParams(M=rng.uniform(0.1, 0.5), kf=rng.uniform(0.01, 0.05), beta=rng.uniform(0.2, 3.0),
                        Fc=0.005, Fm=rng.uniform(0.005, 0.05), alpha=rng.uniform(0.5, 50.0))  # fmt: skip
        clutch = float(rng.choice([1.0, 15.0]))
        limits = Limits(stroke_min=0.0, stroke_max=0.1, supply_voltage=24.0, clutch_current=clutch)
        substeps = int(rng.choice([5, 20]))
        # Held levels of drawn lengths: full supply either way, small ones that stick, zero.
        levels = rng.choice([24.0, -24.0, 0.4, -0.4, 0.0, 6.0], 40) * rng.uniform(0.5, 1.0, 40)
        voltages = np.repeat(levels, rng.integers(10, 80, 40))[:periods]
        x0 = (float(rng.uniform(0.0, 0.1)), 0.0, 0.0)
        plant = PlantIntegrator(p, limits, dt, substeps)
        expected = [x0]
        for u in voltages.tolist():
            expected.append(plant.step(expected[-1], u))
        drives = SimulatedDrives([p], [limits], [SensorConfig()], dt, np.array([x0]), [substeps])
        got = drives.held(x0, voltages)
        np.testing.assert_allclose(got, np.array(expected), rtol=1e-12, atol=1e-15)
        x, v = got[:, 0], got[:, 1]
        kinds += bool((x <= 0.0).any() or (x >= 0.1).any()) + bool((v == 0.0).any())
    assert kinds >= 12  # (end stops and sticking are drawn, most sequences both)


def test_runs_the_batch_path_cannot_reproduce_go_through_the_loop(tmp_path):
    """An estimator without a batch form and a retreat (found only in the run) end up on the
    protocol loop, with the same results as if run there alone."""
    pts = points(
        tmp_path,
        RETREATING
        + """[grid]
"estimator.name" = ["ukf", "none"]
"sensor.noise_std" = [10e-6, 2e-2]
""",
    )
    assert refusal(pts[0].scenario, options(pts[0])) == "estimator ukf has no batch form"
    stats = compare(pts)
    assert stats.protocol == {"estimator ukf has no batch form": 2, "left the batch path's envelope": 1}
    assert stats.batched == 1


def _folder_run(out: Path) -> tuple[dict, TraceBuffer]:
    """A run folder's metrics (less what says when and how it ran) and its ``trace.csv``."""
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("provenance", "recording"):
        metrics.pop(key)
    metrics["loop"].pop("path")
    columns = read_trace_csv(out / "trace.csv")
    missing = np.full(len(columns["t"]), np.nan)  # (columns the file does not keep)
    table = np.column_stack([columns.get(name, missing) for name in COLUMNS])
    return metrics, TraceBuffer.from_table(table)


@pytest.mark.parametrize(
    ("scenario", "controller"),
    [("paper-tf3", "fast-sdre"), ("passing-car", "fast-sdre"), ("paper-min-time", "friction-lqr")],
)
def test_a_run_on_the_compiled_path_is_the_protocol_loops_run(tmp_path, scenario, controller):
    """``hil run --loop compiled`` against ``--loop protocol``: the folders' traces to 1e-9,
    their metrics (analysis included) to 1e-9 relative, and each says which loop ran it."""
    runs = {}
    for loop in ("compiled", "protocol"):
        options = RunOptions(controller=controller, loop=loop, record=False, out=tmp_path / loop)
        outcome = run_scenario(load_scenario(scenario, load_bench(None)), options, compiled=CompiledLoop())
        assert outcome.metrics["loop"]["path"] == loop
        runs[loop] = _folder_run(tmp_path / loop)
    assert_same(runs["compiled"], runs["protocol"], scenario)


def test_a_compiled_batch_steps_its_ordinary_periods_in_compiled_code(tmp_path):
    """The compiled periods against the Python period, both against the protocol loop."""
    pts = list(load_sweep("production-spread", 3).points)
    scenarios, opts = [p.scenario for p in pts], [options(p) for p in pts]
    stats = compare(pts)
    assert stats.compiled_periods > 0.9 * stats.periods and stats.event_steps > 0
    python_only, _ = simulate_batch(scenarios, opts, compiled=False)
    compiled, _ = simulate_batch(scenarios, opts)
    for p, a, b in zip(pts, compiled, python_only, strict=True):
        assert_same(a, b, f"point {p.index}")


class _StopAfter(SignalGuard):
    """A guard whose SIGINT arrives at the ``reads``-th look at it."""

    def __init__(self, reads: int) -> None:
        super().__init__()
        self._reads = reads

    @property  # type: ignore[override]
    def requested(self) -> str | None:
        self._reads -= 1
        return "SIGINT" if self._reads < 0 else None

    @requested.setter
    def requested(self, value: str | None) -> None:
        pass


def test_a_signal_ends_a_compiled_run_at_a_period_with_the_safe_stop(tmp_path):
    scenario = load_scenario("paper-tf3", load_bench(None))
    trace = TraceBuffer(chunk_rows=1000)
    result, _ = run_compiled(scenario, RunOptions(controller="fast-sdre"), trace, _StopAfter(3))
    table = trace.table()
    n_steps = round(scenario.duration / scenario.bench.loop.dt)
    assert result.reason == "interrupted by SIGINT"
    assert 0 < result.steps < n_steps and len(table) == result.steps + 1
    last = table[-1]
    assert last[INDEX["t"]] == pytest.approx(result.steps * scenario.bench.loop.dt)
    assert last[INDEX["u"]] == 0.0 and last[INDEX["stale"]] == 1.0 and np.isnan(last[INDEX["x_meas"]])


def test_loop_compiled_for_a_run_it_cannot_take_is_one_line(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-P",
            "-m",
            "hil",
            "run",
            "fault-sensor-bias",
            "--loop",
            "compiled",
            "--out",
            str(tmp_path / "r"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "error: --loop compiled: injected faults; use --loop protocol"
    ], done.stderr
    assert not (tmp_path / "r").exists()


def test_a_compiled_runs_recording_holds_the_protocol_runs_series(tmp_path):
    """Read back with rerun's own reader: the same series on the ``time`` timeline, and no
    ``wall_time`` timeline where no period was timed (NaN timestamps there cost the recording
    process seconds and lost series)."""
    import rerun

    from hil.data.recording import TIMELINE, WALL_TIMELINE, read_rrd

    scenario = load_scenario("paper-tf2", load_bench(None))
    series, timelines = {}, {}
    for loop in ("compiled", "protocol"):
        options = RunOptions(controller="fast-sdre", loop=loop, analysis=False, out=tmp_path / loop)
        run_scenario(scenario, options, compiled=CompiledLoop())
        rrd = tmp_path / loop / "run.rrd"
        series[loop] = read_rrd(rrd)
        chunks = rerun.chunk.RrdReader(str(rrd)).stream()
        timelines[loop] = {name for chunk in chunks for name in chunk.timeline_names}
    assert timelines["protocol"] >= {TIMELINE, WALL_TIMELINE}
    assert TIMELINE in timelines["compiled"] and WALL_TIMELINE not in timelines["compiled"]
    # (what was timed per period: the step's time is left out, the jitter is 0 in virtual time)
    timed = {"/loop/step_time_us", "/loop/jitter_us"}
    assert series["compiled"].keys() | timed == series["protocol"].keys() and len(series["compiled"]) >= 8
    for entity, (t, v) in series["protocol"].items():
        if entity in timed:
            continue
        tc, vc = series["compiled"][entity]
        np.testing.assert_allclose(tc, t, atol=1e-9, err_msg=entity)
        np.testing.assert_allclose(vc, v, rtol=1e-9, atol=1e-9, err_msg=entity)


def test_a_run_that_leaves_the_compiled_path_is_run_on_the_protocol_loop(tmp_path):
    """A retreat after a sensor loss is found only in the run: the compiled attempt is
    dropped, nothing of it written, and the protocol loop runs it from the start, with its
    own signal handling (the guard back in its before-the-loop phase)."""
    (point,) = points(
        tmp_path,
        RETREATING
        + """"sensor.noise_std" = 2e-2
"estimator.name" = "kf"
""",
    )
    assert compiled_refusal(point.scenario, options(point)) is None
    runs = {}
    for loop in ("compiled", "protocol"):
        run_options = dataclasses.replace(options(point), loop=loop, out=tmp_path / loop)
        with stop_on_signals() as guard:
            compiled = CompiledLoop()
            assert compiled.run(point.scenario, run_options, TraceBuffer(), guard, None) is None
            assert not guard.polled and not guard.deferred
        outcome = run_scenario(point.scenario, run_options, compiled=CompiledLoop())
        assert outcome.metrics["loop"]["path"] == "protocol"
        assert outcome.metrics["safety"]["events"][0]["reaction"] == "retreat"
        runs[loop] = _folder_run(tmp_path / loop)
    assert_same(runs["compiled"], runs["protocol"], "retreat")
