"""Readers of measured data: one module per file format, registered in :data:`READERS` by file
suffix (``"folder"`` for a run folder). Each returns columns by name, in the file's units."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from drivers.registry import Registry
from hil.config.toml import ConfigError

Table = dict[str, np.ndarray]


class Reader(Protocol):
    """Reads a data file into named columns (and, for a ``.mat``, ``__scalars__``).

    Raises
    ------
    ConfigError
        The file cannot be read as this format.
    """

    def __call__(self, path: Path) -> Table: ...


#: Data readers by suffix (``".csv"``) or ``"folder"``.
READERS: Registry[Reader] = Registry("data format", discover=("hil.data.readers",))


def read_data(path: Path, columns: dict[str, str], experiment: Path) -> dict[str, object]:
    """The named ``columns`` of any supported data file (and ``__scalars__`` from a .mat).

    Raises
    ------
    ConfigError
        No such file, an unknown format, an unreadable file, a missing column.
    """
    if not path.exists():
        raise ConfigError(f"{experiment}: data file {path} does not exist")
    key = "folder" if path.is_dir() else path.suffix
    if key not in READERS:
        known = ", ".join(READERS.names())
        raise ConfigError(f"{path}: unknown data format {path.suffix!r} ({known})")
    try:
        table: dict[str, object] = dict(READERS.get(key)(path))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    for name_of, name in columns.items():
        if name not in table:
            have = ", ".join(sorted(k for k in table if not k.startswith("__")))
            raise ConfigError(f"{path}: no column {name!r} for {name_of} (has: {have})")
    return table
