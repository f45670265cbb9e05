from __future__ import annotations

import os

import pytest

# One BLAS thread, as in the control process.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from helpers import BENCH_FILE


@pytest.fixture
def bench():
    from hil.config import load_bench

    return load_bench(BENCH_FILE)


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
    from hil.bench.rig import start_remote_bus, stop_process

    proc, spec = start_remote_bus("bench")  # its own server process: the name is private
    try:
        yield spec
    finally:
        stop_process(proc)
