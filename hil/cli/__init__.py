"""The ``hil`` command line: one module per command group, shared options in :mod:`hil.cli.options`.

The top layer: it parses input at the edge (files into :mod:`hil.config` objects) and hands
the objects to the layers below; domain logic lives there, not here. The group imports a
command's module when that command is asked for (:data:`hil.cli.options.COMMAND_MODULES`).
"""

from hil.cli.options import main

__all__ = ["main"]
