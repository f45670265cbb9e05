"""Shared helpers of the tests (imported as ``helpers``: the tests folder is on the path, the
checkout is not, so ``hil`` is the installed package)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
#: The packaged default bench, as a file of the checkout (the same as the installed one).
BENCH_FILE = ROOT / "bench.toml"
#: ``hil`` as a user starts it, from the installed package: ``-P`` keeps the current folder
#: (perhaps the checkout) off the module path.
HIL = [sys.executable, "-P", "-m", "hil"]
#: The environment of a ``hil`` process started by a test.
HIL_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def hil_process(*args: str, env: dict[str, str] | None = None, **kwargs: Any) -> subprocess.Popen[str]:
    """``hil ...`` in its own OS process, as a user would start it."""
    return subprocess.Popen(
        [*HIL, *args],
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
