"""The ``hil`` command line: one module per command group, shared options in :mod:`hil.cli.options`.

The top layer: it parses input at the edge (files into :mod:`hil.config` objects) and hands
the objects to the layers below; domain logic lives there, not here.
"""

from hil.cli import bench, ident, listing, perf, report, rig, sweep, view  # noqa: F401  (each registers its commands)
from hil.cli.options import main

__all__ = ["main"]
