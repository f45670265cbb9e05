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


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, timeout: float = 10.0) -> None:
    import socket
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


def stop_process(proc, timeout: float = 10.0) -> None:
    import signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)


@pytest.fixture
def remote_bus():
    """python-can-remote serving a virtual bus on 127.0.0.1, in its own process."""
    import subprocess

    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can_remote",
            "-i",
            "virtual",
            "-c",
            f"bench{port}",
            "-H",
            "127.0.0.1",
            "-p",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for_port(port)
        yield f"remote:ws://127.0.0.1:{port}/"
    finally:
        stop_process(proc)


def hil_process(*args: str, **kwargs):
    """``hil ...`` in its own OS process, as a user would start it."""
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "hil.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )
