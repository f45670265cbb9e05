"""``hil ARGS`` as a child of its test worker's warm ``hil`` process (``hil_zygote.py``), or,
where that cannot be, as ``python -P -m hil ARGS`` started in this process's place (its pid).

Run as ``python -I -S tests/hil_client.py ARGS``: the standard library only, 20 ms. The warm
process's socket is ``$HIL_TEST_ZYGOTE``. This process hands its standard streams to the
command, passes on the signals it is sent, and ends as the command ended: its exit status,
or killed by its signal. Where this process ends first (a test's timeout kills it), the warm
process kills the command.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import socket
import sys

#: The signals passed on to the command (those a test or a user sends).
PASSED_ON = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2)
#: The signals Python ignores in every process it starts: not the parent's doing.
PYTHON_IGNORES = {signal.SIGPIPE, signal.SIGXFSZ}


def _start_hil_here() -> None:
    os.execv(sys.executable, [sys.executable, "-P", "-m", "hil", *sys.argv[1:]])


def _request() -> dict[str, object]:
    """What the command is to have of this process."""
    uncatchable = {signal.SIGKILL, signal.SIGSTOP}
    ignored = [
        int(s) for s in signal.valid_signals()
        if s not in PYTHON_IGNORES | uncatchable and signal.getsignal(s) is signal.SIG_IGN
    ]  # fmt: skip
    umask = os.umask(0)
    os.umask(umask)
    limits = {n: resource.getrlimit(getattr(resource, n)) for n in dir(resource) if n.startswith("RLIMIT_")}
    return {
        "argv": sys.argv[1:], "env": dict(os.environ), "cwd": os.getcwd(), "ignored": ignored,
        "blocked": [int(s) for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])],
        "limits": limits, "niceness": os.nice(0), "umask": umask,
    }  # fmt: skip


def main() -> None:
    path = os.environ.get("HIL_TEST_ZYGOTE")
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        conn.connect(path or "")
    except OSError:  # (none in this worker, or not ready yet)
        _start_hil_here()
    request = _request()
    socket.send_fds(conn, [json.dumps(request).encode()], [0, 1, 2])
    said = conn.recv(4096)
    reply = json.loads(said) if said else {"exec": "the warm process ended"}
    if "exec" in reply:
        _start_hil_here()
    pid = reply["pid"]
    for signum in PASSED_ON:
        if signum not in request["ignored"]:  # type: ignore[operator]
            signal.signal(signum, lambda s, _: os.kill(pid, s))
    signal.pthread_sigmask(signal.SIG_SETMASK, [])  # (what this process is sent, it passes on)
    message = conn.recv(4096)  # (a signal's handler runs, and the call goes on)
    if not message:
        sys.stderr.write("hil_client: the warm hil process ended before the command\n")
        raise SystemExit(70)
    ended = json.loads(message)
    if "signal" in ended:
        signal.signal(ended["signal"], signal.SIG_DFL)
        os.kill(os.getpid(), ended["signal"])
    raise SystemExit(ended["exit"])


if __name__ == "__main__":
    main()
