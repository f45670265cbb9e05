"""Inputs a user can get wrong and outputs a user relies on: each row of the bad-input table of
issue 10 (one line, exit 2, nothing started or damaged), run folders that say what made them,
recordings that show why a run stopped, plots and comparisons without a viewer."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers import CI_BENCH, HIL, HIL_ENV, ROOT, hil_process, passed_in_real_time

from hil.data.recording import read_events, read_rrd
from hil.data.trace import TRACE_COLUMNS, read_trace_csv

SCENARIO = (ROOT / "scenarios" / "paper-tf3.toml").read_text()


def hil(*args: str, cwd: Path, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*HIL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=HIL_ENV, **kwargs
    )


def one_line_exit_2(r: subprocess.CompletedProcess, message: str) -> None:
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def scenario_with(tmp_path: Path, old: str, new: str) -> Path:
    assert old in SCENARIO
    path = tmp_path / "s.toml"
    path.write_text(SCENARIO.replace(old, new, 1))
    return path


# -- the bad-input table ----------------------------------------------------------------------


def test_out_is_never_overwritten_without_force(tmp_path):
    out = tmp_path / "run"
    assert hil("run", "paper-tf2", "--no-record", "--out", str(out), cwd=tmp_path).returncode == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    one_line_exit_2(hil("run", "paper-tf3", "--out", str(out), cwd=tmp_path), "already exists")
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before  # untouched
    r = hil("run", "paper-tf3", "--no-record", "--out", str(out), "--force", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "metrics.json").read_text())["scenario"] == "paper-tf3"


def test_force_never_deletes_a_folder_that_is_not_ours(tmp_path):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("keep me")
    one_line_exit_2(
        hil("run", "paper-tf2", "--out", str(mine), "--force", cwd=tmp_path), "not an output folder"
    )
    assert (mine / "chapter1.tex").read_text() == "keep me"


def test_default_folders_get_a_suffix(tmp_path):
    for _ in range(2):
        assert hil("run", "paper-tf2", cwd=tmp_path).returncode == 0
    assert len(list((tmp_path / "runs").iterdir())) == 2


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("duration = 4.0", "duration = 1e12", "more than 2,000,000 (longer operation: hil soak)"),
        ("t = 0.0\ntarget = 0.0", "t = 10.0\ntarget = 0.0", "ends at 13 s, after the scenario"),
    ],
)
def test_scenario_timing_that_cannot_run(tmp_path, old, new, message):
    one_line_exit_2(hil("run", str(scenario_with(tmp_path, old, new)), cwd=tmp_path), message)
    assert not (tmp_path / "runs").exists()


def test_a_huge_rate_is_refused_before_any_allocation(tmp_path):
    bench = tmp_path / "b.toml"
    bench.write_text((ROOT / "bench.toml").read_text().replace("rate_hz = 1000.0", "rate_hz = 1e9"))
    one_line_exit_2(
        hil("run", "paper-tf3", "--bench", str(bench), cwd=tmp_path), "loop.rate_hz: must be at most"
    )


def test_a_bad_viewer_url_is_refused_before_anything_starts(tmp_path):
    one_line_exit_2(
        hil("run", "paper-tf3", "--connect", "notaurl", "--out", "r", cwd=tmp_path), "not a viewer URL"
    )
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "bus", ["remote:ws://127.0.0.1:1/", "socketcan:vcan0", "kvaser:0", "pcan:PCAN_USBBUS1"]
)
def test_a_bus_that_cannot_open_is_bad_input(tmp_path, bus):
    one_line_exit_2(
        hil("run", "paper-tf3", "--drive", "can", "--bus", bus, "--out", "r", cwd=tmp_path), "--bus"
    )
    assert not (tmp_path / "r").exists()


def test_a_drive_that_never_answers_leaves_nothing(tmp_path, remote_bus):
    """The bus opens but no drive is on it: one line, exit 2, no run folder."""
    r = hil("run", "paper-tf3", "--drive", "can", "--bus", remote_bus, "--out", "r", cwd=tmp_path)
    one_line_exit_2(r, "no valid status from the drive")
    assert "the bus was silent" in r.stderr
    assert not (tmp_path / "r").exists()


def test_a_missing_scenario_file_says_so(tmp_path):
    one_line_exit_2(hil("run", "./missing.toml", cwd=tmp_path), "./missing.toml: no such file")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["soak", "--hours", "-1"], "must be more than 0"),
        (["soak", "--hours", "nan"], "is not a finite number"),
        (["emulate", "--duration", "-1"], "must be more than 0"),
        (["emulate", "--duration", "nan"], "is not a finite number"),
        (["view", "x.rrd", "--port", "-5"], "is not in the range"),
        (["perf", "--seconds", "0"], "must be more than 0"),
    ],
)
def test_bad_numbers_on_the_command_line(tmp_path, args, message):
    r = hil(*args, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[criteria]\nfinal_eror_max = 0.001\n",
            "criteria.final_eror_max: unknown key; did you mean 'final_error_max'?",
        ),
        ("[criteria]\nqqq = 1\n", "known: final_error_max, peak_current_max"),
        ("[plantt]\nM = 1.0\n", "plantt: unknown table or key; did you mean 'plant'?"),
        ("[qqq]\nM = 1.0\n", "known: description, duration"),
    ],
)
def test_misspelt_keys_name_what_is_known(tmp_path, text, message):
    path = tmp_path / "s.toml"
    path.write_text("duration = 3.0\n[[moves]]\ntarget = 0.05\ntf = 2.0\n" + text)
    one_line_exit_2(hil("run", str(path), cwd=tmp_path), message)


def _limit_file_size(size: int):
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))

    return apply


def test_a_full_disk_mid_run_leaves_whole_rows_and_one_line(tmp_path):
    """Files stop growing at 100 kB (as a full filesystem stops them): trace.csv keeps whole
    rows, metrics.json is written whole and says so, the run does not pass."""
    out = tmp_path / "run"
    r = hil("run", "paper-tf3", "--out", str(out), cwd=tmp_path, preexec_fn=_limit_file_size(100_000))
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    text = (out / "trace.csv").read_text()
    assert text.endswith("\n") and len(text) <= 100_000
    rows = [line.split(",") for line in text.splitlines()]
    assert all(len(row) == len(TRACE_COLUMNS) for row in rows)
    m = json.loads((out / "metrics.json").read_text())
    assert any("CsvSink" in e for e in m["recorder_errors"]) and m["passed"] is False
    assert not list(out.glob("*.tmp"))


def test_a_filesystem_too_small_for_the_run_is_refused(tmp_path):
    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(small)], capture_output=True
    ).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        one_line_exit_2(
            hil("run", "paper-tf3", "--out", str(small / "run"), cwd=tmp_path), "MB free, the run writes"
        )
    finally:
        subprocess.run(["umount", str(small)], check=False)


def test_sigint_while_a_suite_sets_a_case_up_exits_1_and_leaves_no_empty_folder(tmp_path):
    """A case is complete or absent. The suite's own folder is too: the signal can come after
    its ``provenance.json`` is on disk but before the folder's start has returned, and then the
    folder goes whole (``start_folder``); seen once in CI."""
    out = tmp_path / "suite"
    proc = hil_process("suite", "paper-tf3", "paper-tf2", "--out", str(out), cwd=tmp_path)
    t0 = time.monotonic()
    while not (out / "provenance.json").exists() and time.monotonic() - t0 < 60.0:
        time.sleep(0.005)
    assert (out / "provenance.json").exists(), "the suite did not start its folder in 60 s"
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "Traceback" not in stderr, stderr
    if not out.exists():
        return  # (the folder went whole)
    assert (out / "provenance.json").is_file()
    for case in (p for p in out.iterdir() if p.is_dir()):
        assert (case / "metrics.json").is_file(), case


@pytest.mark.parametrize("delay", [0.1, 0.25, 0.4, 0.6])
def test_ctrl_c_during_start_up_is_one_line(tmp_path, delay):
    """SIGINT while Python imports the CLI, reads the bench or analyses the move (0.1 to 0.6 s in):
    a line, never a traceback."""
    # As from a terminal: SIGINT at its default (a test runner started in the background of a
    # script inherits it ignored, and a Python started so ignores Ctrl-C altogether). Without
    # the analysis cache the run takes seconds; with it, it may end before the last delay.
    for _ in range(3):
        proc = hil_process(
            "run", "paper-tf2", "--out", "r", cwd=tmp_path, env={**HIL_ENV, "HIL_CACHE_DIR": ""},
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )  # fmt: skip
        time.sleep(delay)
        assert proc.poll() is None, "the run ended before the signal: nothing was tested"
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
        # On a loaded machine the signal can land before Python has started: killed by it
        # (-2), or inside Python's own start-up, before hil's first line (its site import, or
        # the runpy that -m needs: "Could not import runpy module", seen once in CI). Not the
        # case asked.
        in_python = "init_import_site" in stderr or "Could not import runpy module" in stderr
        if proc.returncode != -signal.SIGINT and not in_python:
            break
    else:
        pytest.skip(f"the signal at {delay} s came before Python had started hil, three times")
    assert "Traceback" not in stderr, stderr
    assert proc.returncode in (1, 130), (proc.returncode, stderr)
    assert len(stderr.strip().splitlines()) <= 1, stderr


def test_sigterm_during_the_analysis_of_many_moves_ends_within_a_second(tmp_path):
    lines = ["duration = 150.0", "[limits]", "supply_voltage = 100.0"]
    for k in range(100):
        lines += ["[[moves]]", f"t = {1.5 * k}", f"target = {0.02 + 0.06 * (k % 2)}", "tf = 1.2"]
    path = tmp_path / "many.toml"
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "run"
    proc = hil_process("run", str(path), "--no-record", "--out", str(out), cwd=tmp_path)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not _loop_done(out):
        time.sleep(0.05)
    time.sleep(1.0)  # well into the analysis of 100 moves (about 10 s of it)
    assert proc.poll() is None, "the run ended before the signal: nothing was tested"
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    waited = time.monotonic() - t0
    assert proc.returncode == 1 and "Traceback" not in stderr, stderr
    assert waited < 5.0  # within a second here, with margin for a loaded machine
    m = json.loads((out / "metrics.json").read_text())
    assert "analysis interrupted" in m["end_reason"] and m["passed"] is False
    assert len(m["moves"]) == 100 and m["loop"]["steps"] == 150_000


def _loop_done(out: Path) -> bool:
    """trace.csv holds the final row (t = 150 s): the loop is over, the analysis begins."""
    trace = out / "trace.csv"
    if not trace.exists() or trace.stat().st_size < 1000:
        return False
    with trace.open("rb") as f:
        f.seek(-300, os.SEEK_END)
        last = f.read().decode(errors="replace").strip().splitlines()[-1]
    return last.startswith("150,")


# -- runs that say what made them ----------------------------------------------------------


def test_run_folder_says_what_made_it_and_reruns_from_its_resolved_inputs(tmp_path):
    (tmp_path / "bench.toml").write_text("[plant]\nM = 0.3\n")  # a stray local bench
    r = hil("run", "passing-car", "--no-record", "--out", "a", cwd=tmp_path)
    assert "./bench.toml of the current folder" in r.stderr and "./bench.toml" in r.stdout
    prov = json.loads((tmp_path / "a" / "provenance.json").read_text())
    assert prov["command"] == "hil run passing-car --no-record --out a"
    assert prov["bench"]["chosen_by"].startswith("./bench.toml") and prov["seed"] == 1
    assert prov["hil"] and "numpy" in prov
    bench = tomllib.loads((tmp_path / "a" / "bench.resolved.toml").read_text())
    assert bench["plant"]["M"] == 0.3
    (tmp_path / "bench.toml").unlink()
    resolved = ["a/scenario.resolved.toml", "--bench", "a/bench.resolved.toml"]
    r = hil("run", *resolved, "--no-record", "--out", "b", cwd=tmp_path)
    assert r.returncode in (0, 1), r.stderr
    a, b = read_trace_csv(tmp_path / "a" / "trace.csv"), read_trace_csv(tmp_path / "b" / "trace.csv")
    for column in TRACE_COLUMNS:
        if column != "wall_time":
            np.testing.assert_array_equal(a[column], b[column], err_msg=column)


def test_version(tmp_path):
    r = hil("--version", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.startswith("hil ")


def test_events_are_in_the_recording(tmp_path):
    out = tmp_path / "run"
    hil("run", "fault-sensor-stuck", "--out", str(out), cwd=tmp_path)
    events = read_events(out / "run.rrd")
    levels = [level for _, level, _ in events]
    assert "ERROR" in levels and any("stall" in text for _, _, text in events)
    assert events[0][2].startswith("fault injected: sensor-stuck")
    assert events[-1][2].startswith("end: safe stop")
    t_marks, x_marks = read_rrd(out / "run.rrd")["/events/markers"]
    assert len(t_marks) == len(events) and np.all(np.isfinite(x_marks))


def test_trace_has_wall_time_and_stale_flags(tmp_path):
    out = tmp_path / "run"
    hil("run", "fault-sensor-dropout", "--no-record", "--out", str(out), cwd=tmp_path)
    tr = read_trace_csv(out / "trace.csv")
    assert np.all(np.diff(tr["wall_time"]) >= 0) and abs(tr["wall_time"][0] - time.time()) < 600
    m = json.loads((out / "metrics.json").read_text())
    assert tr["stale"][:-1].sum() == m["safety"]["stale_samples"] + m["safety"]["rejected_samples"]


def test_suite_writes_recordings_and_a_junit_with_timestamp_and_classname(tmp_path):
    out = tmp_path / "suite"
    r = hil("suite", "paper-tf2", "fault-sensor-stuck", "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    root = ET.parse(out / "junit.xml").getroot()
    suite = root.find("testsuite")
    assert suite is not None and suite.get("timestamp")
    for case in root.iter("testcase"):
        assert case.get("classname") == "hil.fast-sdre.kf.sim" and case.get("timestamp")
        assert read_rrd(out / case.get("name") / "run.rrd")["/control/u"][0].size > 1000


# -- plots and comparisons -------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    for name, scenario in (("a", "paper-tf2"), ("b", "fault-sensor-stuck")):
        assert hil("run", scenario, "--out", str(base / name), cwd=base).returncode in (0, 1)
    return base / "a", base / "b"


@pytest.mark.parametrize("suffix", [".png", ".pdf"])
def test_plot_writes_a_valid_figure(two_runs, tmp_path, suffix):
    figure = tmp_path / f"fig{suffix}"
    r = hil("plot", str(two_runs[1]), "--out", str(figure), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    magic = figure.read_bytes()[:8]
    assert magic.startswith(b"\x89PNG") if suffix == ".png" else magic.startswith(b"%PDF")
    if suffix == ".png":
        import matplotlib.image

        image = matplotlib.image.imread(figure)
        assert image.shape[0] > 500 and image.shape[1] > 500 and image.std() > 0.01  # not blank


def test_compare_reports_the_runs_own_metrics(two_runs, tmp_path):
    r = hil(
        "compare", *map(str, two_runs), "--format", "json", "--plot", str(tmp_path / "c.png"), cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    table = {row["metric"]: row for row in json.loads(r.stdout)["figures"]}
    a, b = (json.loads((run / "metrics.json").read_text()) for run in two_runs)
    assert table["max_abs_voltage_v"]["run1"] == a["max_abs_voltage_v"]
    assert table["max_abs_voltage_v"]["run2"] == b["max_abs_voltage_v"]
    assert table["max_abs_current_a"]["run2-run1"] == pytest.approx(
        b["max_abs_current_a"] - a["max_abs_current_a"]
    )
    # CSV and JSON hold each metric in its own SI unit (the key says m: metres, not mm).
    assert table["final_position_error_m"]["run2"] == b["final_position_error_m"]
    assert table["final_position_error_m"]["unit"] == "m"
    assert table["end_reason"]["run2"] == b["end_reason"]
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    csv = hil("compare", *map(str, two_runs), "--format", "csv", cwd=tmp_path).stdout.splitlines()
    assert csv[0] == "metric,figure,unit,run1,run2,run2-run1"
    row = next(line.split(",") for line in csv if line.startswith("final_position_error_m,"))
    assert row[2] == "m" and float(row[4]) == pytest.approx(b["final_position_error_m"], rel=1e-12)
    # The table is for people: millimetres, said so.
    text = hil("compare", *map(str, two_runs), cwd=tmp_path).stdout
    shown = next(line for line in text.splitlines() if line.startswith("final position error"))
    assert " mm " in shown and f"{b['final_position_error_m'] * 1e3:.5g}" in shown


def test_plot_and_compare_refuse_what_is_not_a_run(tmp_path):
    one_line_exit_2(hil("plot", str(tmp_path), cwd=tmp_path), "not a complete run folder")
    one_line_exit_2(hil("compare", str(tmp_path), cwd=tmp_path), "two run folders or more")


@pytest.mark.realtime
def test_every_frame_of_a_can_run_decodes_with_its_dbc_alone(tmp_path):
    """cantools, from the run folder's can.dbc only (node IDs included); monotonic time stamps;
    and the log read back as an experiment."""
    import can
    import cantools

    out = tmp_path / "run"
    bench = tmp_path / "bench.toml"
    bench.write_text(CI_BENCH.read_text().replace("[can]", "[can]\nnode_id = 5"))
    args = ["--drive", "can", "--bench", str(bench), "--out", str(out), "--no-analysis"]
    r = hil("run", "paper-tf2", *args, cwd=tmp_path)
    passed_in_real_time(out, r.returncode, r.stdout + r.stderr)
    db = cantools.database.load_file(out / "can.dbc")
    stamps, commands = [], []
    for msg in can.LogReader(str(out / "can.asc")):
        db.decode_message(msg.arbitration_id, bytes(msg.data))  # raises for an unknown ID
        stamps.append(msg.timestamp)
        if not msg.is_rx:
            commands.append(msg.timestamp)
    sent = len(commands)
    m = json.loads((out / "metrics.json").read_text())
    # Every frame the run counted is in the log (fewer under load: periods skipped after stalls).
    assert sent == m["can"]["frames_sent"] and len(stamps) - sent >= m["can"]["frames_received"] > 1000
    assert np.all(np.diff(stamps) >= 0)
    assert {m.frame_id for m in db.messages} == {0x205, 0x185}
    # The first command follows the bus's opening by the wait for a first status and a stall
    # at most: nothing is loaded in between (a KF's filterpy, imported there, took 0.88 s).
    can_table = tomllib.loads((out / "bench.resolved.toml").read_text())["can"]
    assert commands[0] - stamps[0] < can_table["status_timeout"] + m["loop"]["max_stall_s"]
    dbc = hil("dbc", "--node", "5", cwd=tmp_path)
    assert (
        cantools.database.load_string(dbc.stdout, "dbc").get_message_by_frame_id(0x205).name
        == "BENCH_COMMAND"
    )
    v = hil("validate", str(out / "can.asc"), "--out", str(tmp_path / "val"), cwd=tmp_path)
    assert v.returncode == 0 and "CAN log" in v.stdout, v.stderr
    scores = json.loads((tmp_path / "val" / "validation.json").read_text())["signals"]
    # A bench stall longer than the drive's watchdog lets the drive apply 0 V where the log
    # holds the last command: the model then parts from the plant (seen under CPU hogs).
    watchdog_ms = 1e3 * tomllib.loads(bench.read_text())["can"]["watchdog_timeout"]
    # Periods skipped after stalls (a third of them beside two CPU hogs) leave the log's
    # commands on another grid than the drive applied them: 94.4 and 94.7 % were seen there,
    # and 94.97 % with 9 % of the periods skipped beside the other tests.
    loop = m["loop"]
    skipped = loop["skipped_periods"] / (loop["steps"] + loop["skipped_periods"])
    expected = 50 if loop["longest_stall_ms"] >= watchdog_ms else 95 if skipped < 0.02 else 90
    assert scores["position"]["fit_percent"] > expected, (m["loop"], scores)


def test_ctrl_c_inside_an_extension_s_initialisation_is_one_line(monkeypatch, capsys):
    """A Ctrl-C that lands while a compiled extension initialises comes out as that import's
    ImportError, caused by the KeyboardInterrupt (seen with scipy's HiGHS under load): still the
    one line and 130."""
    import types

    from hil.__main__ import run

    def interrupted_import(name: str) -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise ImportError("initialization failed") from exc

    fake = types.ModuleType("hil.cli")
    fake.__getattr__ = interrupted_import  # type: ignore[method-assign]
    monkeypatch.setitem(sys.modules, "hil.cli", fake)
    monkeypatch.setattr("hil.__main__._take_stop_signals", lambda: None)  # (pytest's SIGINT stays)
    with pytest.raises(SystemExit) as stopped:
        run()
    assert stopped.value.code == 130
    assert capsys.readouterr().err == "interrupted\n"
