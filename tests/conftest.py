from __future__ import annotations

import functools
import gc
import inspect
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

# One BLAS thread, as in the control process.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# The analysis cache (drivers.cache) of this session only, shared by its workers and the
# ``hil`` processes they start (set before xdist starts them): a session begins empty, so the
# analysis is computed by the session's first run of each move and checked like any other.
_OWN_CACHE = "HIL_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["HIL_CACHE_DIR"] = tempfile.mkdtemp(prefix="hil-test-cache-")

#: The socket of this worker's warm ``hil`` process (``hil_zygote.py``, ``hil_client.py``), in
#: the environment of every process the worker starts (:func:`_start_warm_hil`).
ZYGOTE = "HIL_TEST_ZYGOTE"
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ[ZYGOTE] = str(Path(tempfile.mkdtemp(prefix="hil-test-zygote-")) / "socket")

from helpers import BENCH_FILE, HIL_ENV, WARM_HIL  # noqa: E402  (after the environment it reads)

#: pytest's own fixture for testing a plugin in a pytest of its own (hil's, tests/test_pytest_plugin.py).
pytest_plugins = ["pytester"]


#: ``FILE:PID``: the file that says numba's kernels are in its on-disk cache ("ok", or why not),
#: and the session's warming process that writes it (set before xdist starts the workers,
#: which read it).
KERNELS_WARM = "HIL_TEST_KERNELS_WARM"
#: The session's warming process and its folder (the controller's).
_WARMING = pytest.StashKey[tuple[Path, subprocess.Popen[bytes]]]()
#: The warming process's code: :func:`hil.bench.batch.warm_kernels`, then its word.
_WARM_CODE = """
import sys, traceback
from pathlib import Path
try:
    from hil.bench.batch import warm_kernels
    warm_kernels()
    said = "ok"
except BaseException as exc:
    said = "".join(traceback.format_exception_only(exc)).strip()
Path(sys.argv[1] + ".tmp").write_text(said)
Path(sys.argv[1] + ".tmp").replace(sys.argv[1])
"""


def pytest_configure(config: pytest.Config) -> None:
    """As the session starts (in the controller, or in a run without xdist), numba's kernels
    are compiled into its on-disk cache once, by a process of its own: on a fresh install,
    each process that first used them compiled them itself, 6 s of CPU each, and a suite
    starts many at once. The workers collect their tests meanwhile, and wait for it before
    their first (:func:`pytest_collection_finish`): the session waited 14 s for the
    compilation on a fresh install, one CPU idle (1 s when loaded from the cache)."""
    if not hasattr(config, "workerinput"):
        folder = Path(tempfile.mkdtemp(prefix="hil-test-kernels-"))
        warming = subprocess.Popen(
            [sys.executable, "-P", "-c", _WARM_CODE, str(folder / "warm")],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.environ[KERNELS_WARM] = f"{folder / 'warm'}:{warming.pid}"
        config.stash[_WARMING] = (folder, warming)
    else:
        _start_warm_hil()  # (its imports meanwhile: :func:`pytest_runtest_setup`)


def pytest_collection_finish(session: pytest.Session) -> None:
    """Before the first test: numba's kernels are in its cache (see :func:`pytest_configure`)."""
    if session.config.option.collectonly:
        return
    path, _, pid = os.environ[KERNELS_WARM].rpartition(":")
    done = Path(path)
    while not done.exists():
        if not _running(int(pid)) and not done.exists():
            raise pytest.UsageError(f"the process compiling numba's kernels ended without a word ({done})")
        time.sleep(0.05)
    said = done.read_text()
    if said != "ok":
        raise pytest.UsageError(f"compiling numba's kernels failed: {said}")


def _running(pid: int) -> bool:
    """Is process ``pid`` still running (not ended, nor a zombie its parent has yet to wait for)?"""
    if not Path("/proc").is_dir():
        return True  # (elsewhere the warming process's word is awaited)
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def pytest_unconfigure(config: pytest.Config) -> None:
    """The session's analysis cache and warming process go with the session (removed by the
    controller), a worker's warm ``hil`` with the worker."""
    import shutil

    if hasattr(config, "workerinput"):
        _stop_warm_hil()
        shutil.rmtree(Path(os.environ[ZYGOTE]).parent, ignore_errors=True)
        return

    if _WARMING in config.stash:
        folder, warming = config.stash[_WARMING]
        warming.kill()  # (an interrupted session's, still compiling)
        warming.wait()
        shutil.rmtree(folder, ignore_errors=True)
    if _OWN_CACHE:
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
REALTIME_MODULES = {
    "test_can",
    "test_cia402",
    "test_drive_contract",
    "test_stalls",
    "test_signal_map",
    "test_rig_faults",
}


#: The workers other than the real-time one run at this niceness, and so do their processes.
BACKGROUND_NICENESS = 10


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: a worker per CPU for the tests that compute, and one more for the real-time
    and CAN tests, which mostly wait on real time (here 100 CPU-s in their 170 s). (An
    explicit ``PYTEST_XDIST_AUTO_NUM_WORKERS`` is xdist's to read.)"""
    if "PYTEST_XDIST_AUTO_NUM_WORKERS" in os.environ:
        return None
    return _cpus() + 1


@functools.cache
def _starts_real_time_runs(function: object) -> bool:
    """Whether a test function's own code passes ``--realtime`` to ``hil``."""
    try:
        return '"--realtime"' in inspect.getsource(function)  # type: ignore[arg-type]
    except (OSError, TypeError):
        return False


def pytest_collection_modifyitems(config, items):
    """Real-time and CAN tests run one after another in one worker (``xdist_group``): beside
    each other they would be each other's CPU hogs. The rest spread over the other workers.
    A test that starts a run with ``--realtime`` is one even where its marker is missing (one
    lost it to an edit that put the marker on the test above it, and ran niced, beside the
    group and beside its own other case)."""
    for item in items:
        module = item.module.__name__.rpartition(".")[2] if item.module else ""
        if item.get_closest_marker("no_bus") is not None:
            continue  # (a test of such a module that opens no bus and runs nothing in real time)
        if (
            module in REALTIME_MODULES
            or {"remote_bus", "class_remote_bus"} & set(getattr(item, "fixturenames", ()))
            or item.get_closest_marker("realtime") is not None
            or _starts_real_time_runs(getattr(item, "function", None))
        ):
            item.add_marker(pytest.mark.xdist_group("realtime"))


#: This worker's part: ["realtime"] (it runs the real-time group) or ["background"]; empty
#: before its first test.
_WORKER_PART: list[str] = []


def pytest_runtest_setup(item):
    """xdist hands out the real-time group whole, as the first unit of work (the largest), so
    the worker whose first test is a real-time one runs them all. Where there are more workers
    than CPUs (``-n auto``: :func:`pytest_xdist_auto_num_workers`), each of the others runs
    niced from its first test on, its processes too: to the real-time tests they are the
    machine's background load, which yields the CPU whenever a real-time test wants it.

    Each worker's warm ``hil`` (:func:`_start_warm_hil`), started as it collects, is niced
    with it. The real-time worker's ends at its first test, and starts again at its first
    test that is not a real-time one, once the group is done."""
    if not hasattr(item.config, "workerinput"):
        return
    realtime = item.get_closest_marker("xdist_group") is not None
    if not _WORKER_PART:
        _WORKER_PART.append("realtime" if realtime else "background")
        if realtime:
            _stop_warm_hil()
        elif item.config.workerinput["workercount"] > _cpus():
            os.nice(BACKGROUND_NICENESS)
            for warm in _ZYGOTE_PROCESS:
                os.setpriority(os.PRIO_PROCESS, warm.pid, os.getpriority(os.PRIO_PROCESS, 0))
    if not realtime and not _ZYGOTE_PROCESS:
        _start_warm_hil()


#: This worker's warm ``hil`` process, once started.
_ZYGOTE_PROCESS: list[subprocess.Popen[bytes]] = []


def _start_warm_hil() -> None:
    """This worker's warm ``hil`` process: the ``hil`` commands its tests run to their end
    (``helpers.HIL``) are its children (``hil_zygote.py``), and a ``hil run paper-tf2`` so
    took a quarter of the CPU of one started anew. Until its imports are done, ``hil``
    starts as a user starts it, and so it does for the real-time tests
    (:func:`pytest_runtest_setup`): a real-time run would copy the pages it writes of the
    warm process's memory, inside its loop."""
    socket = Path(os.environ[ZYGOTE])
    socket.unlink(missing_ok=True)
    with (socket.parent / "log").open("ab") as log:  # (its own errors, if any)
        warm = subprocess.Popen(
            [*WARM_HIL, str(socket)], cwd=socket.parent, env=HIL_ENV, stdin=subprocess.DEVNULL,
            stdout=log, stderr=log,
        )  # fmt: skip
    _ZYGOTE_PROCESS.append(warm)


def _stop_warm_hil() -> None:
    """This worker's warm ``hil`` ends (with it, any command it still runs)."""
    for warm in _ZYGOTE_PROCESS:
        warm.kill()
        warm.wait()
    _ZYGOTE_PROCESS.clear()
    Path(os.environ[ZYGOTE]).unlink(missing_ok=True)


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
