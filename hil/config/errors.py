"""The error of bad input, apart from the parser that raises it most (:mod:`hil.config.toml`):
a process that only passes it on, the recording process, does not import pydantic for it."""

from __future__ import annotations


class ConfigError(ValueError):
    """Bad input: a config, a scenario or a data file. Printed as one line, exit status 2."""
