"""python-can-remote's server, ``python -m can_remote`` with its arguments, python-can imported
without its MF4 support (:mod:`drivers.python_can`): the bench's bus server for processes on
one machine (``python -m drivers.bus_server -i virtual -c CHANNEL -H 127.0.0.1 -p PORT``)."""

import runpy

from drivers.python_can import defer_mf4

if __name__ == "__main__":
    defer_mf4()
    runpy.run_module("can_remote", run_name="__main__", alter_sys=True)
