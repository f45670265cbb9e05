"""Bad input: one clear line naming file and key, exit status 2, never a traceback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers import CI_BENCH, HIL, HIL_ENV, HIL_EXEC, ROOT, wait_for_rows
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.data.trace import TRACE_COLUMNS, read_trace_csv

BENCH = (ROOT / "bench.toml").read_text()


def hil(*args: str, cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    env = HIL_ENV
    return subprocess.run(
        [*HIL, *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def bench_with(tmp_path: Path, old: str, new: str) -> Path:
    assert old in BENCH
    path = tmp_path / "bench.toml"
    path.write_text(BENCH.replace(old, new, 1))
    return path


BAD_BENCHES = [
    ("M = 0.25 ", "M = -0.25 ", "plant.M: must be positive"),
    ("R = 9.75 ", "R = 0.0 ", "plant.R: must be positive"),
    ("M = 0.25 ", "Mass = 0.25 ", "plant.Mass: unknown key; did you mean 'M'?"),
    ("M = 0.25 ", 'M = "heavy" ', "plant.M: must be a number"),
    ('R = ["1/R"]', "R = [0.0]", "R must be symmetric positive definite"),
    ('R = ["1/R"]', "R = [-2.0]", "R must be symmetric positive definite"),
    ("kf = 0.02 ", "kf = 0.0 ", "not controllable"),
    ("rate_hz = 1000.0", "rate_hz = 0", "loop.rate_hz: must be at least 10"),
    ("[loop]", "[loop\n", "not valid TOML"),
    ('Q = [0, "beta", "R"]', 'Q = [0, "gamma", "R"]', "unknown symbol 'gamma'"),
    ("S = [1e9, 1e6, 0]", "S = [1e9, 1e6]", "controller.S: must be 3 rows of 3 numbers"),
    ("process_noise = [1e-12, 1e-5, 1e1]", "process_noise = [1e-12, -1e-5, 1e1]", "estimator.process_noise:"),
    ("[safety]", "[safty]", "safty: unknown table or key; did you mean 'safety'?"),
    ("rate_hz = 1000.0", "rate_hz = 1e9", "loop.rate_hz: must be at most"),
]


@pytest.mark.parametrize(("old", "new", "message"), BAD_BENCHES)
def test_bad_bench_is_one_line_exit_2(tmp_path, old, new, message):
    path = bench_with(tmp_path, old, new)
    r = hil("run", "paper-tf2", "--bench", str(path), cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr
    assert str(path) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_a_misspelt_scenario_table_is_refused(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("duration = 1\n[plnt]\nM = 5.0\n[[moves]]\ntarget = 0.0\ntf = 1\n")
    r = hil("run", str(path), cwd=tmp_path)
    assert r.returncode == 2 and "plnt: unknown table or key; did you mean 'plant'?" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_perf_with_a_bad_local_bench_is_one_line(tmp_path):
    (tmp_path / "bench.toml").write_text("[plant]\nM = -1.0\n")
    r = hil("perf", "--seconds", "0.1", "--repeats", "10", "--runs", "1", "--starts", "1", cwd=tmp_path)
    assert r.returncode == 2 and "plant.M: must be positive" in r.stderr and "Traceback" not in r.stderr


def test_soak_stopped_by_sigterm_still_writes_its_report(tmp_path):
    out = tmp_path / "soak"
    proc = subprocess.Popen(
        [*HIL_EXEC, "soak", "--hours", "1", "--out", str(out)],
        cwd=tmp_path, env=HIL_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wait_for_rows(out, timeout=120)  # the soak's loop runs (a fixed sleep raced start-up under load)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert "Traceback" not in stderr
    report = json.loads((out / "soak.json").read_text())
    assert report["end_reason"].startswith("interrupted") and report["passed"] is False
    assert proc.returncode == 1


def test_unknown_scenario(tmp_path):
    r = hil("run", "paper-tf9", cwd=tmp_path)
    assert r.returncode == 2 and "unknown scenario" in r.stderr and "paper-tf2" in r.stderr


BAD_SCENARIOS = [
    ("duration = -1\n[[moves]]\ntarget = 0.0\ntf = 1\n", "duration: must be positive"),
    ("duration = 1\n[[moves]]\ntarget = 0.5\ntf = 1\n", "outside the stroke"),
    ("duration = 1\n[[moves]]\ntarget = 0.0\ntf = 1\nspeed = 3\n", "moves[0].speed: unknown key"),
    ("duration = 1\n", "needs [[moves]]"),
    ("duration = 1\n[[moves]]\ntarget = 0.0\n", "moves[0].tf: is required"),
    (
        "duration = 1\ninitial_state = [0.1, 0]\n[[moves]]\ntarget = 0.0\ntf = 1\n",
        "initial_state: must have 3",
    ),
]


@pytest.mark.parametrize(("text", "message"), BAD_SCENARIOS)
def test_bad_scenario_is_one_line_exit_2(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    r = hil("run", str(path), cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(max_size=200))
def test_random_scenario_text_never_raises(tmp_path, text):
    """Any text as a scenario: a ConfigError or a parsed scenario, never another exception."""
    from hil.config import ConfigError, load_bench, load_scenario

    path = tmp_path / "fuzz.toml"
    path.write_bytes(text.encode("utf-8", "surrogatepass"))  # invalid UTF-8 included
    try:
        load_scenario(str(path), load_bench(ROOT / "bench.toml"))
    except ConfigError as exc:
        assert str(exc).startswith(str(path))


@pytest.mark.realtime
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_run_stops_safely_with_complete_files(tmp_path, sig):
    """Kill a real-time run mid-move: the drive ends at 0 V and the files are complete."""
    out = tmp_path / "run"
    env = HIL_ENV
    proc = subprocess.Popen(
        [*HIL_EXEC, "run", "paper-tf3", "--realtime", "--out", str(out)],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wait_for_rows(out)  # then interrupt it mid-move
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1, stderr  # an interrupted run did not pass
    assert "Traceback" not in stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["end_reason"].startswith("interrupted")
    tr = read_trace_csv(out / "trace.csv")
    assert tuple(tr) == TRACE_COLUMNS
    n = len(tr["t"])
    assert n == metrics["loop"]["steps"] + 1 < 4001
    assert tr["u"][-1] == 0.0  # the final 0 V command
    assert not np.any(np.isnan(tr["x"]))  # every row complete
    from hil.data.recording import read_events, read_rrd

    _t_u, u = read_rrd(out / "run.rrd")["/control/u"]  # the recording is complete too
    np.testing.assert_array_equal(u, tr["u"])
    assert read_events(out / "run.rrd")[-1][2].startswith("end: interrupted")  # and says why it ended


class _SinkSignalledOnItsThirdChunk:
    """A trace sink during whose writing a real SIGTERM lands (as one may, mid-write)."""

    def __init__(self) -> None:
        self.started = self.finished = 0

    def tasks(self, rows):
        def write() -> None:
            self.started += 1
            if self.started == 3:
                os.kill(os.getpid(), signal.SIGTERM)
            self.finished += 1

        return [write]

    def close(self) -> None:
        pass


def test_a_signal_landing_inside_a_writer_stops_the_run_and_loses_no_row(tmp_path):
    """The stop ends the loop at the next period boundary: the writing task it landed in
    finishes (raised from the handler, it used to cut a recording chunk short: run.rrd lost
    the 250 rows of /control/u whose send_columns it interrupted)."""
    from hil.bench.runner import RunOptions, run_scenario
    from hil.config import load_bench, load_scenario
    from hil.data.recording import read_rrd

    scenario = load_scenario("paper-tf3", load_bench(ROOT / "bench.toml"))
    sink = _SinkSignalledOnItsThirdChunk()
    outcome = run_scenario(scenario, RunOptions(out=tmp_path), extra_sinks=[sink])
    assert outcome.result.reason == "interrupted by SIGTERM"
    assert "not computed" in outcome.metrics["analysis"]  # a stopped run is not analysed
    assert outcome.metrics["loop"]["steps"] == 3000  # three chunks of 1000 rows, then the stop
    assert sink.started == sink.finished == 4  # the third write finished; the last chunk too
    tr = read_trace_csv(tmp_path / "trace.csv")
    assert len(tr["t"]) == 3001 and tr["u"][-1] == 0.0
    _t_u, u = read_rrd(tmp_path / "run.rrd")["/control/u"]
    np.testing.assert_array_equal(u, tr["u"])
    assert outcome.metrics["recorder_errors"] == []


@pytest.mark.realtime
def test_ctrl_c_stops_the_whole_suite(tmp_path):
    """SIGINT during a suite's first (real-time, CAN) case: the suite stops there, reports it,
    and writes its JUnit file for what ran. (On the CI bench: with the rig's 20 ms watchdog a
    stall of a loaded machine ended the first case before its trace had rows to wait for.)"""
    out = tmp_path / "suite"
    args = ["suite", "paper-tf3", "paper-tf2", "paper-tf2.5", "--drive", "can", "--bus", "virtual:s"]
    proc = subprocess.Popen(
        [*HIL_EXEC, *args, "--bench", str(CI_BENCH), "--out", str(out)],
        cwd=tmp_path, env=HIL_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wait_for_rows(out / "paper-tf3", timeout=60)
    assert proc.poll() is None, "the suite ended before its first case was mid-move"
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "Traceback" not in stderr, stderr
    assert "2 of 3 scenarios not run" in stderr
    cases = ET.parse(out / "junit.xml").getroot().iter("testcase")
    assert [c.get("name") for c in cases] == ["paper-tf3"]
    assert not (out / "paper-tf2").exists()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_while_a_case_writes_its_outputs_stops_the_suite_at_once(tmp_path, sig):
    """A signal that came while a case finished its outputs was noted and nothing more: the
    suite ran on to its end and exited 0 (5 of 17 tries). The signal lands at the end of the
    first case here (its metrics.json appears), whenever that is: the suite stops after it,
    exits 1 within 2 s, without the report (hil report writes it), the JUnit file of what ran."""
    out = tmp_path / "suite"
    args = ["suite", "paper-tf2", "paper-tf2.5", "paper-tf3", "--out", str(out)]
    proc = subprocess.Popen(
        [*HIL_EXEC, *args],
        cwd=tmp_path,
        env=HIL_ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    first = out / "paper-tf2" / "metrics.json.tmp"
    deadline = time.monotonic() + 120
    while (
        not (first.exists() or (out / "paper-tf2" / "metrics.json").exists()) and time.monotonic() < deadline
    ):
        time.sleep(0.0005)
    proc.send_signal(sig)
    sent = time.monotonic()
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "Traceback" not in stderr, stdout + stderr
    assert time.monotonic() - sent < 2.0 + 1.0  # (a process's exit beside the others of the suite)
    names = [c.get("name") for c in ET.parse(out / "junit.xml").getroot().iter("testcase")]
    assert names and names[0] == "paper-tf2" and len(names) < 3, names
    assert not (out / "report.html").exists() and "hil report" in stderr


TRIGGER_NO = """
[[assessments]]
kind = "trigger_response"
trigger = { signal = "stale", above = 0.5 }
response = { signal = "u", above = -0.01, below = 0.01 }
within = 0.03
require_trigger = "no"
"""


@pytest.mark.parametrize(
    ("args", "files", "message"),
    [
        (["list", "bogus"], {}, "'bogus' is not one of"),
        (["run", "move.toml", "--dut-serial", "SN\x1b[31m\x07"], {}, "a control character (0x1b)"),
        (["run", "move.toml", "--dut-serial", "x" * 300], {}, "300 characters, at most 200"),
        (["run", "move.toml", "--operator", b"op\xff"], {}, "not UTF-8"),
        (
            ["run", "move.toml", "--bench", "b.toml"],
            {"b.toml": '[dut]\nserial = "SN\\u0007"\n'},
            "control character",
        ),
        (
            ["run", "move.toml", "--rrd", "/proc/x.rrd", "--out", "r"],
            {},
            "--rrd /proc/x.rrd: cannot write here",
        ),
        (
            [
                "run",
                "move.toml",
                "--drive",
                "cia402",
                "--bus",
                "virtual:x",
                "--bench",
                "b.toml",
                "--out",
                "r",
            ],
            {"b.toml": "[cia402]\ncounts_per_metre = 2e10\n"},
            "beyond 6064's 32 bits",
        ),
        (["run", "trig.toml"], {"trig.toml": "MOVE" + TRIGGER_NO}, "require_trigger: must be true or false"),
        (["run", "q.toml"], {"q.toml": 'MOVE\n[controller]\nQ = [0, -1.0, "R"]\n'}, "Q is indefinite"),
        (
            ["run", "w.toml"],
            {
                "w.toml": 'MOVE\n[[assessments]]\nkind = "bounds"\nsignal = "position"\nhigh = 1.0\n'
                "t_start = 1.0002\nt_end = 1.0007\n"
            },
            "holds no period",
        ),
        (
            ["run", "x.toml", "--drive", "can", "--bus", "virtual:bx", "--out", "r"],
            {"x.toml": 'MOVE\n[[assessments]]\nkind = "bounds"\nsignal = "x"\nhigh = 1.0\n'},
            "x is the true state",
        ),
    ],
    ids=[
        "list",
        "control-chars",
        "long-serial",
        "non-utf8",
        "bench-serial",
        "rrd",
        "counts",
        "trigger",
        "Q",
        "window-between-rows",
        "truth-over-can",
    ],
)
def test_more_bad_input_is_one_line_exit_2_and_nothing_left(tmp_path, args, files, message):
    from helpers import MOVE_SCENARIO

    (tmp_path / "move.toml").write_text(MOVE_SCENARIO)
    for name, text in files.items():
        (tmp_path / name).write_text(text.replace("MOVE", MOVE_SCENARIO))
    argv = [a if isinstance(a, bytes) else a.encode() for a in args]
    r = subprocess.run(
        [*(a.encode() for a in HIL), *argv], cwd=tmp_path, env=HIL_ENV, capture_output=True, timeout=120
    )
    stderr = r.stderr.decode(errors="replace")
    assert r.returncode == 2, stderr
    assert len(stderr.strip().splitlines()) == 1 and message in stderr and "Traceback" not in stderr, stderr
    assert not (tmp_path / "r").exists()


@pytest.fixture(scope="module")
def a_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from helpers import MOVE_SCENARIO

    folder = tmp_path_factory.mktemp("damaged")
    (folder / "move.toml").write_text(MOVE_SCENARIO)
    r = subprocess.run([*HIL, "run", "move.toml", "--out", "run", "--no-record"], cwd=folder, env=HIL_ENV,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return folder / "run"


DAMAGES = {
    "empty": ("metrics.json", lambda m: {}, "scenario: field required"),
    "measurements-5": ("metrics.json", lambda m: {**m, "measurements": 5}, "measurements: input should be"),
    "at-soon": (
        "metrics.json",
        lambda m: {**m, "measurements": [{**m["measurements"][0], "at_s": "soon"}]},
        "measurements.0.at_s",
    ),
    "surrogate": ("metrics.json", lambda m: {**m, "scenario": "\ud800"}, "not valid unicode"),
    "no-controller": (
        "metrics.json",
        lambda m: {k: v for k, v in m.items() if k != "controller"},
        "controller",
    ),
    "trace-without-x": ("trace.csv", "x\n1\n", "no column t, x_meas, u, target"),
    "header-only": ("trace.csv", None, "trace.csv has no rows"),
    "no-provenance": ("provenance.json", "", "no provenance.json"),
}


@pytest.mark.parametrize("command", ["report", "compare"])
@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_run_folder_is_one_line_naming_the_file(tmp_path, a_run, damage, command):
    """report and compare of a run folder whose metrics.json, trace.csv or provenance.json is
    damaged: one line and exit 2 (a KeyError, TypeError or matplotlib traceback, or a report of
    a header-only trace, before)."""
    import shutil

    name, change, message = DAMAGES[damage]
    if command == "compare" and name == "provenance.json":
        pytest.skip("compare reads no provenance")
    folder = tmp_path / "d"
    shutil.copytree(a_run, folder)
    path = folder / name
    if name == "metrics.json":
        path.write_text(json.dumps(change(json.loads(path.read_text()))))
    elif name == "provenance.json":
        path.unlink()
    else:
        path.write_text(change if change is not None else (a_run / name).read_text().splitlines()[0] + "\n")
    args = ["report", str(folder)] if command == "report" else ["compare", str(folder), str(a_run)]
    r = subprocess.run([*HIL, *args], cwd=tmp_path, env=HIL_ENV, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr, lines


def test_settling_on_an_open_loop_run_needs_a_target(tmp_path):
    text = (ROOT / "scenarios" / "paper-open-loop.toml").read_text()
    (tmp_path / "s.toml").write_text(
        text + '\n[[assessments]]\nkind = "settle"\ntolerance = 0.001\nt_start = 1.0\n'
    )
    r = subprocess.run([*HIL, "run", "s.toml", "--out", "r"], cwd=tmp_path, env=HIL_ENV, capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "an open-loop run has no move" in r.stderr.strip().splitlines()[-1], r.stderr
    assert not (tmp_path / "r").exists()


def test_a_garbage_mf4_baseline_is_one_line(tmp_path):
    """A file that starts as MDF and breaks: one line (asammdf's half-made MDF4 printed an
    "Exception ignored in __del__" traceback after it)."""
    from helpers import MOVE_SCENARIO

    (tmp_path / "ref.mf4").write_bytes(b"MDF     4.10    amdf4.10" + bytes(40) + b"garbage" * 100)
    baseline = '[[assessments]]\nkind = "baseline"\nfile = "ref.mf4"\nsignal = "position"\nabs_tol = 1e-3\n'
    (tmp_path / "s.toml").write_text(MOVE_SCENARIO + baseline)
    r = subprocess.run(
        [*HIL, "run", "s.toml"], cwd=tmp_path, env=HIL_ENV, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "not an MF4 file asammdf reads" in r.stderr


def test_compare_refuses_a_figure_it_cannot_write_before_its_table(tmp_path, a_run):
    for figure, message in (
        ("cmp.xyz", "a figure is .png, .pdf, .svg"),
        ("/proc/x.png", "cannot write here"),
    ):
        r = subprocess.run([*HIL, "compare", str(a_run), str(a_run), "--plot", figure], cwd=tmp_path,
                           env=HIL_ENV, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 2 and r.stdout == "" and message in r.stderr, (r.stdout, r.stderr)


def test_force_onto_a_folder_it_cannot_remove_is_one_line(tmp_path, a_run):
    import shutil

    folder = tmp_path / "kept"
    shutil.copytree(a_run, folder)
    if subprocess.run(["chattr", "+i", str(folder / "trace.csv")], capture_output=True).returncode:
        pytest.skip("chattr +i is not possible here (not root, or the file system has no such flag)")
    try:
        r = subprocess.run([*HIL, "run", str(ROOT / "scenarios" / "paper-tf2.toml"), "--out", str(folder),
                            "--force", "--no-record"], cwd=tmp_path, env=HIL_ENV, capture_output=True,
                           text=True, timeout=60)  # fmt: skip
    finally:
        subprocess.run(["chattr", "-i", str(folder / "trace.csv")], capture_output=True)
    assert (
        r.returncode == 2 and "--force cannot remove the earlier output" in r.stderr.strip().splitlines()[-1]
    )
    assert "Traceback" not in r.stderr
