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
        _import_cli()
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


def _import_cli() -> None:
    """Import the CLI with SIGINT held back: a ``KeyboardInterrupt`` raised inside a library's
    import can come out as an ``ImportError`` that the library takes for a missing optional
    dependency, and the Ctrl-C is lost (seen: a run that went on to the end). Held, it is
    acted on once the imports are done."""
    import signal

    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        import hil.cli

        return
    held: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        import hil.cli  # noqa: F401
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if held:
        raise KeyboardInterrupt


def _interrupted() -> None:
    sys.stderr.write("interrupted\n")
    sys.exit(130)


if __name__ == "__main__":
    run()
