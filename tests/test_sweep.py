"""``hil sweep``: sweep files checked like scenario files, the same rows from every executor
(this process, a local pool, a Dask cluster that loses a worker), resume after a stop, and the
packaged sweeps."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers import HIL, HIL_ENV, ROOT, hil_process
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.bench.sweep import CHUNKS, execute
from hil.config import ConfigError
from hil.config.sweep import load_sweep
from hil.data.arrow import rows_table

SMALL = """
scenario = "paper-tf2"
samples = 6
seed = 3
[grid]
"limits.supply_voltage" = [48.0, 100.0]
[random]
"simulation.plant.M" = {normal = [0.25, 0.025]}
"sensor.seed" = {integers = [1, 1000]}
"""
#: Columns that depend on the point alone (not measured times).
STABLE = ("index", "final_position_error_m", "max_abs_voltage_v", "max_abs_current_a", "energy_delivered_j",
          "cost_j", "passed", "end_reason", "param.simulation.plant.M", "param.sensor.seed",
          "param.limits.supply_voltage")  # fmt: skip


def small_sweep(tmp_path: Path, text: str = SMALL) -> Path:
    path = tmp_path / "small.toml"
    path.write_text(text)
    return path


def stable(folder: Path) -> dict[str, list]:
    table = pq.read_table(folder / "results.parquet")
    return {c: table.column(c).to_pylist() for c in STABLE if c in table.column_names}


def hil(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*HIL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=HIL_ENV
    )


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (('"sensor.seed"', '"plant.MM"'), "plant.MM: unknown key; did you mean 'M'?"),
        (('"sensor.seed"', '"nonsense"'), "random.nonsense: not a sweep key"),
        (("normal = [0.25, 0.025]", "normal = [0.25, -1.0]"), "std > 0"),
        (("normal = [0.25, 0.025]", "poisson = 3"), "unknown key"),
        (("[48.0, 100.0]", "[48.0, -100.0]"), "limits.supply_voltage: must be positive"),
        (("samples = 6", "samples = 0"), "samples: must be at least 1"),
        (('scenario = "paper-tf2"', 'scenario = "paper-tf9"'), "scenario: paper-tf9: unknown scenario"),
        (("[grid]", 'controller = "mpc"\n[grid]'), "controller: 'mpc' is not one of"),
    ],
)
def test_bad_sweep_files_are_one_line_and_start_nothing(tmp_path, edit, message):
    old, new = edit
    assert old in SMALL
    path = small_sweep(tmp_path, SMALL.replace(old, new, 1))
    r = hil("sweep", str(path), "--out", "s", cwd=tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "s").exists()


def test_the_same_seed_gives_the_same_points():
    a, b = load_sweep("production-spread", samples=5), load_sweep("production-spread", samples=5)
    assert [p.values for p in a.points] == [p.values for p in b.points]
    masses = [p.scenario.bench.simulated_plant.M for p in a.points]
    assert len(set(masses)) == 5 and all(p.scenario.bench.plant.M == 0.25 for p in a.points)  # design fixed


def test_local_pool_gives_the_rows_of_one_process(tmp_path):
    sweep = load_sweep(str(small_sweep(tmp_path)))
    one, two = tmp_path / "one", tmp_path / "two"
    execute(sweep, one)
    run = execute(sweep, two, workers=2)
    assert run.done == 12 and not run.interrupted
    assert stable(one) == stable(two)
    assert stable(one)["index"] == list(range(12))


def test_dask_cluster_gives_the_same_rows_and_loses_no_run_when_a_worker_dies(tmp_path):
    from distributed import Client, LocalCluster

    text = SMALL.replace("samples = 6", "samples = 15")  # 30 runs: long enough to kill a worker mid-way
    sweep = load_sweep(str(small_sweep(tmp_path, text)))
    local = tmp_path / "local"
    execute(sweep, local)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:  # fmt: skip
        with Client(cluster) as client:
            pids = list(client.run(os.getpid).values())
        out = tmp_path / "dask"
        killed: list[int] = []

        def kill_one_worker() -> None:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not list((out / CHUNKS).glob("chunk-*.parquet")):
                time.sleep(0.01)
            os.kill(pids[0], signal.SIGKILL)  # mid-sweep: a chunk is done, others are running
            killed.append(pids[0])

        killer = threading.Thread(target=kill_one_worker)
        killer.start()
        run = execute(sweep, out, scheduler=cluster.scheduler_address)
        killer.join()
    assert killed and run.done == 30 and not run.interrupted
    assert stable(out) == stable(local)


def test_sigterm_keeps_what_finished_and_resume_finishes_the_rest(tmp_path):
    path = small_sweep(tmp_path, SMALL.replace("samples = 6", "samples = 20"))  # 40 runs
    out = tmp_path / "s"
    proc = hil_process("sweep", str(path), "--out", str(out), cwd=tmp_path)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list((out / CHUNKS).glob("chunk-*.parquet"))) < 2:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "--resume" in stderr and "Traceback" not in stderr, stderr
    partial = pq.read_table(out / "results.parquet").num_rows
    assert 0 < partial < 40
    r = hil("sweep", str(path), "--out", str(out), "--resume", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs_done"] == 40 and summary["runs_this_time"] == 40 - partial
    fresh = tmp_path / "fresh"
    assert hil("sweep", str(path), "--out", str(fresh), cwd=tmp_path).returncode == 0
    assert stable(out) == stable(fresh)


def test_resume_refuses_another_sweep(tmp_path):
    path = small_sweep(tmp_path)
    out = tmp_path / "s"
    assert hil("sweep", str(path), "--out", str(out), "--samples", "1", cwd=tmp_path).returncode == 0
    r = hil("sweep", str(path), "--out", str(out), "--resume", cwd=tmp_path)
    assert r.returncode == 2 and "holds another sweep" in r.stderr


def test_feasibility_map_runs_and_its_summary_is_its_results(tmp_path):
    """The packaged map on fewer cells (its file, its grid thinned): every row has the
    analysis, and each cell's verdict is the run's own, arrival *and* staying there."""
    text = (ROOT / "scenarios" / "sweeps" / "feasibility-map.toml").read_text()
    text = text.replace("{start = 0.5, stop = 6.0, num = 12}", "[1.0, 2.0, 3.0, 5.0]")
    text = text.replace("[12.0, 24.0, 48.0, 72.0, 100.0]", "[24.0, 100.0]")
    path = tmp_path / "feasibility-map.toml"
    path.write_text(text)
    out = tmp_path / "map"
    r = hil("sweep", str(path), "--out", str(out), "--workers", "2", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr  # (a sweep reports its failed cells)
    table = pq.read_table(out / "results.parquet")
    assert table.num_rows == 8
    summary = json.loads((out / "summary.json").read_text())
    passed = table.column("passed").to_pylist()
    assert summary["pass_rate"] == pytest.approx(sum(passed) / 8)
    errors = np.array(table.column("final_position_error_m").to_pylist())
    assert summary["percentiles"]["final_position_error_m"]["max"] == pytest.approx(errors.max())
    rows = table.to_pylist()
    for key in ("tf_feasible", "min_time_bound_s", "tf_ratio_to_bound", "optimal_cost_j", "cost_ratio"):
        assert all(r[key] is not None for r in rows), key  # (null in 60 of 60 rows, before)
    assert all(r["feasibility_of"] == "fast-sdre + kf" for r in rows)
    # Slow moves at a high supply arrive; a move faster than the physical bound cannot.
    assert all(
        r["passed"] for r in rows if r["param.limits.supply_voltage"] == 100.0 and r["param.moves.tf"] >= 2
    )
    assert not any(
        r["passed"] for r in rows if r["param.limits.supply_voltage"] == 24.0 and r["param.moves.tf"] < 3.7
    )
    # 24 V x 5 s arrives within 0.5 mm at t_f, then drifts out of it: it fails, as its own
    # analysis says (it looked like a pass on the map before).
    cell = next(r for r in rows if r["param.limits.supply_voltage"] == 24.0 and r["param.moves.tf"] == 5.0)
    assert cell["final_position_error_m"] < 0.5e-3 < cell["arrival_error_m"]
    assert cell["passed"] is False and cell["tf_feasible"] is False
    # Where the analysis says feasible, the run passes, and the other way round.
    assert all(r["passed"] == r["tf_feasible"] for r in rows)
    for png in ("feasibility-map.png", "histograms.png", "final-error-vs-moves.tf.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG", png


@pytest.mark.parametrize(("name", "samples"), [("production-spread", "2"), ("controllers", "1")])
def test_packaged_sweeps_run(tmp_path, name, samples):
    """Every grid point of each (controllers: 15, sdre's an ARE a period on the loop)."""
    out = tmp_path / name
    r = hil(
        "sweep", name, "--samples", samples, "--out", str(out), "--workers", "2", "--keep-runs", cwd=tmp_path
    )
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs_done"] == summary["runs_planned"] and summary["errors"] == 0
    assert len(list((out / "runs").glob("*/metrics.json"))) == summary["runs_done"]


def test_a_scheduler_that_is_not_there_is_one_line(tmp_path):
    path = small_sweep(tmp_path)
    r = hil("sweep", str(path), "--scheduler", "tcp://127.0.0.1:1", "--out", "s", cwd=tmp_path)
    assert r.returncode == 2 and "cannot reach the Dask scheduler" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "s").exists()


def test_load_sweep_refuses_a_value_the_schema_refuses(tmp_path):
    with pytest.raises(ConfigError, match="point 0"):
        load_sweep(str(small_sweep(tmp_path, SMALL.replace("[48.0, 100.0]", "[0.0]"))))


def test_list_sweeps_names_the_packaged_ones(tmp_path):
    r = hil("list", "sweeps", cwd=tmp_path)
    names = [line.split()[0] for line in r.stdout.splitlines()]
    assert r.returncode == 0 and names == ["controllers", "feasibility-map", "production-spread"]


#: A column of a chunk's rows, of one kind: what a sweep's row holds (and a list, which
#: ``rows_table`` leaves to ``pa.array``).
COLUMN_KINDS = {
    "bool": st.booleans() | st.builds(np.bool_, st.booleans()),
    "int": st.integers(-(2**63), 2**63 - 1) | st.builds(np.int64, st.integers(-(2**63), 2**63 - 1)),
    "number": st.floats() | st.integers(-(2**53), 2**53) | st.builds(np.float64, st.floats()),
    "text": st.text(),
    "list": st.lists(st.floats(allow_nan=False), max_size=3),
}


def _same_values(ours: list[Any], theirs: list[Any]) -> bool:
    """Equal, a NaN equal to a NaN (and a null only to a null)."""
    return len(ours) == len(theirs) and all(
        a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))
        for a, b in zip(ours, theirs, strict=True)
    )


@settings(max_examples=150, deadline=None)
@given(
    kinds=st.lists(st.sampled_from([*COLUMN_KINDS, "null"]), min_size=1, max_size=6),
    data=st.data(),
    n=st.integers(0, 8),
)
def test_a_chunks_table_is_pyarrows_own_table_of_its_rows(kinds, data, n):
    """A chunk is written from its rows by ``rows_table``, which builds each column from its
    buffers (pyarrow's ``Table.from_pylist`` imports pandas): the same schema and values as
    ``from_pylist``, nulls, NaN, numpy scalars and missing keys included."""
    values = {
        f"c{len(kinds) - k}": [None] * n
        if kind == "null"
        else data.draw(st.lists(COLUMN_KINDS[kind] | st.none(), min_size=n, max_size=n))
        for k, kind in enumerate(kinds)
    }
    rows = [{name: column[r] for name, column in values.items()} for r in range(n)]
    for row in rows[1:]:  # (a row without a column: null there)
        for name in data.draw(st.sets(st.sampled_from(sorted(values)))):
            del row[name]
    theirs = pa.Table.from_pylist(rows)
    ours = rows_table(rows)
    assert ours.schema == theirs.schema
    for name in theirs.column_names:
        assert _same_values(ours.column(name).to_pylist(), theirs.column(name).to_pylist()), name


def test_a_sweeps_criteria_take_the_inline_tables_a_scenario_takes_and_huge_integers_are_refused(tmp_path):
    """``[criteria]`` of a sweep in the form ``{limit, marginal_high, requirements}`` (it was
    refused, though scenarios take it); ``{integers = [0, 2**64-1]}`` is one line (a numpy
    ValueError, before)."""
    from hil.config import ConfigError
    from hil.config.sweep import load_sweep

    sweep = tmp_path / "s.toml"
    sweep.write_text(
        'scenario = "paper-tf2"\nsamples = 2\n[random]\n"sensor.seed" = {integers = [1, 1000]}\n'
        '[criteria]\nfinal_error_max = {limit = 1e-3, marginal_high = 5e-4, requirements = ["SPR-101"]}\n'
    )
    points = load_sweep(str(sweep)).points
    assert points[0].scenario.reporting["final_error_max"].requirements == ("SPR-101",)
    assert points[0].scenario.criteria.final_error_max == 1e-3
    huge = '"sensor.seed" = {integers = [0, 18446744073709551615]}'
    sweep.write_text(f'scenario = "paper-tf2"\nsamples = 2\n[random]\n{huge}\n')
    with pytest.raises(ConfigError, match="within int64"):
        load_sweep(str(sweep))
