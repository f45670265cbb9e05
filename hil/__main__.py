"""``python -m hil`` and the ``hil`` command: the CLI, with Ctrl-C during start-up handled.

The CLI imports numpy, scipy and the registries before any command runs; a Ctrl-C in that
second would otherwise end in a ``KeyboardInterrupt`` traceback (or, inside a compiled
extension's initialisation, an ``ImportError`` caused by it). Commands that run something
install their own handlers (:mod:`hil.bench.signals`).
"""

import sys


def run() -> None:
    """Start the CLI; an interrupt before a command took over is one line and status 130."""
    try:
        from hil.cli import main

        main()
    except KeyboardInterrupt:
        _interrupted()
    except ImportError as exc:
        # A Ctrl-C that lands while a compiled extension initialises (scipy's HiGHS, say) comes
        # out as that import's failure, caused by the KeyboardInterrupt.
        if isinstance(exc.__cause__ or exc.__context__, KeyboardInterrupt):
            _interrupted()
        raise


def _interrupted() -> None:
    sys.stderr.write("interrupted\n")
    sys.exit(130)


if __name__ == "__main__":
    run()
