"""Nothing hangs, nothing is overwritten, no input is taken on faith (issue 16).

Each row of the issue has a test here that reproduces it: bad inputs that used to run, stalls
that used to hang, sweeps that ignored Ctrl-C, files replaced without ``--force``, fits on
faulted data. Signals are real signals sent to real processes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
import typing
from pathlib import Path

import annotated_types
import pyarrow.parquet as pq
import pytest
import tomli_w
from helpers import HIL, HIL_ENV, ROOT, hil_process, signal_through_another_thread, wait_for_rows
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.bench.sweep import STOP_GRACE_S
from hil.data.trace import read_trace_csv

BENCH = (ROOT / "bench.toml").read_text()
MOVE = "[limits]\nsupply_voltage = 100.0\n[[moves]]\ntarget = 0.05\ntf = 0.8\n"


def hil(*args: str, cwd: Path, timeout: float = 90) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*HIL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=HIL_ENV
    )


def assert_refused(r: subprocess.CompletedProcess[str], message: str) -> None:
    """One line naming the problem, exit status 2, never a traceback."""
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert message in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


BAD_BENCH_VALUES = [
    ("supply_voltage = 24.0", "supply_voltage = 1e12", "limits.supply_voltage: must be at most"),
    ("latency = 0.0 ", "latency = 1e6 ", "sensor.latency: must be at most"),
    (
        "stall_voltage_fraction = 0.3",
        "stall_voltage_fraction = 2.0",
        "stall_voltage_fraction: must be at most",
    ),
    ("rate_hz = 1000.0", "rate_hz = 0.37", "loop.rate_hz: must be at least"),
    (
        'on_sensor_loss = "brake"',
        'on_sensor_loss = "retreat"\nretreat_position = 5.0',
        "safety.retreat_position: 5 m is outside the stroke",
    ),
    ("soft_margin = 1e-3", "soft_margin = 0.09", "safety.soft_margin"),
]


@pytest.mark.parametrize(("old", "new", "message"), BAD_BENCH_VALUES)
def test_a_non_physical_bench_value_is_refused_and_leaves_no_folder(tmp_path, old, new, message):
    assert old in BENCH
    bench = tmp_path / "bench.toml"
    bench.write_text(BENCH.replace(old, new, 1))
    r = hil("run", "paper-tf2", "--bench", str(bench), "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert_refused(r, message)
    assert not (tmp_path / "run").exists()


def test_an_empty_bench_file_is_refused(tmp_path):
    (tmp_path / "empty.toml").write_text("# nothing\n")
    r = hil("run", "paper-tf2", "--bench", "empty.toml", cwd=tmp_path)
    assert_refused(r, "the bench file is empty")


BAD_SCENARIOS = [
    ("initial_state = [0.1, 1e6, 0.0]\n" + MOVE, "initial_state: speed 1e+06 m/s is beyond"),
    ("initial_state = [0.1, 0.0, 1e4]\n" + MOVE, "initial_state: current 10000 A is beyond"),
    ("[open_loop]\nvoltage = 1e6\n", "open_loop: the step at t = 0 s, 1e+06 V, is beyond the supply"),
    ("[[moves]]\ntarget = 0.05\ntf = 1e-9\n", "shorter than one control period"),
    ('initial_state = [0.1, 0.0, 0.0]\n[[moves]]\ntarget = 0.1\ntf = "min"\n', "nothing to move"),
    ("moves = []\n", "moves: has no move or step"),
    (MOVE + '[criteria]\nfault_detected = "sensor-explode"\n', "'sensor-explode' is not a kind"),
    (
        MOVE + "[criteria]\npositions = [{t = 50.0, target = 0.05, tolerance = 1e-3}]\n",
        "criteria.positions[0].t: 50 s is after the scenario's end",
    ),
    (MOVE + '[[faults]]\nkind = "loop-stall"\nt = 0.3\nstall = 1e9\n', "faults[0].stall: must be at most"),
    (MOVE + "[criteria]\nfault_detected_within = 0.1\n", "fault_detected_within: needs fault_detected"),
]


@pytest.mark.parametrize(("body", "message"), BAD_SCENARIOS)
def test_a_scenario_that_cannot_be_run_or_checked_is_refused(tmp_path, body, message):
    path = tmp_path / "s.toml"
    path.write_text("duration = 1.0\n" + body)
    r = hil("run", str(path), "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert_refused(r, message)
    assert not (tmp_path / "run").exists()


def test_a_retreat_outside_the_stroke_is_refused_in_a_scenario(tmp_path):
    text = (ROOT / "scenarios" / "passing-car-sensor-dropout.toml").read_text()
    assert "retreat_position = " in text
    lines = [
        "retreat_position = 5.0" if line.startswith("retreat_position") else line
        for line in text.splitlines()
    ]
    path = tmp_path / "s.toml"
    path.write_text("\n".join(lines) + "\n")
    assert_refused(hil("run", str(path), cwd=tmp_path), "retreat_position: 5 m is outside the stroke")


def test_an_injected_stall_is_bounded_by_the_run(tmp_path):
    """A stall of 3000 s in a 1 s move used to integrate 3000 s of plant: now the run ends on
    time, with the stall detected and every file complete."""
    path = tmp_path / "stall.toml"
    path.write_text("duration = 1.0\n" + MOVE + '[[faults]]\nkind = "loop-stall"\nt = 0.3\nstall = 3000.0\n')
    out = tmp_path / "run"
    r = hil("run", str(path), "--no-record", "--out", str(out), cwd=tmp_path, timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert [e["kind"] for e in metrics["safety"]["events"]] == ["loop-stall"]
    tr = read_trace_csv(out / "trace.csv")
    assert len(tr["t"]) == metrics["loop"]["steps"] + 1 and tr["t"][-1] == pytest.approx(1.0)
    assert tr["u"][-1] == 0.0


def test_a_port_connected_to_itself_is_not_a_server():
    """The wait for a bus server or a viewer connected to the port it waits for, from a source
    port the kernel picks. Where the kernel picks that very port (free ports are in its
    ephemeral range), TCP connects the socket to itself, and a server that had not started
    yet counted as listening. Here the source is that port on purpose."""
    import socket

    from hil.net import free_port, listens

    port = free_port()
    with socket.socket() as s:  # what the check alone saw
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        assert s.connect_ex(("127.0.0.1", port)) == 0
    assert not listens(port, source=port)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        assert listens(server.getsockname()[1])


def _last_row_t(trace: Path) -> float:
    """The time (s) of the last whole row in a run's ``trace.csv`` (being written)."""
    deadline = time.monotonic() + 30
    while not (lines := trace.read_bytes().split(b"\n")[1:-1]):  # (the last: half-written)
        assert time.monotonic() < deadline, "no whole row in 30 s"
        time.sleep(0.01)
    return float(lines[-1].split(b",", 1)[0])


STALL_AT_S = 1.0  # (s: some 750 periods after the first rows are due, to write them in)


@pytest.mark.realtime
@pytest.mark.parametrize("taken_by", ["the process", "another thread"])
def test_a_signal_ends_a_real_time_stall_at_once(tmp_path, taken_by):
    """The stall used to sleep through SIGINT and SIGTERM: the signal now cuts it short, also
    where one of the process's other threads receives it (the recorder's writer here): the
    main thread's one long wait was not woken, and the handler ran only at the stall's end,
    29 s later (seen once beside a CAN test). Here the signal goes to such a thread on purpose.

    The loop writes its first rows in its slack before the stall. Starved of the CPU, it had
    none, and its first rows came only after the stall, with the signal then in the run's
    analysis or after it (seen once in CI, and every time niced beside two hogs): such a try
    did not test the stall, and is tried again."""
    path = tmp_path / "stall.toml"
    path.write_text(
        f'duration = 30.0\n{MOVE}[[faults]]\nkind = "loop-stall"\nt = {STALL_AT_S}\nstall = 3000.0\n'
    )
    for attempt in range(3):
        out = tmp_path / f"run{attempt}"
        proc = hil_process("run", str(path), "--realtime", "--out", str(out), cwd=tmp_path)
        wait_for_rows(out, size=100, timeout=120)  # the loop runs, before or in the stall
        if _last_row_t(out / "trace.csv") <= STALL_AT_S:
            break
        proc.kill()
        proc.communicate()
    else:
        pytest.fail("the loop wrote its first rows only after its stall, three times")
    time.sleep(1.0)
    t0 = time.monotonic()
    if taken_by == "the process":
        proc.send_signal(signal.SIGINT)
    else:
        signal_through_another_thread(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    waited = time.monotonic() - t0
    assert proc.returncode == 1 and "Traceback" not in stderr, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["end_reason"] == "interrupted by SIGINT"
    assert metrics["loop"]["steps"] < 10_000  # it did not sleep on to the end
    tr = read_trace_csv(out / "trace.csv")
    assert len(tr["t"]) == metrics["loop"]["steps"] + 1 and tr["u"][-1] == 0.0
    assert waited < 15.0  # about a second here: the outputs are written, not the analysis


#: In a process of its own: ``setup`` puts a stop handler in for SIGTERM and defines ``step``; a
#: second process sends SIGTERM as fast as it can, and the main thread does ``step()`` for 3 s,
#: then says "ok".
_FLOODED = """
import os, signal, subprocess, sys, time
{setup}
kill = f"import os, signal\\nwhile True: os.kill({{os.getpid()}}, signal.SIGTERM)"
flood = subprocess.Popen([sys.executable, "-c", kill])
end = time.monotonic() + 3.0
try:
    while time.monotonic() < end:
        step()
finally:
    flood.kill()
print("ok")
"""

#: Where a stop handler lands while the main thread waits or is in another handler.
STOP_HANDLERS = {
    "the clock's stall": (
        "from hil.bench.clock import RealTimeClock\n"
        "from hil.bench.signals import SignalGuard\n"
        "clock, guard = RealTimeClock(1e-3), SignalGuard()\n"
        "guard.poll(clock.interrupt)\n"
        "signal.signal(signal.SIGTERM, guard.handler)\n"
        "step = lambda: clock.sleep(1e-5)"
    ),
    "a sweep worker": (
        "from hil.bench.sweep import _pool_worker_start, _WorkerStop\n"
        "_pool_worker_start()\n"
        "step = _WorkerStop.is_set"
    ),
}


@pytest.mark.parametrize("where", STOP_HANDLERS)
def test_a_flood_of_stop_signals_never_deadlocks_a_handler(tmp_path, where):
    """The handlers used to set a ``threading.Event``, whose ``set()`` takes the Event's lock.
    A handler that landed while the main thread held that lock (inside the clock's wait on
    the Event, or inside another handler's ``set()``: a terminal's Ctrl-C and the sweep's
    passed-on SIGINT come together) waited for itself, for ever. Under this flood, each further
    signal's handler ran inside that wait, one in another, to a ``RecursionError``. Now they
    set plain flags."""
    script = _FLOODED.format(setup=STOP_HANDLERS[where])
    proc = subprocess.Popen(
        [sys.executable, "-c", script], cwd=tmp_path, env=HIL_ENV, start_new_session=True,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # (its flood too)
        proc.communicate()
        pytest.fail(f"{where}: still in its handler 60 s after a 3 s flood of SIGTERM")
    assert proc.returncode == 0 and out.strip() == "ok", err[-2000:]


SWEEP = """scenario = "paper-tf2"
controller = "sdre"
[set]
duration = 1.2
[grid]
"moves.tf" = {start = 0.9, stop = 1.1, num = 12}
"""


def test_ctrl_c_stops_a_sweep_with_workers_and_resume_always_makes_progress(tmp_path):
    """SIGINT used to leave the workers running and throw away what they had done: now each
    round of Ctrl-C and --resume keeps every run that finished, and the sweep completes. The
    first two rounds are interrupted once a run of their own has finished (its chunk on disk),
    the third resumes to the end. (After a fixed wait instead, a round could end before its
    Ctrl-C on a fast machine, or be interrupted before any run on a busy one.)"""
    from hil.bench.sweep import done_indices

    spec = tmp_path / "s.toml"
    spec.write_text(SWEEP)
    out = tmp_path / "sweep"
    counts = []
    for round_ in range(3):
        before = len(done_indices(out))
        args = ["sweep", str(spec), "--workers", "2", "--out", str(out), *(["--resume"] if round_ else [])]
        proc = hil_process(*args, cwd=tmp_path)
        deadline = time.monotonic() + 120
        while round_ < 2 and proc.poll() is None and len(done_indices(out)) == before:
            assert time.monotonic() < deadline, "no run finished in 120 s"
            time.sleep(0.02)
        if proc.poll() is not None or round_ == 2:
            _, stderr = proc.communicate(timeout=120)
            assert proc.returncode == 0, stderr
            break
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
        # About 2 s here; the sweep waits at most STOP_GRACE_S for its workers' runs.
        assert time.monotonic() - t0 < STOP_GRACE_S, stderr
        assert "Traceback" not in stderr, stderr
        rows = pq.read_table(out / "results.parquet").num_rows if (out / "results.parquet").exists() else 0
        counts.append(rows)
        if rows == 12:
            break  # the signal came after the last run had finished, while the summary was written
        assert proc.returncode == 1 and rows > before, (before, counts, stderr)  # what it finished is kept
    assert counts and counts[0] < 12  # it was interrupted at least once, with runs left to do
    table = pq.read_table(out / "results.parquet")
    assert sorted(table.column("index").to_pylist()) == list(range(12))
    assert not [p for p in _children_of_sweeps()]  # no worker left behind


def test_ctrl_c_while_a_sweep_is_read_stops_its_warm_workers(tmp_path):
    """The local pool starts while the sweep file is read (1,000 points here, a second or
    more): a Ctrl-C then is one line, no folder, and the workers end with the sweep."""
    out = tmp_path / "sweep"
    proc = hil_process("sweep", "production-spread", "--workers", "2", "--out", str(out), cwd=tmp_path)
    workers: set[int] = set()
    deadline = time.monotonic() + 30
    while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
        workers = _pool_workers(proc.pid)
        time.sleep(0.02)
    # (the sweep's folder is made once its points are read)
    assert len(workers) == 2 and not out.exists(), "the pool did not start while the sweep was read"
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=STOP_GRACE_S)
    assert proc.returncode in (1, 130) and "Traceback" not in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1, stderr
    assert not out.exists()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(Path(f"/proc/{pid}").exists() for pid in workers):
        time.sleep(0.05)
    assert not [pid for pid in workers if Path(f"/proc/{pid}").exists()]


def test_ctrl_c_while_the_report_is_written_finishes_it_and_exits_1(tmp_path):
    """After the runs, a Ctrl-C is recorded, not raised (raised, it landed in a finalizer once,
    printed as an ignored exception, and the sweep went on to exit 0): the summary and the
    plots are written whole, then one line and status 1."""
    spec = tmp_path / "s.toml"
    spec.write_text(SWEEP.replace('controller = "sdre"\n', ""))  # (12 quick runs)
    out = tmp_path / "sweep"
    proc = hil_process("sweep", str(spec), "--out", str(out), cwd=tmp_path)
    deadline = time.monotonic() + 120
    while not (out / "results.parquet").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.002)
    assert proc.poll() is None and not (out / "summary.json").exists(), "no report phase to signal in"
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "Traceback" not in stderr, stderr
    said = "interrupted (SIGINT) while the report was written; it is complete"
    assert stderr.strip().splitlines() == [said], stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs_done"] == 12 and summary["plots"]
    assert all(Path(p).read_bytes()[:4] == b"\x89PNG" for p in summary["plots"])


def _pool_workers(pid: int) -> set[int]:
    """The pool workers ``pid`` started (Linux's /proc; not its resource tracker)."""
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):  # (the thread or the child has ended)
            for child in (task / "children").read_text().split():
                if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                    found.add(int(child))
    return found


def _children_of_sweeps() -> list[str]:
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout.splitlines()
    return [line for line in ps if "multiprocessing.spawn" in line and "hil" in line]


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("samples = 1000000000\n", "samples: must be at most"),
        (
            '[grid]\n"moves.tf" = {start = 0.5, stop = 1.0, num = 10000000}\n',
            "grid.moves.tf.num: must be at most",
        ),
        (
            '[grid]\n"moves.tf" = {start = 0.5, stop = 1.0, num = 0}\n',
            "grid.moves.tf.num: must be at least 1",
        ),
        (
            '[grid]\n"moves.tf" = {start = 0.5, stop = 1.0, num = 1000}\n'
            '"limits.supply_voltage" = {start = 50.0, stop = 100.0, num = 1000}\n',
            "1,000,000 points",
        ),
        (
            '[grid]\n"moves.tf" = [1.0, 1.5]\n[random]\n"moves.tf" = {uniform = [1.0, 1.5]}\n',
            "also in [grid]",
        ),
        ('[set]\n"moves.tf" = 1.2\n[grid]\n"moves.tf" = [1.0, 1.5]\n', "grid.moves.tf: also in [set]"),
    ],
)
def test_a_sweep_that_means_two_things_or_is_too_big_is_refused(tmp_path, body, message):
    spec = tmp_path / "s.toml"
    spec.write_text('scenario = "paper-tf2"\n' + body)
    t0 = time.monotonic()
    r = hil("sweep", str(spec), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert_refused(r, message)
    assert time.monotonic() - t0 < 30 and not (tmp_path / "out").exists()


def test_resume_of_an_edited_sweep_is_refused(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('scenario = "paper-tf2"\n[grid]\n"moves.tf" = [0.8, 1.0]\n')
    out = tmp_path / "out"
    assert hil("sweep", str(spec), "--out", str(out), cwd=tmp_path).returncode == 0
    spec.write_text('scenario = "paper-tf2"\n[grid]\n"moves.tf" = [0.85, 1.0]\n')
    r = hil("sweep", str(spec), "--out", str(out), "--resume", cwd=tmp_path)
    assert_refused(r, "this one changed since (digest")
    assert_refused(hil("sweep", str(spec), "--resume", cwd=tmp_path), "--resume: give the sweep folder")


def test_workers_are_capped_at_the_points_and_cores_and_said_so(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('scenario = "paper-tf2"\n[grid]\n"moves.tf" = [0.8, 1.0, 1.2]\n')
    r = hil("sweep", str(spec), "--workers", "10000", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "--workers 10000 capped at" in r.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert 1 <= summary["workers"] <= 3


def test_a_scheduler_that_is_not_dask_is_one_line_within_seconds(tmp_path):
    import http.server
    import threading

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        t0 = time.monotonic()
        r = hil(
            "sweep", "feasibility-map", "--scheduler", f"tcp://127.0.0.1:{server.server_port}", cwd=tmp_path
        )
        assert_refused(r, "not a Dask scheduler")
        assert time.monotonic() - t0 < 40
    finally:
        server.shutdown()


@pytest.fixture(scope="module")
def a_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    r = hil("run", "paper-tf2", "--out", str(out), cwd=out.parent)
    assert r.returncode == 0, r.stderr
    return out


def test_no_output_file_is_replaced_without_force(tmp_path, a_run):
    existing = tmp_path / "mine.png"
    existing.write_bytes(b"a user's own file")
    other = tmp_path / "other.rrd"
    other.write_bytes(b"not a recording")
    for args, option in (
        (("run", "paper-tf2", "--rrd", str(other)), "--rrd"),
        (("dbc", "--out", str(existing)), "--out"),
        (("plot", str(a_run), "--out", str(existing)), "--out"),
        (("compare", str(a_run), str(a_run), "--plot", str(existing)), "--plot"),
    ):
        assert_refused(hil(*args, cwd=tmp_path), f"{option} ")
        assert_refused(hil(*args, "--force", cwd=tmp_path), "not a file hil wrote")
    assert existing.read_bytes() == b"a user's own file" and other.read_bytes() == b"not a recording"
    # Another run's recording is never replaced, with --force or without.
    r = hil("run", "paper-tf2", "--rrd", str(a_run / "run.rrd"), "--force", cwd=tmp_path)
    assert_refused(r, "belongs to the run folder")


def test_force_replaces_a_figure_hil_wrote(tmp_path, a_run):
    figure = tmp_path / "plot.pdf"
    assert hil("plot", str(a_run), "--out", str(figure), cwd=tmp_path).returncode == 0
    first = figure.stat().st_mtime_ns
    assert_refused(hil("plot", str(a_run), "--out", str(figure), cwd=tmp_path), "already exists")
    assert hil("plot", str(a_run), "--out", str(figure), "--force", cwd=tmp_path).returncode == 0
    assert figure.stat().st_mtime_ns > first


def test_a_viewer_that_is_not_there_is_refused_before_any_folder(tmp_path):
    r = hil("run", "paper-tf2", "--connect", "rerun+http://127.0.0.1:1/proxy", "--out", "run", cwd=tmp_path)
    assert_refused(r, "no viewer answers at 127.0.0.1:1")
    assert not (tmp_path / "run").exists()


def test_identification_uses_only_the_data_before_a_fault(tmp_path):
    """A fit over a run that braked used to give M = 0.036 (truth 0.25) and ke 1.7e-12 +- 84,
    and wrote them into a bench fragment."""
    run = tmp_path / "run"
    # (it passes: the fault is expected)
    hil("run", "fault-sensor-dropout", "--no-record", "--out", str(run), cwd=tmp_path)
    assert (run / "metrics.json").is_file()
    out = tmp_path / "id"
    r = hil("identify", str(run), "--out", str(out), cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "used up to 1 s only: the run injected sensor-dropout" in r.stdout
    report = json.loads((out / "identified.json").read_text())
    values, std = report["parameters"], report["std"]
    assert values["M"] == pytest.approx(0.25, rel=0.1)
    fragment = tomllib.loads((out / "bench-fragment.toml").read_text())["plant"]
    assert fragment and all(std[k] < abs(v) for k, v in fragment.items())
    assert set(values) - set(fragment) == {k for k in values if not std[k] < abs(values[k])}


def test_too_little_fault_free_data_is_refused(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("duration = 1.0\n" + MOVE + '[[faults]]\nkind = "sensor-dropout"\nt = 0.2\n')
    run = tmp_path / "run"
    hil("run", str(path), "--no-record", "--out", str(run), cwd=tmp_path)
    assert_refused(hil("identify", str(run), cwd=tmp_path), "a fit needs 0.5 s of fault-free data")


def test_a_drive_fault_is_named_in_words(tmp_path):
    out = tmp_path / "run"
    hil("run", "fault-clutch-release", "--no-record", "--out", str(out), cwd=tmp_path)
    causes = [e["cause"] for e in json.loads((out / "metrics.json").read_text())["safety"]["events"]]
    assert causes and all("<Fault" not in c for c in causes)
    assert any(c == "the drive reports overcurrent" for c in causes), causes


# The property: at and beyond every bound of the schema, one of two outcomes.


def _bounded_keys() -> list[tuple[str, str, float | None, float | None, bool]]:
    """``(table, key, low, high, integer)`` of every bounded number of the bench tables."""
    from drivers.can_protocol import CanConfig
    from drivers.plant import Limits, PlantParams
    from drivers.simulated import SensorConfig
    from hil.config.schema import ControllerConfig, LoopConfig, SafetyConfig

    found = []
    for table, cls in (
        ("plant", PlantParams),
        ("limits", Limits),
        ("sensor", SensorConfig),
        ("loop", LoopConfig),
        ("controller", ControllerConfig),
        ("safety", SafetyConfig),
        ("can", CanConfig),
    ):
        for key, hint in typing.get_type_hints(cls, include_extras=True).items():
            low = high = None
            for arg in typing.get_args(hint)[1:]:
                for m in getattr(arg, "metadata", []):
                    if isinstance(m, annotated_types.Gt | annotated_types.Ge):
                        low = float(m.gt if isinstance(m, annotated_types.Gt) else m.ge)
                    if isinstance(m, annotated_types.Le):
                        high = float(m.le)
            base = typing.get_args(hint)[0] if typing.get_args(hint) else hint
            if low is not None or high is not None:
                found.append((table, key, low, high, base is int))
    return found


BOUNDED = _bounded_keys()


def _near(bound: float, integer: bool) -> st.SearchStrategy[float]:
    step = max(abs(bound), 1.0) * 1e-6
    values = [bound, bound - step, bound + step, bound * 10 + 1, bound / 10 - 1]
    return st.sampled_from([round(v) if integer else v for v in values])


@st.composite
def _edge(draw: st.DrawFn) -> tuple[str, str, float]:
    table, key, low, high, integer = draw(st.sampled_from(BOUNDED))
    bound = draw(st.sampled_from([b for b in (low, high) if b is not None]))
    return table, key, draw(_near(bound, integer))


def test_every_bench_table_key_has_bounds():
    keys = {(t, k) for t, k, *_ in BOUNDED}
    assert ("limits", "supply_voltage") in keys and ("sensor", "latency") in keys
    unbounded = [k for t, k, low, high, _ in BOUNDED if t in ("limits", "sensor", "safety") and high is None]
    assert unbounded == ["seed"]  # a seed has no physical bound


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(_edge(), st.sampled_from([0.03, 0.0, 0.12]), st.sampled_from([0.05, 0.3]))
def test_values_at_and_beyond_every_bound_are_refused_or_run_inside_the_stroke(tmp_path, edge, target, tf):
    """A one-line refusal and no folder, or a run whose commanded positions all lie in the stroke
    and whose files are complete."""
    from hil.bench.runner import RunOptions, run_scenario
    from hil.config import ConfigError, load_bench, load_scenario
    from hil.control import DesignError

    table, key, value = edge
    n = len(list(tmp_path.iterdir()))
    doc = tomllib.loads(BENCH)
    doc.setdefault(table, {})[key] = value
    bench_file = tmp_path / f"bench{n}.toml"
    bench_file.write_text(tomli_w.dumps(doc))
    scenario = tmp_path / f"s{n}.toml"
    scenario.write_text(
        f"duration = 0.4\ninitial_state = [0.1, 0.0, 0.0]\n[[moves]]\ntarget = {target}\ntf = {tf}\n"
    )
    out = tmp_path / f"run{n}"
    try:
        bench = load_bench(bench_file)
        parsed = load_scenario(str(scenario), bench)
        outcome = run_scenario(parsed, RunOptions(out=out, analysis=False, record=False))
    except (ConfigError, DesignError) as exc:  # (the CLI's one line and exit status 2)
        assert "\n" not in str(exc) and str(exc)
        assert not out.exists()
        return
    lim = parsed.bench.limits
    tr = read_trace_csv(out / "trace.csv")
    targets = [t for t in tr["target"] if not math.isnan(t)]
    assert all(lim.stroke_min < t < lim.stroke_max for t in targets)
    assert len(tr["t"]) == outcome.metrics["loop"]["steps"] + 1 and tr["u"][-1] == 0.0
    assert (out / "metrics.json").is_file()


def _catches_sigint(pid: int) -> bool:
    """Whether process ``pid`` has a handler of its own for SIGINT (Linux's /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
    return False


@pytest.mark.parametrize("inherited", ["ignored", "blocked"])
def test_ctrl_c_is_the_stop_request_whatever_the_parent_left_it_as(tmp_path, inherited):
    """A process inherits ignored and blocked signals: ``hil`` started in the background of a
    script has SIGINT ignored, and Python then ignores Ctrl-C. The run took SIGINT, but a Ctrl-C
    before it (the imports, the bench, a sweep's points) was lost and the command ran to its end
    (seen: ``hil sweep`` under a test runner started with ``&``)."""

    def leave_sigint() -> None:
        if inherited == "ignored":
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        else:
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})

    env = {**HIL_ENV, "HIL_CACHE_DIR": ""}  # (uncached, the run takes seconds)
    proc = hil_process("run", "paper-tf2", "--out", "r", cwd=tmp_path, env=env, preexec_fn=leave_sigint)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and proc.poll() is None and not _catches_sigint(proc.pid):
        time.sleep(0.005)
    time.sleep(0.2)  # (into the imports of the CLI)
    assert proc.poll() is None, "the run ended before the signal: nothing was tested"
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=STOP_GRACE_S + 30)
    assert proc.returncode in (1, 130) and "Traceback" not in stderr, (proc.returncode, stderr)
    assert len(stderr.strip().splitlines()) == 1, stderr


#: A module whose import takes 0.6 s of Python (as scipy's do on a loaded machine).
SLOW_MODULE = """
import time
start = time.monotonic()
while time.monotonic() - start < 0.6:
    pass
COMPLETE = True
"""
#: Imports SLOW_MODULE in the phase of a run in which a signal raises, and says where it raised.
IMPORTER = """
import os, signal, sys, threading, time
from hil.bench.signals import StopRunError, stop_on_signals
threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()
with stop_on_signals():
    try:
        import slow_module
        time.sleep(5)
        print("not stopped")
    except StopRunError:
        module = sys.modules.get("slow_module")
        print("stopped after the import" if getattr(module, "COMPLETE", False) else "stopped inside it")
"""


def test_a_signal_that_raises_waits_until_an_import_is_over(tmp_path):
    """A stop raised inside an import breaks the library being imported half-way (seen: a
    ``NameError`` traceback out of ``scipy.ndimage`` when a Ctrl-C hit the analysis's lazy
    imports), or is taken for a missing optional dependency and lost. It is raised once the
    import is over, a few milliseconds later."""
    (tmp_path / "slow_module.py").write_text(SLOW_MODULE)
    r = subprocess.run(
        [HIL[0], "-c", IMPORTER], cwd=tmp_path, capture_output=True, text=True, timeout=60,
        env={**HIL_ENV, "PYTHONPATH": str(tmp_path)},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "stopped after the import", r.stdout + r.stderr


class _SignalsAtClose:
    """A trace sink that sends this process SIGTERM as the run's outputs are finished."""

    def tasks(self, rows):
        return []

    def close(self):
        os.kill(os.getpid(), signal.SIGTERM)


@pytest.mark.parametrize("loop", ["protocol", "compiled"])
def test_a_signal_while_the_outputs_are_finished_stops_the_analysis(tmp_path, loop):
    """The signal waits for the outputs to be complete (none is cut short), then it is the stop
    request it was: the analysis is not started and the run does not pass."""
    from hil.bench.compiled_path import CompiledLoop
    from hil.bench.runner import RunOptions, run_scenario
    from hil.config import load_bench, load_scenario

    scenario = load_scenario("paper-tf2", load_bench(None))
    options = RunOptions(loop=loop, record=False, out=tmp_path / "run")
    outcome = run_scenario(scenario, options, extra_sinks=[_SignalsAtClose()], compiled=CompiledLoop())
    metrics = outcome.metrics
    assert metrics["loop"]["path"] == loop
    assert metrics["analysis"].startswith("stopped by SIGTERM") and metrics["passed"] is False
    rows = len((tmp_path / "run" / "trace.csv").read_text().splitlines()) - 1
    assert rows == metrics["loop"]["steps"] + 1  # every period and the safe stop's row


class _SignalsWhenHashed:
    """A value that sends this process SIGINT when hashed: pydantic-core hashes a literal's
    values in its own (Rust) code as it builds the literal's serializer."""

    def __hash__(self) -> int:
        os.kill(os.getpid(), signal.SIGINT)  # (a Ctrl-C in the middle of the build)
        return 0


class _Signalling(float):
    """A float whose schema is a literal of :class:`_SignalsWhenHashed`."""

    @classmethod
    def __get_pydantic_core_schema__(cls, source: typing.Any, handler: typing.Any) -> typing.Any:
        from pydantic_core import core_schema

        return core_schema.literal_schema([_SignalsWhenHashed()])


@dataclasses.dataclass
class _SignallingTable:
    value: _Signalling


def test_a_ctrl_c_while_pydantic_builds_a_schema_is_the_stop_not_its_schema_error():
    """pydantic-core swallows an exception raised inside its own callbacks (here: the hash of
    a literal's value, as the schema is built); hil's handler keeps the Ctrl-C until the
    configuration's parsing is over, and then it is the stop. Another thread is running, as in
    a sweep whose pool starts while the sweep is read: a process-directed signal may reach it."""
    from hil.bench.signals import interrupt
    from hil.config.toml import validate

    done = threading.Event()
    other = threading.Thread(target=done.wait, daemon=True)
    other.start()
    previous = signal.signal(signal.SIGINT, interrupt)
    try:
        with pytest.raises(KeyboardInterrupt):
            validate(_SignallingTable, {"value": 1.0}, "x.toml")  # (not a ConfigError)
    finally:
        signal.signal(signal.SIGINT, previous)
        done.set()
