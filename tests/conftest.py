from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# One BLAS thread, as in the control process.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


@pytest.fixture
def bench():
    from hil.config import load_bench

    return load_bench(ROOT / "bench.toml")


@pytest.fixture
def quiet_bench(bench):
    """The default bench with an ideal sensor (no noise, no quantisation)."""
    import dataclasses

    return bench.replace(
        sensor=dataclasses.replace(bench.sensor, noise_std=0.0, resolution=0.0, current_noise_std=0.0)
    )


@pytest.fixture
def remote_bus():
    """python-can-remote serving a virtual bus on 127.0.0.1, in its own process."""
    from hil.rig import start_remote_bus, stop_process

    proc, spec = start_remote_bus("bench")  # its own server process: the name is private
    try:
        yield spec
    finally:
        stop_process(proc)


#: The environment of a ``hil`` process started by a test: this checkout first on the path.
HIL_ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def hil_process(*args: str, env: dict[str, str] | None = None, **kwargs):
    """``hil ...`` in its own OS process, as a user would start it."""
    import subprocess

    return subprocess.Popen(
        [sys.executable, "-m", "hil.cli", *args],
        env=env if env is not None else HIL_ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )
