"""``python -m hil`` and the ``hil`` command: the CLI, with Ctrl-C during start-up handled.

The CLI imports numpy, scipy and the registries before any command runs; a Ctrl-C in that
second would otherwise end in a ``KeyboardInterrupt`` traceback. Commands that run something
install their own handlers (:mod:`hil.bench.signals`).
"""

import sys


def run() -> None:
    """Start the CLI; an interrupt before a command took over is one line and status 130."""
    try:
        from hil.cli import main

        main()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        sys.exit(130)


if __name__ == "__main__":
    run()
