"""A CAN rig on one machine, in separate OS processes: a python-can-remote bus server and the
drive emulator. Used by ``hil perf --can`` and by the tests, started as a user would start them.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from hil.net import free_port, wait_for_port

#: The line ``hil emulate`` writes to stderr once its drive is on the bus.
EMULATOR_READY = "emulating node"


def start_remote_bus(channel: str, timeout: float = 10.0) -> tuple[subprocess.Popen[bytes], str]:
    """python-can-remote serving a ``virtual`` bus on 127.0.0.1 only (:mod:`drivers.bus_server`);
    returns it and its bus spec."""
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "drivers.bus_server",
            "-i",
            "virtual",
            "-c",
            channel,
            "-H",
            "127.0.0.1",
            "-p",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for_port(port, timeout)
    except TimeoutError:
        stop_process(proc)
        raise
    return proc, f"remote:ws://127.0.0.1:{port}/"


def start_emulator(
    bus: str,
    scenario: str | None = None,
    env: Mapping[str, str] | None = None,
    timeout: float = 30.0,
    bench: Path | None = None,
    drive: str = "can",
) -> subprocess.Popen[str]:
    """``hil emulate --bus BUS --drive DRIVE [--scenario S] [--bench FILE]`` in its own process,
    returned once it serves. Its stderr stays a pipe (read it with ``communicate`` after
    :func:`stop_process`).
    """
    args = [
        sys.executable,
        "-P",
        "-m",
        "hil.cli",
        "emulate",
        "--bus",
        bus,
        "--drive",
        drive,
    ]  # -P: installed hil
    if scenario is not None:
        args += ["--scenario", scenario]
    if bench is not None:
        args += ["--bench", str(bench)]
    proc = subprocess.Popen(
        args,
        env=dict(env) if env is not None else os.environ.copy(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_for_line(proc, EMULATOR_READY, timeout, f"hil emulate on {bus}")
    return proc


@contextmanager
def emulating(bus: str, **kwargs: Any) -> Iterator[subprocess.Popen[str]]:
    """:func:`start_emulator` for the block (``kwargs``: its options); stopped on leaving it."""
    proc = start_emulator(bus, **kwargs)
    try:
        yield proc
    finally:
        stop_process(proc)


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout``; always reaped."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)


def stop_process_group(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM to the process group ``proc`` leads (started with ``start_new_session``), then
    SIGKILL to what is left of it after ``timeout``: its children go too, not just ``proc``."""

    def group_alive() -> bool:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return False
        return True

    for sig in (signal.SIGTERM, signal.SIGKILL):
        if not group_alive():
            break
        os.killpg(proc.pid, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            proc.poll()  # reap the leader; the group lives on while any member does
            if not group_alive():
                break
            time.sleep(0.05)
    proc.wait(timeout)


#: The line ``hil wire`` writes to stderr once both sides are up.
WIRE_READY = "wire up"


def start_wire(
    bench_bus: str, plan: Path | None = None, timeout: float = 30.0
) -> tuple[subprocess.Popen[str], str]:
    """``hil wire --bus BENCH_BUS --port P [--plan PLAN]`` in its own process, returned once both
    sides are up, with the bus spec the drive connects to. Its stderr stays a pipe (its last
    line, after :func:`stop_process`, is the wire's report)."""
    port = free_port()
    args = [sys.executable, "-P", "-m", "hil.cli", "wire", "--bus", bench_bus, "--port", str(port)]
    if plan is not None:
        args += ["--plan", str(plan)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_line(proc, WIRE_READY, timeout, f"hil wire on {bench_bus}")
    return proc, f"remote:ws://127.0.0.1:{port}/"


def _wait_for_line(proc: subprocess.Popen[str], line: str, timeout: float, what: str) -> None:
    """Wait until ``proc`` writes ``line`` to its stderr; stop it and raise if it does not."""
    ready = threading.Event()
    seen: list[str] = []

    def watch() -> None:
        assert proc.stderr is not None
        for text in proc.stderr:
            seen.append(text)
            if line in text:
                ready.set()
                return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    if not ready.wait(timeout):
        stop_process(proc)
        raise TimeoutError(f"{what} did not come up in {timeout:g} s: {''.join(seen)[-500:]}")
    watcher.join()
