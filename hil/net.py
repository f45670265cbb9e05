"""Loopback helpers: every server ``hil`` starts (bus server, viewers) listens on 127.0.0.1."""

from __future__ import annotations

import socket
import time


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, timeout: float = 10.0) -> None:
    """Block until something listens on 127.0.0.1:``port``.

    Raises
    ------
    TimeoutError
        Nothing listens after ``timeout`` seconds.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if listens(port):
            return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")


def listens(port: int, source: int = 0) -> bool:
    """Does a server accept a connection on 127.0.0.1:``port`` (from ``source``, 0: any port)?

    A connection to a port of the ephemeral range that nothing listens on can succeed all the
    same, connected to itself (TCP's simultaneous open), when the kernel happens to pick that
    very port as its source: that is not a server.
    """
    with socket.socket() as s:
        if source:  # (a test's: the kernel's chance made certain)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", source))
        return s.connect_ex(("127.0.0.1", port)) == 0 and s.getsockname() != s.getpeername()
