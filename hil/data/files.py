"""Output files written whole or not at all, and output folders claimed without overwriting."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from hil.config import ConfigError

#: Written first into every output folder; marks it as one ``--force`` may replace.
PROVENANCE = "provenance.json"


def claim_folder(path: Path, force: bool) -> Path:
    """Create the output folder ``path``; an existing one that is not empty is refused, unless
    ``force`` and it is an output folder of ours (it has ``provenance.json``): then it is
    emptied first, so no file of the earlier run is left beside the new ones.

    Raises
    ------
    ConfigError
        The folder exists (without ``--force``), is not ours, or cannot be created.
    """
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        if not force:
            raise ConfigError(f"{path}: already exists; give another --out, or --force to replace it")
        if not (path / PROVENANCE).is_file():
            raise ConfigError(
                f"{path}: not an output folder of hil (no {PROVENANCE}); --force replaces only those"
            )
        shutil.rmtree(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot create the output folder: {exc}") from None
    return path


def check_free_space(folder: Path, needed_bytes: float) -> None:
    """Refuse to start a run whose outputs the filesystem cannot hold.

    Raises
    ------
    ConfigError
        Less free space than ``needed_bytes`` (with a margin).
    """
    free = shutil.disk_usage(folder).free
    if free < 1.2 * needed_bytes + 2**20:
        raise ConfigError(
            f"{folder}: {free / 2**20:.1f} MB free, the run writes about {needed_bytes / 2**20:.1f} MB"
        )


def write_text(path: Path, text: str) -> None:
    """Write ``text`` whole or not at all (a reader never sees half a file).

    Raises
    ------
    ConfigError
        The file cannot be written (a full filesystem): one line; no partial file is left.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"{path}: cannot write: {exc.strerror or exc}") from None


def write_json(path: Path, data: dict[str, Any]) -> None:
    """:func:`write_text` of ``data`` as JSON (``null`` for a value that is not a number).

    Raises
    ------
    ConfigError
        The file cannot be written.
    """
    write_text(path, json.dumps(_clean(data), indent=2) + "\n")


def _clean(value: Any) -> Any:
    """JSON has no NaN: ``null`` for a value that is not a number."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value
