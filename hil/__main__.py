"""``python -m hil`` and the ``hil`` command: the CLI, with Ctrl-C during start-up handled.

The CLI imports numpy, scipy and the registries before any command runs, and its commands
import more as they need it. A ``KeyboardInterrupt`` raised inside an import can break a
library half-way or be taken for a missing optional dependency (the Ctrl-C lost), so SIGINT's
handler here is :func:`hil.bench.signals.interrupt`, which waits for the import to end.
Commands that run something install their own handlers (:mod:`hil.bench.signals`).
"""

import sys


def run() -> None:
    """Start the CLI; an interrupt before a command took over is one line and status 130."""
    try:
        _take_stop_signals()
        from drivers.python_can import defer_mf4

        defer_mf4()  # (before anything imports python-can: 0.35 s a process on a bus)
        from hil.cli import main

        main()
    except KeyboardInterrupt:
        _interrupted()
    except ImportError as exc:
        # (where a Ctrl-C did land inside a compiled extension's initialisation, it comes out
        # as that import's failure, caused by the KeyboardInterrupt)
        if isinstance(exc.__cause__ or exc.__context__, KeyboardInterrupt):
            _interrupted()
        raise


def _take_stop_signals() -> None:
    """SIGINT and SIGTERM are the bench's stop request, whatever the parent left them as.

    A child inherits ignored and blocked signals: a command started in the background of a
    script has SIGINT ignored, and Python then ignores Ctrl-C altogether. Started so, a
    Ctrl-C before the run was lost (seen: a ``hil sweep`` that went on to its end), though
    the run itself takes SIGINT."""
    import signal

    from hil.bench.signals import interrupt
    from hil.stop_signals import STOP_SIGNALS

    signal.signal(signal.SIGINT, interrupt)
    if signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # (last: one that was held back pending is acted on now, by these handlers)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def _interrupted() -> None:
    sys.stderr.write("interrupted\n")
    sys.exit(130)


if __name__ == "__main__":
    run()
