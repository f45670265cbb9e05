"""The recording process (hil.data.recorder): what the run sends is in the file, read back by
rerun's own reader; a failed or killed recorder is one line and no hang; a run that dies
leaves its recording complete up to what it sent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from hil.data.recorder import Recorder, RecordingError
from hil.data.recording import ENTITIES, read_events, read_rrd
from hil.data.trace import COLUMNS, INDEX


def chunk(start: int, rows: int) -> np.ndarray:
    table = np.full((rows, len(COLUMNS)), np.nan)
    table[:, INDEX["t"]] = (start + np.arange(rows)) * 1e-3
    table[:, INDEX["wall_time"]] = 1.8e9 + table[:, INDEX["t"]]
    for n, column in enumerate(ENTITIES.values()):
        table[:, INDEX[column]] = np.sin(np.arange(rows) * 0.01 + n)
    return table


def read(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (rerun's note on a file without a footer)
        return read_rrd(path), read_events(path)


def test_what_is_sent_is_what_rerun_reads_back(tmp_path):
    rrd = tmp_path / "run.rrd"
    rec = Recorder("test", rrd)
    parts = [chunk(0, 1000), chunk(1000, 1000), chunk(2000, 1)]
    for rows in parts:
        for task in rec.tasks(rows):
            task()
    rec.close()  # (the trace's end: the stream stays open)
    rec.series("/optimal/x", np.array([0.0, 1.0]), np.array([0.1, 0.2]))
    rec.events([(0.5, "ERROR", "overcurrent: 16 A -> brake", 0.01), (2.0, "INFO", "end: completed", 0.02)])
    rec.finish()
    series, events = read(rrd)
    table = np.vstack(parts)
    for entity, column in ENTITIES.items():
        t, values = series[entity]
        np.testing.assert_allclose(t, table[:, INDEX["t"]], rtol=0, atol=1e-9)  # (rerun: integer ns)
        np.testing.assert_array_equal(values, table[:, INDEX[column]])
    np.testing.assert_array_equal(series["/optimal/x"][1], [0.1, 0.2])
    assert [e[2] for e in events] == ["overcurrent: 16 A -> brake", "end: completed"]
    rec.finish()  # (again: nothing)
    # The layout's views, each with its entities (the recording process runs without pandas,
    # which pyarrow reaches for while rerun encodes them).
    views = blueprint_views(rrd)
    assert views["position (m)"] == [
        "/plant/x",
        "/measured/x",
        "/estimate/x",
        "/target/x",
        "/optimal/x",
        "/events/markers",
    ]
    assert views["current (A)"] == ["/plant/i", "/measured/i", "/estimate/i"]
    assert set(views) == {
        "position (m)",
        "speed (m/s)",
        "current (A)",
        "voltage (V)",
        "loop timing (us)",
        "events",
    }


def blueprint_views(rrd: Path) -> dict[str, list[str]]:
    """The recording's blueprint, by rerun's reader: each view's name and its queries."""
    import rerun

    reader = rerun.chunk.RrdReader(str(rrd))
    (store,) = reader.blueprints()
    names: dict[str, str] = {}
    queries: dict[str, list[str]] = {}
    for part in reader.stream(store=store):
        batch = part.to_record_batch()
        view = part.entity_path.rstrip("/").split("/")[-1]
        if "ViewBlueprint:display_name" in batch.schema.names:
            names[view] = batch.column("ViewBlueprint:display_name").to_pylist()[-1][0]
        if "ViewContents:query" in batch.schema.names:
            queries[part.entity_path.rstrip("/").split("/")[-2]] = batch.column(
                "ViewContents:query"
            ).to_pylist()[-1]
    return {name: queries.get(view, []) for view, name in names.items()}


def record(rrd: Path, name: str, start: int, rows: int, events: bool = True) -> int:
    """One recording of ``rows`` rows from row ``start``: the pid of its recording process."""
    rec = Recorder(name, rrd)
    for task in rec.tasks(chunk(start, rows)):
        task()
    if events:
        rec.events([(start * 1e-3, "INFO", f"end of {name}", 0.0)])
    rec.finish(timeout=60)
    return rec._proc.pid


def test_recordings_one_after_another_share_their_process_and_keep_their_own_rows(tmp_path):
    """A process that records many runs (a suite, a test session) started a recording process
    for each, and each imported rerun again (0.3-0.4 s of CPU): now the next recording uses
    the process of the one before, and each file holds its own rows and events only. A
    recording that failed ends its process; the next starts another."""
    files = [tmp_path / f"run{n}.rrd" for n in range(3)]
    pids = [record(files[0], "first", 0, 300), record(files[1], "second", 1000, 200, events=False)]
    with pytest.raises(RecordingError):
        record(tmp_path / "no such folder" / "run.rrd", "failed", 0, 10)
    pids.append(record(files[2], "third", 5000, 100))
    assert pids[0] == pids[1] != pids[2]
    assert not alive(pids[0])  # (the failed recording's process, which it ended)
    recorded = [(0, 300, "first"), (1000, 200, None), (5000, 100, "third")]
    for rrd, (start, rows, named) in zip(files, recorded, strict=True):
        series, events = read(rrd)
        np.testing.assert_allclose(series["/control/u"][0], chunk(start, rows)[:, INDEX["t"]], atol=1e-9)
        assert [e[2] for e in events] == ([f"end of {named}"] if named else [])


def test_an_idle_recording_process_ends_with_its_run_process(tmp_path):
    """The recording process a run's process leaves waiting ends when that process does, at
    once, and without a warning of a subprocess still running."""
    script = f"""
import sys
from pathlib import Path
sys.path.insert(0, {os.path.dirname(__file__)!r})
from test_recorder import record
print(record(Path({str(tmp_path / "run.rrd")!r}), "idle", 0, 10), flush=True)
"""
    run = subprocess.run(
        [sys.executable, "-P", "-X", "dev", "-c", script], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0 and "Warning" not in run.stderr, run.stderr
    pid = int(run.stdout.split()[0])
    deadline = time.monotonic() + 10
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not alive(pid)


def test_a_recorder_that_cannot_write_is_one_line(tmp_path):
    rec = Recorder("test", tmp_path / "no such folder" / "run.rrd")
    for task in rec.tasks(chunk(0, 10)):
        task()
    with pytest.raises(RecordingError) as caught:
        rec.finish(timeout=60)
    assert len(str(caught.value).splitlines()) == 1


def test_a_killed_recorder_is_an_error_not_a_hang(tmp_path):
    rec = Recorder("test", tmp_path / "run.rrd")
    os.kill(rec._proc.pid, signal.SIGKILL)
    rec._proc.wait(10)
    for n in range(50):  # more than a pipe holds: the writer meets the broken pipe
        for task in rec.tasks(chunk(n * 1000, 1000)):
            task()
    t0 = time.monotonic()
    with pytest.raises(RecordingError):
        rec.finish(timeout=60)
    assert time.monotonic() - t0 < 30


def alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie nobody reaps has ended)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_ctrl_c_to_the_run_does_not_cut_its_recording_short(tmp_path):
    """Ctrl-C reaches every process of the terminal's group: the run's process dies of it here
    just after it sent its rows; the recorder, in a session of its own, writes them all."""
    rrd = tmp_path / "run.rrd"
    script = f"""
import os, signal, sys
from pathlib import Path
sys.path.insert(0, {os.path.dirname(__file__)!r})
from test_recorder import chunk
from hil.data.recorder import Recorder
rec = Recorder("interrupted", Path({str(rrd)!r}))
for n in range(3):
    for task in rec.tasks(chunk(n * 1000, 1000)):
        task()
rec._queue.put(None)
rec._writer.join()  # (all of it in the pipe)
print(rec._proc.pid, flush=True)
signal.signal(signal.SIGINT, signal.SIG_DFL)
os.killpg(os.getpgid(0), signal.SIGINT)
"""
    run = subprocess.run(
        [sys.executable, "-P", "-c", script],
        capture_output=True,
        text=True,
        timeout=60,
        start_new_session=True,
    )
    assert run.returncode == -signal.SIGINT, run.stderr
    pid = int(run.stdout.split()[0])
    deadline = time.monotonic() + 60
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(pid), "the recorder did not end after its run's process"
    series, _ = read(rrd)
    assert len(series["/plant/x"][0]) == 3000


def test_a_recorder_whose_run_ends_before_recording_ends_at_once(tmp_path):
    """A run that records nothing (bad input: it ends before its recording opens) does not
    leave its recording process importing rerun: it ends when its input does. Here rerun's
    import would take 60 s."""
    fake = tmp_path / "slow" / "rerun"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("import time\ntime.sleep(60)\n")
    env = {**os.environ, "PYTHONPATH": str(fake.parent)}
    proc = subprocess.Popen([sys.executable, "-m", "hil.data.recorder"], stdin=subprocess.PIPE, env=env)
    try:
        time.sleep(0.5)  # (well into its imports)
        assert proc.stdin is not None
        proc.stdin.close()
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()


@pytest.mark.realtime
@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads the recording process's /proc maps")
def test_a_real_time_run_starts_its_loop_once_the_recording_process_has_rerun(tmp_path, monkeypatch):
    """Beside the loop's first periods, the recording process's start-up (rerun's import and the
    recording's layout, 0.3-0.5 s and 0.25 s of CPU) made 2-23 ms stalls: most real-time runs
    overran at their first chunk. When the drive opens, rerun is loaded in that process and
    the recording is open, its layout in the file."""
    import dataclasses

    from drivers.simulated import SimulatedDrive
    from hil.bench.runner import RunOptions, run_scenario
    from hil.config import load_bench, load_scenario
    from hil.data import recorder

    started: list[subprocess.Popen[bytes]] = []
    take, open_drive = recorder._take, SimulatedDrive.open

    def starting():
        process = take()
        started.append(process.proc)
        return process

    loaded: list[tuple[bool, bool]] = []
    rrd = tmp_path / "run.rrd"

    def opening(self):
        maps = Path(f"/proc/{started[-1].pid}/maps").read_text()
        # (rerun in the process, and the recording open: its layout already in the file)
        loaded.append(("rerun_bindings" in maps, rrd.exists() and rrd.stat().st_size > 0))
        open_drive(self)

    monkeypatch.setattr(recorder, "_IDLE", [])  # (a process of its own, starting now)
    monkeypatch.setattr(recorder, "_take", starting)
    monkeypatch.setattr(SimulatedDrive, "open", opening)
    scenario = dataclasses.replace(load_scenario("paper-tf2", load_bench()), duration=0.3)
    options = RunOptions(realtime=True, out=tmp_path, record=True, analysis=False)
    m = run_scenario(scenario, options).metrics
    for process in recorder._IDLE:
        process.end(timeout=10)
    assert loaded == [(True, True)]
    series, _ = read(rrd)
    assert len(series["/control/u"][0]) == m["loop"]["steps"] + 1  # (the warm-up is not in it)
