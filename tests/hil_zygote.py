"""A warm ``hil`` for the tests: one process that has imported hil and its libraries once, and
forks a child for each ``hil`` command a test runs to its end (``hil_client.py``). A suite
started over 400 ``hil`` processes, each of which imported numpy, scipy, numba and the project
anew: most of a short command's CPU, on a machine the suite keeps busy.

The child is a process of its own, with the client's standard streams, folder, environment,
ignored and blocked signals and arguments; it runs ``hil`` as ``python -P -m hil`` does
(:func:`runpy.run_module`), and its exit status, or the signal that killed it, is the
client's. What a child cannot take over, it does not pretend to: a command whose environment
differs from this process's in more than ``HIL_*`` (hil's own, read as it runs; the imports
read ``PYTHONPATH``, ``NUMBA_*``, ``OPENBLAS_*``...), or whose resource limits, niceness or
umask do, is told to start ``hil`` itself, as is every command before this process is ready.
Tests that look at the process itself (its threads, its children, its start-up, its signal
dispositions) start ``hil`` directly (``helpers.HIL_EXEC``).

Run as ``python -P tests/hil_zygote.py SOCKET``: it listens on the ``AF_UNIX`` seqpacket
socket ``SOCKET`` once its imports are done, and ends with its parent, its commands with it.

The messages, one JSON object a packet: the client's request (``argv``, ``env``, ``cwd``,
``ignored``, ``blocked``, ``limits``, ``niceness``, ``umask``) with its descriptors 0, 1 and 2
attached; the replies ``{"exec": why}``, or ``{"pid": N}`` then ``{"exit": N}`` or
``{"signal": N}``.
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import importlib.abc
import json
import os
import pkgutil
import resource
import select
import signal
import socket
import sys
from pathlib import Path
from typing import Any

#: The most a request may be (its environment is most of it).
MAX_REQUEST = 1 << 20
#: The environment variables a child may differ in from this process: hil's own, which hil
#: reads when it runs, not when it is imported.
RUN_TIME_VARIABLES = "HIL_"
#: This process's environment as it started, before its imports.
STARTED_WITH = dict(os.environ)
#: This process's umask (which only setting it can read).
UMASK = os.umask(0o022)
os.umask(UMASK)


class _RefuseThreadStarters(importlib.abc.MetaPathFinder):
    """Refuses, while the preload runs, the libraries that start threads of their own when
    imported (rerun's runtime): a forked child would have their state without their threads.
    The modules that import them are left to the child to import."""

    refused = ("rerun", "rerun_bindings")

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name.partition(".")[0] in self.refused:
            raise ImportError(f"{name}: not imported by the warm process (it starts threads)")
        return None


def _preload() -> None:
    """Import what ``hil``'s commands import: every module of the project, and so the
    libraries they use (python-can first held back from asammdf, as ``hil`` does), but those
    of :class:`_RefuseThreadStarters` and the modules that import them."""
    from drivers.python_can import defer_mf4

    defer_mf4()
    guard = _RefuseThreadStarters()
    sys.meta_path.insert(0, guard)
    try:
        for package in ("hil", "drivers", "estimators", "scenarios"):
            root = importlib.import_module(package)
            for module in pkgutil.walk_packages(root.__path__, f"{package}."):
                if not module.name.endswith("__main__"):
                    with contextlib.suppress(ImportError):
                        importlib.import_module(module.name)
    finally:
        sys.meta_path.remove(guard)


def _differs(request: dict[str, Any]) -> str:
    """What of the client's a child would not have (or ``""``): what the imports read from the
    environment, and what a process is started with (resource limits, niceness, umask)."""

    def comparable(env: dict[str, str]) -> dict[str, str]:
        return {k: v for k, v in env.items() if not k.startswith(RUN_TIME_VARIABLES)}

    if comparable(request["env"]) != comparable(STARTED_WITH):
        return "environment"
    if any(list(resource.getrlimit(getattr(resource, k))) != v for k, v in request["limits"].items()):
        return "resource limits"
    if request["niceness"] != os.nice(0):
        return "niceness"
    if request["umask"] != UMASK:
        return "umask"
    return ""


def _serve(path: str) -> dict[str, Any]:
    """Answer requests until one is forked: return it in that child. This process ends with
    its parent, and its commands with it."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(path + ".tmp")
    listener.listen(64)
    os.replace(path + ".tmp", path)  # (a client finds the socket once it is listened on)
    wake_read, wake_write = os.pipe()
    os.set_blocking(wake_write, False)
    signal.set_wakeup_fd(wake_write)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    parent = os.getppid()
    children: dict[int, socket.socket] = {}
    killed: set[int] = set()
    while os.getppid() == parent:
        waiting = [conn for pid, conn in children.items() if pid not in killed]
        readable, _, _ = select.select([listener, wake_read, *waiting], [], [], 1.0)
        if wake_read in readable:
            os.read(wake_read, 4096)
            _reap(children, killed)
        for pid, conn in children.items():
            if conn in readable:  # (its client has ended, and so does the command)
                _kill(pid)
                killed.add(pid)
        if listener not in readable:
            continue
        conn, _ = listener.accept()
        message, fds, _, _ = socket.recv_fds(conn, MAX_REQUEST, 3)
        if not message:  # (its client ended before it asked)
            conn.close()
            for fd in fds:
                os.close(fd)
            continue
        request = json.loads(message)
        differs = _differs(request) or ("" if len(fds) == 3 else "standard streams")
        if not differs and (pid := os.fork()) == 0:
            listener.close()
            for other in children.values():
                other.close()
            signal.set_wakeup_fd(-1)
            os.close(wake_read)
            os.close(wake_write)
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            return {**request, "conn": conn, "fds": fds}
        for fd in fds:
            os.close(fd)
        if differs:
            conn.send(json.dumps({"exec": f"its {differs} differs from the warm process's"}).encode())
            conn.close()
        else:
            conn.send(json.dumps({"pid": pid}).encode())
            children[pid] = conn
    for pid in children:
        _kill(pid)
    raise SystemExit(0)


def _reap(children: dict[int, socket.socket], killed: set[int]) -> None:
    """Tell each ended child's client how it ended."""
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        killed.discard(pid)
        conn = children.pop(pid, None)
        if conn is None:
            continue
        if os.WIFSIGNALED(status):
            said = {"signal": os.WTERMSIG(status)}
        else:
            said = {"exit": os.waitstatus_to_exitcode(status)}
        with contextlib.suppress(OSError):  # (its client has gone)
            conn.send(json.dumps(said).encode())
        conn.close()


def _kill(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)


def _become(request: dict[str, Any]) -> None:
    """In the forked child: take the client's streams, folder, environment and signals, then
    run ``hil`` as ``python -P -m hil`` would, and end as it would."""
    import runpy

    request["conn"].close()
    for target, fd in enumerate(request["fds"]):
        os.dup2(fd, target)
        os.close(fd)
    os.chdir(request["cwd"])
    set_by_imports = {k: v for k, v in os.environ.items() if STARTED_WITH.get(k) != v}
    os.environ.clear()
    os.environ.update({**request["env"], **set_by_imports})  # (as the imports would have)
    for signum in request["ignored"]:
        signal.signal(signum, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_SETMASK, request["blocked"])
    sys.argv = ["hil", *request["argv"]]
    try:
        runpy.run_module("hil", run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as exc:
        code = _exit_status(exc.code)
    except BaseException as exc:
        sys.excepthook(type(exc), exc, exc.__traceback__)
        if isinstance(exc, KeyboardInterrupt):  # (the interpreter ends killed by SIGINT)
            _finish(None)
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        code = 1
    _finish(code)


def _exit_status(code: object) -> int:
    """What the interpreter makes of ``SystemExit(code)``."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


def _finish(code: int | None) -> None:
    """End as the interpreter ends a process, in what can be seen of it: its other threads
    joined, its ``atexit`` functions run, its streams flushed; then exit ``code`` (``None``:
    return). Not its teardown of every module and object: in a child of the warm process that
    was 0.5 s of CPU, each object touched once more, and so each page copied."""
    import atexit
    import threading

    threading._shutdown()  # type: ignore[attr-defined]
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    if code is not None:
        os._exit(code)


if __name__ == "__main__":
    _preload()
    # (frozen, the preload's objects are left out of the children's collections, which would
    # touch, and so copy, their pages: they are no one's garbage)
    gc.freeze()
    _become(_serve(str(Path(sys.argv[1]))))
