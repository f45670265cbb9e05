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
        try:
            shutil.rmtree(path)
        except OSError as exc:  # (an immutable file, a read-only mount: a PermissionError traceback)
            raise ConfigError(
                f"{path}: --force cannot remove the earlier output: {exc.strerror or exc}"
            ) from None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot create the output folder: {exc}") from None
    return path


#: Written into every figure hil saves (``savefig(metadata=FIGURE_METADATA)``): PNG, PDF and
#: SVG keep it, and it marks the file as one ``--force`` may replace.
FIGURE_METADATA = {"Creator": "hil"}


def _figure_is_ours(data: bytes) -> bool:
    return (
        b"tEXtCreator\x00hil" in data  # PNG's text chunk
        or b"/Creator (hil" in data  # PDF's information dictionary
        or b"<dc:title>hil</dc:title>" in data  # SVG's Dublin Core metadata
    )


#: How each kind of file hil writes outside a run folder shows that hil wrote it.
_OURS = {
    ".png": _figure_is_ours,
    ".pdf": _figure_is_ours,
    ".svg": _figure_is_ours,
    ".dbc": lambda data: data.startswith(b'VERSION "hil '),
    ".html": lambda data: b'<meta name="generator" content="hil' in data[:4096],
    # A rerun recording whose store info names the application "hil".
    ".rrd": lambda data: data.startswith(b"RRF2") and b"\n\x03hil" in data[:4096],
}


#: Kinds of file that, in a run folder, are the run's own (its recording, its DBC): never
#: replaced from outside, even with ``--force`` (the run's metrics name them).
RUN_OWNED = (".rrd", ".dbc")


def _check_writable(path: Path, option: str) -> None:
    """A new file can be made at ``path`` (made and removed again: /proc or a read-only mount
    has the folder, and refuses the file only when it is written, after the run)."""
    try:
        with path.open("xb"):
            pass
        path.unlink()
    except OSError as exc:
        raise ConfigError(f"{option} {path}: cannot write here: {exc.strerror or exc}") from None


def claim_file(path: Path, force: bool, option: str) -> Path:
    """Check that ``path`` may be written: a new file, or (with ``force``) one hil wrote that no
    run folder holds. The same rule as :func:`claim_folder`, for single files.

    Parameters
    ----------
    path : Path
        The file to write.
    force : bool
        Whether ``--force`` was given.
    option : str
        The option that named it, for the message (``"--plot"``).

    Raises
    ------
    ConfigError
        The file exists (without ``force``), is not hil's, belongs to a run folder, or its
        folder does not exist.
    """
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a folder; give a file name")
    if not path.parent.is_dir():
        raise ConfigError(f"{option} {path}: no folder {path.parent}")
    if not path.exists():
        _check_writable(path, option)
        return path
    if not force:
        raise ConfigError(f"{option} {path}: already exists; give another name, or --force to replace it")
    if (path.parent / PROVENANCE).is_file() and path.suffix in RUN_OWNED:
        raise ConfigError(
            f"{option} {path}: belongs to the run folder {path.parent}; --force replaces a whole run "
            "folder with --out, not its files"
        )
    is_ours = _OURS.get(path.suffix.lower())
    try:
        ours = is_ours is not None and is_ours(path.read_bytes())
    except OSError as exc:
        raise ConfigError(f"{option} {path}: cannot read: {exc.strerror or exc}") from None
    if not ours:
        raise ConfigError(f"{option} {path}: not a file hil wrote; --force replaces only those")
    return path


def check_writable(path: Path, option: str) -> None:
    """That ``path`` can be created (its folder writable, the file system not read-only), by
    creating and removing a file beside it, before any work is done for it.

    Raises
    ------
    ConfigError
        One line: why not.
    """
    probe = path.with_name(f".{path.name}.probe")
    try:
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{option} {path}: cannot write: {exc.strerror or exc}") from None


def write_atomic(path: Path, text: str) -> None:
    """``text`` into ``path`` whole or not at all (a temporary file renamed over it)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"{path}: cannot write: {exc.strerror or exc}") from None


def save_figure(fig: Any, out: Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure whole or not at all, marked as hil's (:data:`FIGURE_METADATA`),
    and close it.

    Raises
    ------
    ConfigError
        Not a .png, .pdf or .svg name, or the file cannot be written.
    """
    import matplotlib.pyplot as plt

    try:
        if out.suffix.lower() not in (".png", ".pdf", ".svg"):
            raise ConfigError(f"{out}: a figure is a .png, .pdf or .svg file")
        tmp = out.with_name(out.name + ".tmp" + out.suffix)
        try:
            fig.savefig(tmp, dpi=dpi, metadata=FIGURE_METADATA)
            tmp.replace(out)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise ConfigError(f"{out}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return out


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
