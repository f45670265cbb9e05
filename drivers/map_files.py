"""Where signal maps are, by name, file or inline table: what a bench file's parser needs of a
map without reading its DBC (so that it imports neither python-can nor cantools).

:mod:`drivers.signal_map` reads and checks the map itself.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any


class MapError(ValueError):
    """A signal map or its DBC that the bench cannot use (one line, the key named)."""


#: How an inline ``[can.map]`` table of a bench file is named (a string keeps ``[can]``
#: hashable and the same in every process that reads the bench): this prefix, then the table
#: as JSON, with the folder its ``dbc`` is relative to.
INLINE = "inline:"
#: The key of an inline map's folder in its name.
BESIDE = "__beside__"


def inline_map_name(table: dict[str, Any], beside: Path) -> str:
    """The name of an inline ``[can.map]`` table whose ``dbc`` is relative to ``beside``.

    Raises
    ------
    MapError
        A value a map cannot hold (a TOML date or time: no key of a map takes one).
    """
    try:
        return INLINE + json.dumps({**table, BESIDE: str(beside.resolve())}, sort_keys=True)
    except (TypeError, ValueError) as exc:  # (json names the type: "Object of type date ...")
        raise MapError(f"a value no key of a map takes ({exc})") from None


def inline_map_table(name: str) -> dict[str, Any] | None:
    """The table of an inline map name (its ``dbc`` made absolute), else ``None``."""
    if not name.startswith(INLINE):
        return None
    doc = json.loads(name[len(INLINE) :])
    beside = Path(doc.pop(BESIDE))
    if isinstance(doc.get("dbc"), str):
        doc["dbc"] = str(beside / doc["dbc"])
    return dict(doc)


def maps_dir() -> Path:
    """Where the packaged maps are."""
    return Path(str(resources.files("drivers").joinpath("maps")))


def map_names() -> list[str]:
    """The packaged maps' names."""
    return sorted(p.stem for p in maps_dir().glob("*.toml"))


def resolve_map(name_or_path: str, beside: Path | None = None) -> Path | str:
    """A packaged map by name (``actuator``), a map file (relative to ``beside``) or an inline
    map's name (:func:`inline_map_name`, returned as it is).

    Raises
    ------
    MapError
        None of those.
    """
    if name_or_path.startswith(INLINE):
        return name_or_path
    if name_or_path in map_names():
        return maps_dir() / f"{name_or_path}.toml"
    path = Path(name_or_path)
    if not path.is_absolute() and beside is not None:
        path = beside / path
    if not path.is_file():
        raise MapError(
            f"map {name_or_path!r}: not a packaged map ({', '.join(map_names())}) nor a file ({path})"
        )
    return path
