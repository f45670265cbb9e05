"""Rerun recordings are written and read back: every signal of trace.csv, sample for sample."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import hil_then, one_line_exit_2, run_hil

from hil.cli import main
from hil.data.recording import ENTITIES, read_rrd
from hil.data.trace import read_trace_csv


def test_recording_holds_every_trace_signal(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["run", "paper-tf2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    trace = read_trace_csv(out / "trace.csv")
    series = read_rrd(out / "run.rrd")
    trace_entities = {e: c for e, c in ENTITIES.items() if c in trace}
    assert set(trace_entities.values()) == set(trace) - {"t", "wall_time"}  # both are timelines
    for entity, column in trace_entities.items():
        t, values = series[entity]
        keep = ~np.isnan(trace[column])
        np.testing.assert_allclose(t, trace["t"][keep], atol=1e-9, err_msg=entity)
        np.testing.assert_array_equal(values, trace[column][keep], err_msg=entity)
    # Loop timing is recorded too (not part of trace.csv).
    assert len(series["/loop/jitter_us"][0]) == len(trace["t"]) - 1


def test_rrd_option_and_view_rejects_a_non_recording(tmp_path):
    rrd = tmp_path / "elsewhere.rrd"
    result = CliRunner().invoke(
        main, ["run", "paper-open-loop", "--out", str(tmp_path / "r"), "--rrd", str(rrd)]
    )
    assert result.exit_code == 0, result.output
    assert "/control/u" in read_rrd(rrd)
    bogus = tmp_path / "bogus.rrd"
    bogus.write_bytes(b"not a recording")
    result = CliRunner().invoke(main, ["view", str(bogus)])
    assert result.exit_code == 2 and "not a readable rerun recording" in result.output
    result = CliRunner().invoke(main, ["view", str(tmp_path / "missing.rrd")])
    assert result.exit_code == 2 and "no such file" in result.output


#: Statements for :func:`helpers.hil_then`: every process the command starts, by its arguments.
WATCH_STARTS = (
    "started = []\n"
    "sys.addaudithook(lambda event, args: event == 'subprocess.Popen' and started.append(list(args[1])))"
)


@pytest.mark.parametrize("record", [True, False])
def test_a_run_with_no_record_writes_no_recording_and_starts_no_recording_process(
    tmp_path, record, monkeypatch
):
    """``--no-record``: the run's trace and metrics, no run.rrd, and no recording process
    (prestarted by ``hil run`` before its own imports, about 0.4 s of CPU a run). Beside it, the
    same run with the recording starts one (what the audit hook sees is what a run starts).
    ``hil view`` of the folder opens its run.rrd, or says that there is none."""
    out = tmp_path / "run"
    args = ["run", "paper-tf2", "--out", str(out), *([] if record else ["--no-record"])]
    done, said = hil_then(args, "json.dumps(started)", tmp_path, before=WATCH_STARTS)
    assert done.returncode == 0, done.stderr
    recorders = [a for a in json.loads(said) if "hil.data.recorder" in a]
    assert len(recorders) == record and (out / "run.rrd").exists() == record
    metrics = json.loads((out / "metrics.json").read_text())
    assert (metrics["recording"] is not None) == record and metrics["passed"]
    assert len(read_trace_csv(out / "trace.csv")["t"]) == 3001
    for variable in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(variable, raising=False)
    viewed = CliRunner().invoke(main, ["view", str(out)])
    said = f"{out / 'run.rrd'}: no display" if record else f"{out}: no run.rrd in this folder"
    assert viewed.exit_code == 2 and viewed.output.startswith(f"error: {said}"), viewed.output


@pytest.mark.parametrize("option", [["--rrd", "x.rrd"], ["--connect", "rerun+http://127.0.0.1:9/proxy"]])
def test_no_record_with_an_option_that_records_is_one_line_and_exit_2(tmp_path, option):
    r = run_hil("run", "paper-tf2", "--no-record", *option, cwd=tmp_path)
    one_line_exit_2(r, f"--no-record: {option[0]} would record the run")
    assert not (tmp_path / "runs").exists() and not (tmp_path / "x.rrd").exists()


def _own_address() -> str | None:
    """This machine's address on its first non-loopback interface (None if it has none)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))  # no packet is sent: this only picks a route
        except OSError:
            return None
        address = s.getsockname()[0]
    return None if address.startswith("127.") else address


def test_view_without_a_display_says_so_and_spawn_refuses_before_running(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "r"
    result = CliRunner().invoke(main, ["run", "paper-open-loop", "--out", str(out)])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, ["view", str(out / "run.rrd")])
    assert result.exit_code == 2 and "no display" in result.output and "--web" in result.output
    result = CliRunner().invoke(main, ["run", "paper-open-loop", "--spawn", "--out", str(tmp_path / "s")])
    assert result.exit_code == 2 and "--spawn: no display" in result.output
    assert not (tmp_path / "s").exists()  # refused at the edge, before any run


@pytest.mark.parametrize("taken_by", ["the process", "a library thread"])
def test_view_web_serves_the_recording_on_loopback_only(tmp_path, taken_by):
    """``hil view --web`` in its own process: the web viewer answers on 127.0.0.1, not on the
    machine's other address, and SIGTERM ends it with its viewer, whichever of its threads the
    kernel hands the signal to. Taken by one of rerun's tokio threads, it used to leave the
    main thread in its one blocking read of the viewer's stderr, the handler never run (lost
    once in CI; here sent to such a thread on purpose)."""
    import signal
    import socket
    import time
    import urllib.request

    from helpers import HIL_ENV, hil_process, signal_through_another_thread

    from hil.bench.rig import free_port, wait_for_port
    from hil.net import listens

    out = tmp_path / "r"
    assert CliRunner().invoke(main, ["run", "paper-open-loop", "--out", str(out)]).exit_code == 0
    http, grpc = free_port(), free_port()
    env = {k: v for k, v in HIL_ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = hil_process(
        "view", str(out / "run.rrd"), "--web", "--port", str(http), "--grpc-port", str(grpc), env=env
    )
    try:
        wait_for_port(http, timeout=30)
        wait_for_port(grpc, timeout=30)
        page = urllib.request.urlopen(f"http://127.0.0.1:{http}/", timeout=10).read().decode()
        assert "rerun" in page.lower()
        other = _own_address()
        if other is not None:
            for port in (http, grpc):
                with socket.socket() as s:
                    s.settimeout(2)
                    assert s.connect_ex((other, port)) != 0, f"port {port} answers on {other}"
    finally:
        if taken_by == "the process":
            proc.send_signal(signal.SIGTERM)
        else:
            signal_through_another_thread(proc.pid, signal.SIGTERM)
        # hil view's own stop may take 10 s for SIGTERM and 10 s more for SIGKILL of the
        # viewer's group (hil.bench.rig.stop_process_group): wait beyond both.
        try:
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            # (seen once in CI, not since: say who was left, and leave nothing behind)
            state = "still ran" if proc.poll() is None else f"had ended ({proc.returncode})"
            left = _processes_with(f"--web-viewer-port\0{http}\0")
            for pid in [proc.pid, *left]:
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
            proc.communicate()
            raise AssertionError(f"hil view {state} 60 s after SIGTERM; its viewer's: {left}") from None
    assert proc.returncode == 0, stderr
    assert f"http://127.0.0.1:{http}/" in stdout
    deadline = time.monotonic() + 10
    while listens(http) and time.monotonic() < deadline:  # the viewer went with it
        time.sleep(0.1)
    assert not listens(http), "the web viewer still listens after hil view ended"


def _processes_with(argument: str) -> dict[int, str]:
    """The processes whose command line holds ``argument`` (NUL-separated): PID -> state and
    command."""
    found = {}
    for entry in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError):
            command = (entry / "cmdline").read_bytes().decode(errors="replace")
            if argument in command:
                state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
                found[int(entry.name)] = f"{state} {command.replace(chr(0), ' ')[:120]}"
    return found


def test_recording_backlog_is_bounded_when_the_loop_has_no_slack(tmp_path):
    """With never any slack, writing still keeps up to within the backlog bound, and every row
    reaches the file in the end."""
    from hil.data.trace import COLUMNS, CsvSink, TraceBuffer

    trace = TraceBuffer(chunk_rows=50)
    trace.sinks.append(CsvSink(tmp_path / "trace.csv", rows_per_task=25))
    backlog = []
    for k in range(1000):
        if trace.append((k * 1e-3,) + (0.0,) * (len(COLUMNS) - 1)):
            trace.flush()
        trace.drain(lambda: 0.0)  # no slack, ever
        backlog.append(len(trace._pending))
    assert max(backlog) <= trace.max_backlog_chunks * 2 + 2  # 2 tasks a chunk
    assert trace.forced_tasks > 0
    trace.close()
    assert len(read_trace_csv(tmp_path / "trace.csv")["t"]) == 1000
