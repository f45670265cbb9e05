from __future__ import annotations

import gc
import os

import pytest

# One BLAS thread, as in the control process.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# The analysis cache (drivers.cache) of this session only, shared by its workers and the
# ``hil`` processes they start (set before xdist starts them): a session begins empty, so the
# analysis is computed by the session's first run of each move and checked like any other.
_OWN_CACHE = "HIL_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    import tempfile

    os.environ["HIL_CACHE_DIR"] = tempfile.mkdtemp(prefix="hil-test-cache-")

from helpers import BENCH_FILE  # noqa: E402  (after the environment it reads)

#: pytest's own fixture for testing a plugin in a pytest of its own (hil's, tests/test_pytest_plugin.py).
pytest_plugins = ["pytester"]


def pytest_unconfigure(config: pytest.Config) -> None:
    """The session's analysis cache goes with the session (removed by the controller, not a worker)."""
    if _OWN_CACHE and not hasattr(config, "workerinput"):
        import shutil

        shutil.rmtree(os.environ["HIL_CACHE_DIR"], ignore_errors=True)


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


def _remote_bus():
    """python-can-remote serving a virtual bus on 127.0.0.1, in its own process."""
    from hil.bench.rig import start_remote_bus, stop_process

    proc, spec = start_remote_bus("bench")  # its own server process: the name is private
    try:
        yield spec
    finally:
        stop_process(proc)


#: A bus server of a test's own.
remote_bus = pytest.fixture(_remote_bus, name="remote_bus")
#: One bus server for a class's tests, each of which starts and stops its own emulator on it
#: (each server is a process of its own, started and waited for).
class_remote_bus = pytest.fixture(_remote_bus, name="class_remote_bus", scope="class")


#: Test modules that run the loop in real time or talk over a bus, every test of them.
REALTIME_MODULES = {"test_can", "test_cia402", "test_drive_contract", "test_stalls", "test_signal_map"}


def pytest_collection_modifyitems(config, items):
    """Real-time and CAN tests run one after another in one worker (``xdist_group``): beside
    each other they would be each other's CPU hogs. The rest spread over the other workers."""
    for item in items:
        module = item.module.__name__.rpartition(".")[2] if item.module else ""
        if item.get_closest_marker("no_bus") is not None:
            continue  # (a test of such a module that opens no bus and runs nothing in real time)
        if (
            module in REALTIME_MODULES
            or {"remote_bus", "class_remote_bus"} & set(getattr(item, "fixturenames", ()))
            or item.get_closest_marker("realtime") is not None
        ):
            item.add_marker(pytest.mark.xdist_group("realtime"))


@pytest.fixture(autouse=True)
def _heap_frozen_in_real_time(request):
    """A real-time or CAN test runs with the worker's heap frozen (``gc.freeze()``), as the
    bench's loop runs with its own: a full collection of a test worker's heap took 0.1-0.56 s,
    0.2 s of it inside a CiA 402 contract test, and a test that holds a drive in the worker's
    process (an emulator's thread, a notifier's) failed once on a 0.36 s status timeout, which
    fits one. Collections still run, over what the test made."""
    if request.node.get_closest_marker("xdist_group") is None:
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
