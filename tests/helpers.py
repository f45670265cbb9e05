"""Shared helpers of the tests (imported as ``helpers``: the tests folder is on the path, the
checkout is not, so ``hil`` is the installed package)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: The packaged default bench, as a file of the checkout (the same as the installed one).
BENCH_FILE = ROOT / "bench.toml"
#: The bench of the real-time CAN tests: 100 ms watchdog and status timeouts instead of the rig's
#: 20 ms, so that a stall of the shared CI machine does not end a run.
CI_BENCH = ROOT / "tests" / "ci_bench.toml"
#: ``hil`` as a user starts it, from the installed package: ``-P`` keeps the current folder
#: (perhaps the checkout) off the module path. For tests that look at the process itself or
#: at its start-up (its threads, children and signal handling, a signal sent mid-way).
HIL_EXEC = [sys.executable, "-P", "-m", "hil"]
#: ``hil`` for a test that runs a command to its end: a child of its worker's warm ``hil``
#: process (``hil_zygote.py``) where it can be, else :data:`HIL_EXEC` in this process's place.
HIL = [sys.executable, "-I", "-S", str(ROOT / "tests" / "hil_client.py")]
#: The warm ``hil`` process itself, but for its socket's path (``hil_zygote.py``).
WARM_HIL = [sys.executable, "-P", str(ROOT / "tests" / "hil_zygote.py")]
#: The environment of a ``hil`` process started by a test.
HIL_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


#: A 2 s move of 50 mm in 1.5 s at 100 V: a scenario file's text, for tests that write their own.
MOVE_SCENARIO = """
duration = 2.0
initial_state = [0.0, 0.0, 0.0]
[limits]
supply_voltage = 100.0
[[moves]]
t = 0.0
target = 0.05
tf = 1.5
"""


def run_hil(
    *args: str, cwd: Path, timeout: float = 120, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``hil ...`` run to its end in its own OS process, its output captured (``env``: over
    :data:`HIL_ENV`)."""
    environment = {**HIL_ENV, **(env or {})}
    return subprocess.run(
        [*HIL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=environment
    )


#: ``hil ARGS`` run in this process, then the Python expression ``{after}`` printed as its last
#: line of stderr (what the command left behind: its imports, its memory).
_THEN = """
import json, resource, sys
sys.argv = ["hil", *json.loads(sys.argv[1])]
{before}
try:
    from hil.__main__ import run
    run()
except SystemExit:
    pass
print({after}, file=sys.stderr)
"""


def hil_then(
    args: list[str], after: str, cwd: Path, env: dict[str, str] | None = None, before: str = ""
) -> tuple[subprocess.CompletedProcess[str], str]:
    """``hil ARGS`` in its own OS process, then ``after`` (a Python expression, with ``json``,
    ``resource`` and ``sys``) evaluated there: the process, and what ``after`` printed.
    ``before``: statements run there first."""
    script = _THEN.replace("{before}", before).replace("{after}", after)
    done = subprocess.run(
        [sys.executable, "-P", "-c", script, json.dumps(args)],
        cwd=cwd, capture_output=True, text=True, timeout=120, env={**HIL_ENV, **(env or {})},
    )  # fmt: skip
    return done, done.stderr.strip().splitlines()[-1]


def signal_through_another_thread(pid: int, signum: int) -> str:
    """Send ``signum`` to process ``pid`` through one of its threads other than the main one
    that does not block it (kill(2) of that thread's ID: the whole process's signal, that
    thread first in line), as the kernel may choose to; that thread's name. Where it has no
    such thread at that moment, the test is skipped: the case cannot arise there."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        lines = (task / "status").read_text().splitlines()
        status = dict(line.split(":", 1) for line in lines if ":" in line)
        if int(task.name) != pid and not int(status["SigBlk"], 16) >> (signum - 1) & 1:
            os.kill(int(task.name), signum)
            return status["Name"].strip()
    import pytest

    pytest.skip(f"process {pid} has no other thread that takes signal {signum} now: none to route it through")


def one_line_exit_2(r: subprocess.CompletedProcess[str], message: str) -> None:
    """Bad input: exit status 2 and one line saying ``message``, no traceback."""
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr


def passed_in_real_time(
    out: Path, returncode: int, output: str, final_error_max: float | None = None
) -> dict[str, Any]:
    """The metrics of a real-time run in ``out``, asserted to have completed and passed (exit
    ``returncode``, printed ``output``; ``final_error_max``: a test's own bound on the final
    error at t_f, m).

    One failure is excused, by the run's own record: the final error at t_f of a run whose loop
    skipped periods within its ``[loop] max_stall_s`` before that t_f. This machine is not real
    time; a stall there holds the last command while the finite-time controller's gain is at its
    highest, and what is left at t_f is the stall's. Every other measurement must pass.
    """
    assert returncode in (0, 1), output
    m = json.loads((out / "metrics.json").read_text())
    assert m["end_reason"] == "completed", output
    failed = [f for f in m["measurements"] if not f["passed"]]
    assert all(f["name"] == "final error at t_f" for f in failed) and (failed or returncode == 0), output
    missed = {f["at_s"] for f in failed}
    if final_error_max is not None and not m["final_position_error_m"] < final_error_max:
        missed.add(m["moves"][-1]["t_start_s"] + m["moves"][-1]["tf_s"])
    if missed:
        trace = np.genfromtxt(out / "trace.csv", delimiter=",", names=True)
        t, skipped, dt = trace["t"], trace["skipped"], 1.0 / m["loop"]["rate_hz"]
        window = m["loop"]["max_stall_s"]
    for t_f in missed:  # a row's stall: the periods it skipped, just before it
        stalled = (skipped > 0) & (t > t_f - window) & (t - skipped * dt <= t_f + 1e-9)
        assert stalled.any(), f"the final error at t_f = {t_f:g} s failed without a stall before it\n{output}"
    return m


def hil_process(*args: str, env: dict[str, str] | None = None, **kwargs: Any) -> subprocess.Popen[str]:
    """``hil ...`` in its own OS process, as a user would start it."""
    return subprocess.Popen(
        [*HIL_EXEC, *args],
        env=env if env is not None else HIL_ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def wait_for_rows(run_folder: Path, size: int = 20_000, timeout: float = 30.0) -> None:
    """Until the run's ``trace.csv`` holds ``size`` bytes of rows (its loop is mid-move)."""
    deadline = time.monotonic() + timeout
    trace = run_folder / "trace.csv"
    while time.monotonic() < deadline and not (trace.exists() and trace.stat().st_size > size):
        time.sleep(0.02)
