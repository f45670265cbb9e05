"""What a command imports before it does its work: ``hil --version`` nothing, ``hil run --help``
no implementation, and a simulated ``hil run`` none of what only other drives, the analysis or
the recording need (python-can, canopen, cantools, numba, pandas, rerun; filterpy and scipy's
optimisers when the analysis and the KF's gains are cached). Start-up time is measured by
``hil perf``, never asserted; what is imported is a property of the code."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from helpers import HIL_ENV, hil_then

#: Only the other drives, the analysis, the KF's full filter or the recording need these.
HEAVY = [
    "can",
    "canopen",
    "cantools",
    "numba",
    "pandas",
    "rerun",
    "filterpy",
    "scipy.optimize",
    "scipy.stats",
]


def imported(
    args: list[str], cwd, env: dict[str, str] | None = None, watched: set[str] | None = None
) -> list[str]:
    """The modules of ``watched`` (default :data:`HEAVY`, numpy and pydantic) that ``hil ARGS``
    imported in its own process."""
    return json.loads(hil_then(args, loaded(watched or set(HEAVY) | {"numpy", "pydantic"}), cwd, env)[1])


def loaded(modules: set[str]) -> str:
    """The expression for :func:`helpers.hil_then` that prints which of ``modules`` are imported."""
    return f"json.dumps(sorted(m for m in {sorted(modules)!r} if m in sys.modules))"


def test_version_imports_nothing_of_the_bench(tmp_path):
    assert imported(["--version"], tmp_path) == []


@pytest.mark.parametrize("command", [["run", "--help"], ["list"]])
def test_help_and_listing_import_no_implementation(tmp_path, command):
    assert set(imported(command, tmp_path)) <= {"pydantic"}


def test_a_simulated_run_imports_what_it_uses_only(tmp_path):
    """The second run of a move reads its analysis and the KF's gains from the cache: its
    process imports none of :data:`HEAVY` (the recording's own process imports rerun)."""
    env = {"HIL_CACHE_DIR": str(tmp_path / "cache")}
    first = imported(["run", "paper-tf2", "--out", "first"], tmp_path, env)
    assert "can" not in first and "canopen" not in first and "rerun" not in first, first
    assert imported(["run", "paper-tf2", "--out", "second"], tmp_path, env) == ["numpy", "pydantic"]
    metrics = json.loads((tmp_path / "second" / "metrics.json").read_text())
    assert metrics["passed"] and metrics["moves"][0]["optimal_cost_j"] is not None
    assert (tmp_path / "second" / "run.rrd").stat().st_size > 0
    # Reading the run back (its trace.csv): no pandas either (pyarrow's to_numpy imports it).
    shown = imported(["plot", "second"], tmp_path, env)
    assert "pandas" not in shown and (tmp_path / "second" / "plot.png").is_file(), shown


def test_a_sweep_writes_reads_and_resumes_without_pandas(tmp_path):
    """pyarrow imports pandas (0.2 s) in ``Table.from_pylist`` and in ``pq.read_table``: a
    sweep builds its chunks, reads them back, joins, plots and resumes without either."""
    spec = tmp_path / "s.toml"
    spec.write_text('scenario = "paper-tf2"\nsamples = 3\n[random]\n"sensor.seed" = {integers = [1, 1000]}\n')
    assert imported(["sweep", str(spec), "--out", "s"], tmp_path, watched={"pandas"}) == []
    assert imported(["sweep", str(spec), "--out", "s", "--resume"], tmp_path, watched={"pandas"}) == []
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["runs_done"] == 3 and summary["runs_this_time"] == 0, summary
    assert (tmp_path / "s" / "histograms.png").stat().st_size > 0


def test_a_run_without_its_analysis_measures_as_ever_and_leaves_the_analysis_empty(tmp_path, monkeypatch):
    """``hil run --no-analysis``: the run, its files and its measurements as ever; the move's
    bound, feasibility, fastest t_f and J* are null, and nothing computed them."""
    from click.testing import CliRunner

    from hil.cli import main
    from hil.data import metrics

    def refuse(*args: object) -> None:
        raise AssertionError("the analysis ran")

    monkeypatch.setattr(metrics, "_analyse_move", refuse)
    monkeypatch.setenv("HIL_CACHE_DIR", "")
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["run", "paper-tf2", "--no-analysis", "--no-record", "--out", str(out)])
    assert result.exit_code == 0, result.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["passed"] and {f["name"] for f in m["measurements"]} >= {"final error at t_f", "peak current"}
    move = m["moves"][0]
    analysed = ("tf_feasible", "min_time_bound_s", "min_feasible_tf_s", "optimal_cost_j")
    assert [move[k] for k in analysed] == [None] * 4
    assert json.loads((out / "provenance.json").read_text())["options"]["analysis"] is False
    assert "t_f feasible          -" in result.output


def test_a_run_refuses_bad_input_before_it_imports_the_runner(tmp_path):
    """Bad input used to be refused after the runner's and the design check's imports (scipy,
    the loop, the analysis: 0.4 s of a 0.7 s refusal, with the recording process importing
    rerun beside it). (Checked before the runner's imports, a scenario imported every module of
    hil.control, numba with them, to find a bound none of its moves needed: the cached run
    above would see numba.)"""
    (tmp_path / "bad.toml").write_text("duration = -1.0\n")
    runner = {"hil.bench.runner", "hil.control.bound", "hil.control.compiled", "scipy.linalg", *HEAVY}
    assert imported(["run", "bad.toml"], tmp_path, watched=runner) == []


def test_each_named_module_registers_its_drive():
    """``DRIVES.where`` names the module of each built-in drive: importing that module alone, in
    a fresh process, registers the name (a lookup then imports nothing else)."""
    from drivers.base import DRIVES

    for name, module in DRIVES.where.items():
        script = (
            f"import importlib; from drivers.base import DRIVES; importlib.import_module({module!r}); "
            f"assert {name!r} in DRIVES._entries, sorted(DRIVES._entries)"
        )
        run = subprocess.run(
            [sys.executable, "-P", "-c", script], capture_output=True, text=True, env=HIL_ENV
        )
        assert run.returncode == 0, (name, module, run.stderr)


def test_a_bench_on_a_bus_imports_python_can_without_asammdf(tmp_path):
    """python-can imports asammdf and pandas for its MF4 classes whenever they are installed
    (0.35 s of a 0.43 s ``import can`` here): ``hil`` holds that back. A run on a bus that
    gets as far as opening it has python-can and cantools, and neither of those."""
    bus = ["--drive", "can", "--bus", "remote:ws://127.0.0.1:9/", "--out", "run"]  # (nothing listens)
    watched = loaded({"can", "cantools", "asammdf", "pandas"})
    run, said = hil_then(["run", "paper-tf2", *bus], watched, tmp_path)
    assert "cannot open bus" in run.stderr, run.stderr
    assert json.loads(said) == ["can", "cantools"]


MF4_PROBE = """
import json, sys
from drivers.python_can import defer_mf4, mf4_module
defer_mf4()
import can, canopen
held = sorted(m for m in ("asammdf", "pandas") if m in sys.modules)
mf4 = mf4_module()
with mf4.MF4Writer(sys.argv[1]) as writer:
    writer.on_message_received(can.Message(arbitration_id=0x181, data=[1, 2, 3], timestamp=1.5))
frames = [[m.arbitration_id, list(m.data)] for m in mf4.MF4Reader(sys.argv[1])]
print(json.dumps([held, frames]))
"""


def test_python_cans_mf4_writer_and_reader_work_when_asked_for_after_the_deferral(tmp_path):
    """Held back, asammdf comes in when an MF4 is asked for: python-can's own writer and reader
    (a copy of its MF4 module imported with asammdf) write a file that asammdf reads alone."""
    import asammdf

    path = tmp_path / "can.mf4"
    run = subprocess.run(
        [sys.executable, "-P", "-c", MF4_PROBE, str(path)],
        cwd=tmp_path, capture_output=True, text=True, timeout=120, env=HIL_ENV,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    held, frames = json.loads(run.stdout)
    assert held == [] and frames == [[0x181, [1, 2, 3]]]
    with asammdf.MDF(path) as mdf:
        assert mdf.get("CAN_DataFrame.ID").samples.tolist() == [0x181]
