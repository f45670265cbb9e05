"""The tests' warm ``hil`` (``hil_zygote.py``, ``hil_client.py``): a command forked from it is
the command started anew, as far as a test can see; what it cannot take over starts anew."""

from __future__ import annotations

import csv
import json
import resource
import signal
import subprocess
import time
from pathlib import Path

import pytest
from helpers import HIL, HIL_ENV, HIL_EXEC, WARM_HIL, wait_for_rows

#: The lines of ``hil run``'s summary that say what the clock said.
CLOCK_LINES = ("  step time", "  wall time")

pytestmark = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc")


@pytest.fixture
def warm(tmp_path_factory):
    """A warm ``hil`` of the test's own, ready: its process, and the environment that reaches it."""
    folder = tmp_path_factory.mktemp("warm")
    env = {**HIL_ENV, "HIL_TEST_ZYGOTE": str(folder / "socket")}
    proc = subprocess.Popen(
        [*WARM_HIL, env["HIL_TEST_ZYGOTE"]], env=env, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 120
    while not (folder / "socket").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr and proc.stderr.read()
        time.sleep(0.05)
    yield proc, env
    proc.kill()
    proc.wait()


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _soak(tmp_path: Path, env: dict[str, str], **kwargs) -> tuple[subprocess.Popen[str], Path]:
    """A long command (an hour of simulated operation) through :data:`helpers.HIL`, once its
    loop runs."""
    out = tmp_path / "soak"
    proc = subprocess.Popen(
        [*HIL, "soak", "--hours", "1", "--out", str(out)], cwd=tmp_path, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs,
    )  # fmt: skip
    wait_for_rows(out, timeout=120)
    assert proc.poll() is None, proc.communicate()
    return proc, out


def test_a_forked_command_writes_and_says_what_one_started_anew_does(warm, tmp_path):
    """The same run, forked and started anew: the same status, output and trace (but for what
    the clock says), and the same refusal of a bad scenario."""
    _, env = warm
    outcomes, traces = [], []
    for name, command in (("forked", HIL), ("anew", HIL_EXEC)):
        (tmp_path / name).mkdir()
        run = subprocess.run(
            [*command, "run", "paper-tf2", "--no-record", "--out", "r"],
            cwd=tmp_path / name, env=env, capture_output=True, text=True,
        )  # fmt: skip
        said = [line for line in run.stdout.splitlines() if not line.startswith(CLOCK_LINES)]
        with (tmp_path / name / "r" / "trace.csv").open() as file:
            rows = list(csv.reader(file))
        clock = rows[0].index("wall_time")
        refused = subprocess.run(
            [*command, "run", "paper-tf9"], cwd=tmp_path, env=env, capture_output=True, text=True
        )
        outcomes.append((run.returncode, said, refused.returncode, refused.stderr))
        traces.append([row[:clock] + row[clock + 1 :] for row in rows])
    assert outcomes[0] == outcomes[1]
    assert len(traces[0]) > 2000 and traces[0] == traces[1]


def test_a_forked_command_takes_its_clients_signals_and_ends_as_it_ends(warm, tmp_path):
    """Forked (the warm process's child, none of the client's), the soak is stopped by the
    SIGTERM its client is sent, writes its report, and the client exits with its status."""
    zygote, env = warm
    proc, out = _soak(tmp_path, env)
    assert len(_children(zygote.pid)) == 1 and not _children(proc.pid)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    report = json.loads((out / "soak.json").read_text())
    assert report["end_reason"].startswith("interrupted") and report["passed"] is False, report
    assert proc.returncode == 1 and "Traceback" not in stderr, stderr
    assert not _children(zygote.pid)


def test_a_command_ends_with_its_client(warm, tmp_path):
    """A client killed (as a test's timeout kills it) takes its command with it."""
    zygote, env = warm
    proc, _ = _soak(tmp_path, env)
    assert len(_children(zygote.pid)) == 1
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 10
    while _children(zygote.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _children(zygote.pid)


def test_what_a_fork_cannot_take_over_starts_hil_anew(warm, tmp_path):
    """A resource limit (a test's ``preexec_fn``) is not the warm process's: the client itself
    becomes ``python -P -m hil``."""
    zygote, env = warm
    limit = 1 << 40

    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc, _ = _soak(tmp_path, env, preexec_fn=limit_file_size)
    try:
        assert Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0")[1:4] == [b"-P", b"-m", b"hil"]
        assert not _children(zygote.pid)
    finally:
        proc.kill()
        proc.wait()
